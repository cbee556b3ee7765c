"""The pure fits of an identification: numbers in, identified parameters out.

- `fit_step`: a first-order-plus-dead-time response y0 + k (1 - exp(-(t - t0 - delay) / tau))
  to a step commanded at t0 (attitude steps, thrust steps), with the 10-90 % rise time and
  the overshoot read off the samples.
- `fit_thrust_curve`: specific thrust against normalized thrust, a = g min(c(T), c_max) /
  c(T_h) - k v with c(u) = f u^2 + (1 - f) u (docs/WIRE.md §2.8) and k the vertical drag on
  the climb speed v, so hover T_h, the curve factor f, where the thrust stops growing (T_max)
  and the drag come out together.
- `stream_timing`: a stream's rate and the jitter of its arrivals.
- `report_latency`: the time from a request to the first report showing it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import least_squares

STANDARD_GRAVITY = 9.80665


class FitError(ValueError):
    """Too few or unusable samples for a fit; the message says which."""


@dataclass(frozen=True)
class StepFit:
    gain: float  # final change of y per step (in y's units)
    tau_s: float  # first-order time constant
    delay_s: float  # the model's dead time (a higher-order start adds to it)
    onset_s: float  # from the command to 5 % of the step in the samples: the first motion
    rise_10_90_s: float  # read off the samples (nan when the response never reaches 90 %)
    overshoot_pct: float  # largest excursion beyond the final value, % of the step
    rms_residual: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def first_order_step(t: np.ndarray, t0: float, y0: float, gain: float, tau: float,
                     delay: float) -> np.ndarray:
    """The model response at times t to a unit step at t0 (scaled by gain)."""
    lag = np.clip(np.asarray(t, dtype=float) - t0 - delay, 0.0, None)
    return y0 + gain * (1.0 - np.exp(-lag / tau))


def _crossing(t: np.ndarray, y: np.ndarray, level: float, rising: bool) -> float:
    hit = np.nonzero(y >= level if rising else y <= level)[0]
    return float(t[hit[0]]) if hit.size else math.nan


def fit_step(t: np.ndarray, y: np.ndarray, t0: float, y0: float | None = None) -> StepFit:
    """Fit a step response commanded at t0; `y0` the value before it (default: the mean of
    the samples before t0)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise FitError("step fit needs two 1-D arrays of the same length")
    before, after = t < t0, t >= t0
    if after.sum() < 8:
        raise FitError(f"step fit needs at least 8 samples after the step, got {after.sum()}")
    if y0 is None:
        if before.sum() < 2:
            raise FitError("step fit needs samples before the step for its initial value")
        y0 = float(np.mean(y[before]))
    ta, ya = t[after], y[after]
    span = float(ta[-1] - t0)
    tail = ya[ta >= t0 + 0.7 * span]
    final = float(np.mean(tail)) if tail.size else float(ya[-1])
    guess_gain = final - y0
    if abs(guess_gain) < 1e-9:
        raise FitError("the response does not move: no step to fit")

    def residual(p: np.ndarray) -> np.ndarray:
        return first_order_step(ta, t0, y0, p[0], p[1], p[2]) - ya

    lo = [-np.inf, 1e-3, 0.0]
    hi = [np.inf, max(span, 2e-3), max(span * 0.5, 1e-3)]
    best = None
    for delay0 in (0.0, 0.02, 0.05, 0.1):
        p0 = [guess_gain, max(span / 6, 2e-3), min(delay0, hi[2] * 0.9)]
        sol = least_squares(residual, p0, bounds=(lo, hi))
        if best is None or sol.cost < best.cost:
            best = sol
    gain, tau, delay = (float(v) for v in best.x)
    rel = (ya - y0) / gain
    t05 = _crossing(ta, rel, 0.05, True)
    t10 = _crossing(ta, rel, 0.1, True)
    t90 = _crossing(ta, rel, 0.9, True)
    overshoot = max(0.0, float(np.max(rel)) - 1.0) * 100.0
    rms = float(np.sqrt(np.mean(best.fun ** 2)))
    return StepFit(gain, tau, delay, t05 - t0, t90 - t10, overshoot, rms)


def relative_thrust(u: np.ndarray | float, f: float) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    return u * ((1.0 - f) + f * u)


@dataclass(frozen=True)
class ThrustCurveFit:
    hover_thrust: float  # T_h: a / g = 1
    curve_factor: float  # f of c(u) = f u^2 + (1 - f) u
    max_effective_thrust: float  # T above which the specific thrust stops growing
    max_accel_m_s2: float  # the specific thrust there (m/s^2)
    vertical_drag_per_s: float  # k: specific force lost per m/s of climb
    rms_residual_m_s2: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def thrust_curve_model(thrust: np.ndarray, hover: float, f: float, t_max: float,
                       g: float = STANDARD_GRAVITY) -> np.ndarray:
    """Specific thrust (m/s^2) at each normalized thrust."""
    c = np.minimum(relative_thrust(thrust, f), relative_thrust(t_max, f))
    return g * c / relative_thrust(hover, f)


def fit_thrust_curve(thrust: np.ndarray, accel_m_s2: np.ndarray,
                     climb_m_s: np.ndarray | None = None,
                     g: float = STANDARD_GRAVITY) -> ThrustCurveFit:
    """Fit hover, curve factor, effective limit and (with the climb speeds) the vertical drag
    to (thrust, specific thrust) points."""
    thrust = np.asarray(thrust, dtype=float)
    accel = np.asarray(accel_m_s2, dtype=float)
    climb = np.zeros_like(thrust) if climb_m_s is None else np.asarray(climb_m_s, dtype=float)
    if thrust.shape != accel.shape or thrust.shape != climb.shape or thrust.size < 4:
        raise FitError(f"thrust curve needs at least 4 (thrust, accel) points, got {thrust.size}")
    if np.any((thrust <= 0) | (thrust > 1)):
        raise FitError("normalized thrust must be in (0, 1]")
    drag_hi = 5.0 if climb_m_s is not None else 1e-9

    def residual(p: np.ndarray) -> np.ndarray:
        return thrust_curve_model(thrust, p[0], p[1], p[2], g) - p[3] * climb - accel

    best = None
    for t_max0 in (float(thrust.max()), 0.9, 0.8):
        p0 = [float(np.interp(g, np.sort(accel), thrust[np.argsort(accel)])), 0.3, t_max0, 0.0]
        p0[0] = min(max(p0[0], 0.06), 0.94)
        sol = least_squares(residual, p0, bounds=([0.05, 0.0, 0.05, 0.0],
                                                  [0.95, 1.0, 1.0, drag_hi]))
        if best is None or sol.cost < best.cost:
            best = sol
    hover, f, t_max, drag = (float(v) for v in best.x)
    a_max = float(thrust_curve_model(np.array([1.0]), hover, f, t_max, g)[0])
    rms = float(np.sqrt(np.mean(best.fun ** 2)))
    return ThrustCurveFit(hover, f, t_max, a_max, drag, rms)


@dataclass(frozen=True)
class StreamTiming:
    rate_hz: float
    interval_median_ms: float
    interval_std_ms: float
    interval_p99_ms: float
    interval_max_ms: float
    samples: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def stream_timing(arrivals_s: np.ndarray) -> StreamTiming:
    """Rate and arrival jitter of one stream from its arrival times (s, increasing)."""
    t = np.sort(np.asarray(arrivals_s, dtype=float))
    if t.size < 3:
        raise FitError(f"stream timing needs at least 3 arrivals, got {t.size}")
    d = np.diff(t) * 1e3
    return StreamTiming((t.size - 1) / float(t[-1] - t[0]), float(np.median(d)),
                        float(np.std(d)), float(np.percentile(d, 99)), float(d.max()),
                        int(t.size))


def report_latency(t_request: float, report_times: np.ndarray, report_values: np.ndarray,
                   wanted: int) -> float:
    """Seconds from a request to the first report at or after it carrying `wanted`
    (nan when none does)."""
    times = np.asarray(report_times, dtype=float)
    values = np.asarray(report_values)
    hit = np.nonzero((times >= t_request) & (values == wanted))[0]
    return float(times[hit[0]] - t_request) if hit.size else math.nan
