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
the designed loop gain (g = a rhohat = 1).

Pure: `add_imu` and `add_flow` return a new `InputGainState`; no I/O, no clock. Times are on
the autopilot clock (s), A in NED (m/s^2), W in the inertial frame (1/s), dhat in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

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


@dataclass(frozen=True)
class InputGainState:
    """The regression y = a x so far, and the samples of the window being accumulated."""

    sxx: float = 0.0
    sxy: float = 0.0
    windows: int = 0
    imu: tuple[tuple[float, np.ndarray], ...] = ()  # (t, A/dhat) since the window start
    w_start: tuple[float, np.ndarray] | None = None  # (t, W) at the window start
    w_prev: tuple[float, np.ndarray] | None = None  # the newest (t, W)
    ww_integral: np.ndarray = field(default_factory=lambda: np.zeros(3))  # int W W_z dt


def add_imu(state: InputGainState, params: InputGainParams, t_s: float,
            accel_ned: np.ndarray, dhat: float) -> InputGainState:
    """One accelerometer sample (true acceleration in NED, `acceleration_ned`) at dhat."""
    A = np.asarray(accel_ned, float)
    if not (math.isfinite(t_s) and dhat > 0 and np.all(np.isfinite(A))):
        return state
    if state.imu and t_s <= state.imu[-1][0]:
        return state
    imu = state.imu + ((t_s, A / dhat),)
    # keep what the current window may still need (a window and a bit)
    horizon = t_s - 3.0 * params.window_s
    start = 0
    while len(imu) - start > 2 and imu[start + 1][0] < horizon:
        start += 1
    return replace(state, imu=imu[start:])


def add_flow(state: InputGainState, params: InputGainParams, t_s: float,
             W_A: np.ndarray) -> InputGainState:
    """One flow estimate (inertial frame, unfiltered, at the time it belongs to)."""
    W = np.asarray(W_A, float)
    if not (math.isfinite(t_s) and np.all(np.isfinite(W))):
        return state
    prev = state.w_prev
    if prev is None or not 0.0 < t_s - prev[0] <= params.window_s:
        return replace(state, w_start=(t_s, W), w_prev=(t_s, W), ww_integral=np.zeros(3))
    dt = t_s - prev[0]
    ww_integral = state.ww_integral + 0.5 * dt * (prev[1] * prev[1][2] + W * W[2])
    t0, W0 = state.w_start
    if t_s - t0 < params.window_s:
        return replace(state, w_prev=(t_s, W), ww_integral=ww_integral)
    x = _integral_a_over_dhat(state.imu, t0, t_s)
    sxx, sxy, windows = state.sxx, state.sxy, state.windows
    if x is not None:
        y = W - W0 - ww_integral
        sxx += float(x @ x)
        sxy += float(x @ y)
        windows += 1
    return replace(state, sxx=sxx, sxy=sxy, windows=windows, w_start=(t_s, W), w_prev=(t_s, W),
                   ww_integral=np.zeros(3))


def _integral_a_over_dhat(s: tuple[tuple[float, np.ndarray], ...], t0: float, t1: float
                          ) -> np.ndarray | None:
    """int_{t0}^{t1} A/dhat dt from the IMU samples (trapezoid, linear at the ends)."""
    if len(s) < 2 or s[0][0] > t0 or s[-1][0] < t1:
        return None  # the IMU does not cover the window
    ts = np.array([p[0] for p in s])
    xs = np.array([p[1] for p in s])
    grid = np.concatenate([[t0], ts[(ts > t0) & (ts < t1)], [t1]])
    vals = np.stack([np.interp(grid, ts, xs[:, k]) for k in range(3)], axis=1)
    dt = np.diff(grid)[:, None]
    return np.sum(0.5 * (vals[1:] + vals[:-1]) * dt, axis=0)


def estimate(state: InputGainState, params: InputGainParams) -> float | None:
    """a = dhat/d once the excitation suffices and the value is plausible, else None."""
    if state.sxx <= 0.0 or state.windows < 2:
        return None
    a = state.sxy / state.sxx
    if a * state.sxy < params.min_excitation:  # a^2 sxx: the explained flow change
        return None
    lo, hi = params.a_bounds
    return a if lo <= a <= hi else None


class InputGainIdentifier:
    """The identification with its state kept, for callers that feed one flight in place.

    Feed `on_imu(t, A_ned, dhat)` for every accelerometer sample and `on_flow(t, W_A)` for
    every flow estimate (W in the inertial frame, at the time it belongs to, unfiltered).
    Samples must come in time order per stream; a gap longer than a window restarts it.
    """

    def __init__(self, params: InputGainParams) -> None:
        self.p = params
        self.state = InputGainState()

    def reset(self) -> None:
        self.state = InputGainState()

    @property
    def sxx(self) -> float:
        return self.state.sxx

    @property
    def sxy(self) -> float:
        return self.state.sxy

    @property
    def windows(self) -> int:
        return self.state.windows

    def on_imu(self, t_s: float, accel_ned: np.ndarray, dhat: float) -> None:
        self.state = add_imu(self.state, self.p, t_s, accel_ned, dhat)

    def on_flow(self, t_s: float, W_A: np.ndarray) -> None:
        self.state = add_flow(self.state, self.p, t_s, W_A)

    def estimate(self) -> float | None:
        return estimate(self.state, self.p)
