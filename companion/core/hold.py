"""The companion's own closed-loop hold (pure): brake, then hold the position where the
vehicle stopped, from LOCAL_POSITION_NED, with a level-ish attitude and a thrust.

What the companion sends while it does not servo, in the control mode and in the air
(docs/SAFETY.md 13). A level setpoint at the hover thrust is open loop: a hover-thrust error
of a few per cent climbs or sinks at tenths of a metre per second, and a vehicle handed over
while moving keeps moving. So the hold closes the loop on the autopilot's local position:

- braking: the desired acceleration is -v / `brake_time_constant_s`, at most
  `brake_accel_m_s2`, until the speed is below `capture_speed_m_s` (or `max_brake_s` has
  passed); the target is then the position there;
- holding: per axis a PID on the position error, a_des = -w^2 e - 2 zeta w v - w^2 / T_i
  integral(e), the vertical and horizontal axes with their own w; the integral (a
  hover-thrust error, a trim tilt) is bounded to `integral_limit_m_s2`.

The desired acceleration becomes the thrust vector m (a_des - g e3) in NED, which the
caller turns into an attitude and a normalized thrust within the tilt and thrust limits
(`companion/core/actuation.py`). Frames: NED, SI units, times on the autopilot clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from companion.core.actuation import ActuationLimits, AttitudeCommand, thrust_vector_to_attitude
from companion.core.errors import CoreError
from companion.core.thrust_model import GRAVITY

E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class HoldParams:
    """The hold's dynamics. The defaults: a vertical loop at 1.5 rad/s and a horizontal one
    at 1 rad/s, critically damped, well inside both autopilots' attitude bandwidth
    (~10 rad/s) and the position stream's 25 Hz; braking at 0.3 g at most, level within
    `max_tilt_deg`."""

    vertical_omega_rad_s: float = 1.5
    horizontal_omega_rad_s: float = 1.0
    damping: float = 1.0
    integral_time_s: float = 4.0
    integral_limit_m_s2: float = 1.0  # ~10 % of the weight: a hover-thrust error of 10 %
    brake_time_constant_s: float = 0.5
    brake_accel_m_s2: float = 3.0
    capture_speed_m_s: float = 0.15
    max_brake_s: float = 3.0
    max_tilt_deg: float = 15.0

    def __post_init__(self) -> None:
        positive = (self.vertical_omega_rad_s, self.horizontal_omega_rad_s, self.damping,
                    self.integral_time_s, self.brake_time_constant_s, self.brake_accel_m_s2,
                    self.capture_speed_m_s, self.max_brake_s, self.max_tilt_deg)
        if not all(math.isfinite(v) and v > 0 for v in positive):
            raise CoreError(f"hold parameters must be positive and finite: {self}")
        if not (math.isfinite(self.integral_limit_m_s2) and self.integral_limit_m_s2 >= 0):
            raise CoreError(f"hold integral limit must be >= 0, got {self.integral_limit_m_s2}")
        if self.max_tilt_deg >= 45.0:
            raise CoreError(f"hold tilt limit must be below 45 degrees, got {self.max_tilt_deg}")


@dataclass(frozen=True)
class LocalPosition:
    """A LOCAL_POSITION_NED sample: position (m) and velocity (m/s), NED."""

    t_s: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray

    def is_finite(self) -> bool:
        return bool(math.isfinite(self.t_s) and np.all(np.isfinite(self.position_ned))
                    and np.all(np.isfinite(self.velocity_ned)))


@dataclass(frozen=True)
class HoldState:
    started_s: float
    target_ned: np.ndarray | None = None  # None: still braking
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))  # of the error, m s
    t_s: float | None = None  # of the last step


def start(t_s: float) -> HoldState:
    """A hold that begins now, braking first."""
    return HoldState(started_s=t_s)


def _gains(params: HoldParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = np.array([params.horizontal_omega_rad_s] * 2 + [params.vertical_omega_rad_s])
    kp = w * w
    return kp, 2.0 * params.damping * w, kp / params.integral_time_s


def acceleration(state: HoldState, params: HoldParams, pos: LocalPosition, t_s: float
                 ) -> tuple[HoldState, np.ndarray]:
    """(the next state, the desired acceleration in NED, m/s^2) at time t_s."""
    if not pos.is_finite():
        raise CoreError("the local position is not finite")
    p, v = np.asarray(pos.position_ned, float), np.asarray(pos.velocity_ned, float)
    dt = 0.0 if state.t_s is None else min(max(t_s - state.t_s, 0.0), 0.1)
    target = state.target_ned
    if target is None:
        speed = float(np.linalg.norm(v))
        if speed > params.capture_speed_m_s and t_s - state.started_s < params.max_brake_s:
            a = -v / params.brake_time_constant_s
            norm = float(np.linalg.norm(a))
            if norm > params.brake_accel_m_s2:
                a *= params.brake_accel_m_s2 / norm
            return replace(state, t_s=t_s), a
        target = p.copy()
    kp, kd, ki = _gains(params)
    e = p - target
    integral = state.integral + e * dt
    # the integral's share of the acceleration stays within its limit (anti-wind-up)
    lim = params.integral_limit_m_s2 / ki
    integral = np.clip(integral, -lim, lim)
    a = -kp * e - kd * v - ki * integral
    return replace(state, target_ned=target, integral=integral, t_s=t_s), a


def thrust_vector(accel_ned: np.ndarray, mass_kg: float) -> np.ndarray:
    """The rotor thrust (N, NED) that gives the acceleration `accel_ned` against gravity."""
    return mass_kg * (np.asarray(accel_ned, float) - GRAVITY * E3)


def command(state: HoldState | None, params: HoldParams, pos: LocalPosition, t_s: float,
            yaw_rad: float, mass_kg: float, hover_u: float, limits: ActuationLimits
            ) -> tuple[HoldState, AttitudeCommand]:
    """One hold setpoint (a new hold, braking first, when `state` is None): the attitude at
    `yaw_rad` and the normalized thrust, within the limits and the hold's own tilt limit."""
    state, a = acceleration(start(t_s) if state is None else state, params, pos, t_s)
    tilt = min(limits.max_tilt_rad, math.radians(params.max_tilt_deg))
    return state, thrust_vector_to_attitude(thrust_vector(a, mass_kg), yaw_rad, mass_kg,
                                            hover_u, replace(limits, max_tilt_rad=tilt))
