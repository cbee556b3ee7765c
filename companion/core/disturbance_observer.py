"""The external force from the accelerometer: a disturbance observer (an extension beyond the
paper, docs/SHAPING.md 7).

The law commands a force; what the vehicle really feels is that force plus whatever it does
not model: drag in wind and gusts and in its own motion, a tilted thrust axis, a thrust
that is not the thrust model's. The accelerometer measures all of it. The rotors push along
body -z only, so the specific force's body x and y components (FRD, bias-corrected) are
exactly the unmodelled force's, whatever the thrust. Along body z the reading is the
thrust itself, and the residual is taken against the thrust model (`vertical`): what the
produced thrust u (the command through the motors' lag, as the hover estimator tracks it)
gives at the hover estimate u_h,

    f_thrust = -g c(u) / c(u_h)       c(u) = f u^2 + (1 - f) u   (docs/WIRE.md 2.8)
    a_d = LP_tau( R [f_x, f_y, f_z - f_thrust] )     (NED, m/s^2; R body -> NED)

It is low-passed in the inertial frame (a steady wind is steady there, not in the turning
body frame), bounded, and the servo subtracts m a_d from the force it commands, so the law
sees the vehicle it was derived for. The integral action stays for what the accelerometer
cannot see (an image offset, a calibration error).

The vertical residual and the hover estimate explain the same thing: the observer takes it
at once, and as the hover estimate learns, the residual moves from one to the other. A
motor lag the model does not know reads as a residual during thrust changes (15 ms of it at
the command's 2/s rate limit: 0.6 m/s^2); through the low-pass it is a small-gain feedback
on the thrust's rate, about the unmodelled lag over tau. The estimate includes the thrust
axis's trim, which the trim estimate (trim_estimator.py) otherwise finds more slowly, so the
two are never on together.

Pure: state in, state out; time on the autopilot clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.errors import CoreError
from companion.core.thrust_model import thrust_to_newtons

MAX_SAMPLE_GAP_S = 0.5  # a longer gap between samples restarts the observer from zero


@dataclass(frozen=True)
class DisturbanceParams:
    time_constant_s: float = 0.3  # of the inertial-frame low-pass
    max_m_s2: float = 3.0  # the estimate's bound (about g tan 17 degrees)
    vertical: bool = False  # also the body-z residual against the thrust model
    # Horizontal lead (s): the estimate is (1 + lead s) / (1 + tau s) of the residual instead
    # of the plain low-pass, to be ahead of the autopilot's attitude pipeline by that much
    # (docs/SHAPING.md 7); 0: none. Its fast part is itself low-passed by `lead_filter_s`.
    lead_s: float = 0.0
    lead_filter_s: float = 0.03

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise CoreError(
                f"disturbance time constant must be positive, got {self.time_constant_s!r}")
        if not (math.isfinite(self.max_m_s2) and self.max_m_s2 > 0):
            raise CoreError(f"disturbance bound must be positive, got {self.max_m_s2!r}")
        if not (math.isfinite(self.lead_s) and self.lead_s >= 0):
            raise CoreError(f"disturbance lead must be >= 0 s, got {self.lead_s!r}")
        if not (math.isfinite(self.lead_filter_s) and self.lead_filter_s > 0):
            raise CoreError(
                f"disturbance lead filter must be positive, got {self.lead_filter_s!r}")


@dataclass(frozen=True)
class DisturbanceEstimate:
    """The unmodelled acceleration, NED, m/s^2 (what the servo cancels), and the time of the
    sample it includes; `lowpass_ned` and `fast_ned` are the two low-passes it comes from."""

    accel_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_s: float | None = None
    lowpass_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fast_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))


def thrust_specific_force_z(applied_thrust: float, hover_thrust: float,
                            motor_curve_factor: float) -> float:
    """Body-z specific force (FRD, m/s^2) the produced thrust gives by the thrust model
    (`thrust_model.thrust_to_newtons` per kilogram): the reference of the vertical residual."""
    return -thrust_to_newtons(applied_thrust, 1.0, hover_thrust, motor_curve_factor)


def update(est: DisturbanceEstimate, params: DisturbanceParams, t_s: float, R: np.ndarray,
           specific_force_xy: np.ndarray, vertical_residual: float = 0.0) -> DisturbanceEstimate:
    """One accelerometer sample's body x and y (bias-corrected, m/s^2) at attitude R (body ->
    NED), and with `params.vertical` its body-z reading minus what the thrust model explains
    (`thrust_specific_force_z`). A first sample or a gap restarts the low-pass from zero (as
    after a landing); a non-finite sample changes nothing."""
    f = np.asarray(specific_force_xy, dtype=float).reshape(2)
    f_z = float(vertical_residual) if params.vertical else 0.0
    if not (np.all(np.isfinite(f)) and math.isfinite(t_s) and np.all(np.isfinite(R))
            and math.isfinite(f_z)):
        return est
    prev = est.t_s
    if prev is None or not 0.0 < t_s - prev < MAX_SAMPLE_GAP_S:
        return DisturbanceEstimate(np.zeros(3), t_s)
    residual = R[:, 0] * f[0] + R[:, 1] * f[1] + R[:, 2] * f_z
    dt = t_s - prev
    lowpass = _bounded(_low_pass(est.lowpass_ned, residual, dt, params.time_constant_s), params)
    if params.lead_s == 0.0:
        return DisturbanceEstimate(lowpass, t_s, lowpass, est.fast_ned)
    # (1 + T s) / (1 + tau s) x = y + (T / tau) (x - y) with y = x / (1 + tau s): no
    # derivative of the accelerometer, only the fast part of x scaled (horizontal only: the
    # thrust axis has no attitude pipeline to lead).
    fast = _low_pass(est.fast_ned, residual, dt, params.lead_filter_s)
    accel = lowpass.copy()
    accel[:2] += params.lead_s / params.time_constant_s * (fast[:2] - lowpass[:2])
    return DisturbanceEstimate(_bounded(accel, params), t_s, lowpass, fast)


def _low_pass(y: np.ndarray, x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    return y + (1.0 - math.exp(-dt / tau)) * (x - y)


def _bounded(accel: np.ndarray, params: DisturbanceParams) -> np.ndarray:
    size = float(np.linalg.norm(accel))
    return accel * (params.max_m_s2 / size) if size > params.max_m_s2 else accel


def compensation_body(est: DisturbanceEstimate, R: np.ndarray, mass_kg: float) -> np.ndarray:
    """What the servo subtracts from its body-frame force: m R^T a_d (N)."""
    return mass_kg * (R.T @ est.accel_ned)
