"""The loop's input gain a = dhat/d, identified from the IMU and the image flow.

An extension beyond the paper (docs/GAINS.md 4a). Eq. 20 keeps dhat/d at the ratio of the
initial guess, and the paper's rhohat update cannot find 1/a (its rate -lambda U^T eps only
ever raises the gain), so a depth guess 2x too high doubles the loop gain for good and the
servo oscillates. The ratio is observable, though: in the inertial frame W = V/d obeys

    W' = A/d + W W_z        (d = -z, so d' = -V_z)

and the IMU measures the true acceleration A (specific force rotated to NED, plus gravity),
whatever the thrust, mass or drag. With 1/d = a/dhat, over any interval [t0, t1]

    W(t1) - W(t0) - int W W_z dt  =  a * int A/dhat dt,

linear in the single unknown a. Windows of a few frames (no second differences of the image)
are stacked into a least-squares estimate; `InputGainIdentifier.estimate()` returns a once the
flow change the accelerations caused (sum of |a int A/dhat|^2) stands well above the flow's
noise. Setting rhohat = 1/a then restores
the designed loop gain (g = a rhohat = 1). Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.80665


@dataclass(frozen=True)
class InputGainParams:
    window_s: float = 0.4  # one regression sample per window of frames
    # The image-side signal the estimate rests on, sum of |a int A/dhat dt|^2 = the flow
    # change the acceleration caused, (1/s)^2. Against a W noise of ~0.03 1/s per window the
    # relative error of a is ~0.03/sqrt(this): 0.05 gives ~13 % (a later estimate 15 % off
    # is applied again). Larger values leave gentle starts (almost above the pattern, little
    # climb) unidentified, and a low guess then flies with a low loop gain: at 0.15, two of
    # 200 sweep flights (dhat(0)/d ~0.4, gusts 0.24 m/s) ended 5-8 cm off; at 0.05, 1.0-1.3
    # cm. The nominal flights' big climb passes either threshold in the same window.
    min_excitation: float = 0.05
    a_bounds: tuple[float, float] = (0.05, 20.0)  # a larger mismatch is no estimate

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"input-gain window must be > 0 s, got {self.window_s!r}")
        if not (math.isfinite(self.min_excitation) and self.min_excitation > 0):
            raise ValueError(f"input-gain excitation must be > 0, got {self.min_excitation!r}")
        lo, hi = self.a_bounds
        if not 0 < lo < hi:
            raise ValueError(f"input-gain bounds must satisfy 0 < lo < hi, got {self.a_bounds!r}")


def acceleration_ned(R_ned_body: np.ndarray, specific_force_body: np.ndarray) -> np.ndarray:
    """The true acceleration in NED from an accelerometer sample: R f + g e3."""
    a = np.asarray(R_ned_body, float) @ np.asarray(specific_force_body, float)
    a[2] += GRAVITY
    return a


class InputGainIdentifier:
    """Accumulates the regression y = a x from IMU samples and flow estimates.

    Feed `on_imu(t, A_ned, dhat)` for every accelerometer sample and `on_flow(t, W_A)` for
    every flow estimate (W in the inertial frame, at the time it belongs to, unfiltered).
    Samples must come in time order per stream; a gap longer than a window restarts it.
    """

    def __init__(self, params: InputGainParams) -> None:
        self.p = params
        self.reset()

    def reset(self) -> None:
        self.sxx = 0.0
        self.sxy = 0.0
        self.windows = 0
        self._imu: list[tuple[float, np.ndarray]] = []  # (t, A/dhat) since the window start
        self._w_start: tuple[float, np.ndarray] | None = None
        self._w_prev: tuple[float, np.ndarray] | None = None
        self._ww_integral = np.zeros(3)

    def on_imu(self, t_s: float, accel_ned: np.ndarray, dhat: float) -> None:
        A = np.asarray(accel_ned, float)
        if not (math.isfinite(t_s) and dhat > 0 and np.all(np.isfinite(A))):
            return
        if self._imu and t_s <= self._imu[-1][0]:
            return
        self._imu.append((t_s, A / dhat))
        # keep what the current window may still need (a window and a bit)
        horizon = t_s - 3.0 * self.p.window_s
        while len(self._imu) > 2 and self._imu[1][0] < horizon:
            self._imu.pop(0)

    def on_flow(self, t_s: float, W_A: np.ndarray) -> None:
        W = np.asarray(W_A, float)
        if not (math.isfinite(t_s) and np.all(np.isfinite(W))):
            return
        prev = self._w_prev
        if prev is None or not 0.0 < t_s - prev[0] <= self.p.window_s:
            self._w_start, self._w_prev, self._ww_integral = (t_s, W), (t_s, W), np.zeros(3)
            return
        dt = t_s - prev[0]
        self._ww_integral = self._ww_integral + 0.5 * dt * (prev[1] * prev[1][2] + W * W[2])
        self._w_prev = (t_s, W)
        t0, W0 = self._w_start
        if t_s - t0 < self.p.window_s:
            return
        x = self._integral_a_over_dhat(t0, t_s)
        if x is not None:
            y = W - W0 - self._ww_integral
            self.sxx += float(x @ x)
            self.sxy += float(x @ y)
            self.windows += 1
        self._w_start, self._ww_integral = (t_s, W), np.zeros(3)

    def _integral_a_over_dhat(self, t0: float, t1: float) -> np.ndarray | None:
        """int_{t0}^{t1} A/dhat dt from the IMU samples (trapezoid, linear at the ends)."""
        s = self._imu
        if len(s) < 2 or s[0][0] > t0 or s[-1][0] < t1:
            return None  # the IMU does not cover the window
        ts = np.array([p[0] for p in s])
        xs = np.array([p[1] for p in s])
        grid = np.concatenate([[t0], ts[(ts > t0) & (ts < t1)], [t1]])
        vals = np.stack([np.interp(grid, ts, xs[:, k]) for k in range(3)], axis=1)
        dt = np.diff(grid)[:, None]
        return np.sum(0.5 * (vals[1:] + vals[:-1]) * dt, axis=0)

    def estimate(self) -> float | None:
        """a = dhat/d once the excitation suffices and the value is plausible, else None."""
        if self.sxx <= 0.0 or self.windows < 2:
            return None
        a = self.sxy / self.sxx
        if a * self.sxy < self.p.min_excitation:  # a^2 sxx: the explained flow change
            return None
        lo, hi = self.p.a_bounds
        return a if lo <= a <= hi else None
