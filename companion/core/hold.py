"""The companion's own closed-loop hold (pure): brake, then hold the position where the
vehicle stops, from LOCAL_POSITION_NED, with a near-level attitude and a thrust.

What the companion sends while it does not servo, in the control mode and in the air
(docs/SAFETY.md 13). A level setpoint at the hover thrust is open loop: a hover-thrust error
of a few per cent climbs or sinks at tenths of a metre per second, and a vehicle handed over
while moving keeps moving. So the hold closes the loop on the autopilot's local position:

- its target is set once, when the hold starts, where the vehicle stops braking at
  `stop_accel_m_s2` from the velocity it has then (p + v |v| / (2 a), at most
  `max_stop_distance_m` away): braking comes first, with no turn-back to where the hold
  began, and the loop (which may brake at twice that) reaches the target without
  overshooting it;
- per axis a PD on the position error e = p - target, a_des = -w^2 e - 2 zeta w v, the
  vertical and horizontal axes with their own w, at most `brake_accel_m_s2`; vertically
  plus - w^2 / T_i integral(e_z) for a hover-thrust error, at most `integral_limit_m_s2`,
  running only below `integrate_below_m_s` so braking does not wind it up. Horizontally no
  integral: a trim tilt leaves a constant offset of trim / w^2 (2 cm for the stand-in's),
  not a drift, and the slow mode an integral adds is the first to oscillate when the
  position stream comes late.

The desired acceleration becomes the thrust vector m (a_des - g e3) in NED, and that an
attitude and a normalized thrust within the tilt and thrust limits and the hold's own tilt
limit (`companion/core/actuation.py`). Frames: NED, SI units, times on the autopilot clock.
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
    (~10 rad/s) and the position stream's 25 Hz; braking at 0.3 g at most, within 15 degrees
    of level."""

    vertical_omega_rad_s: float = 1.5
    horizontal_omega_rad_s: float = 1.0
    damping: float = 1.0
    integral_time_s: float = 2.0
    integral_limit_m_s2: float = 1.0  # ~10 % of the weight: a hover-thrust error of 10 %
    brake_accel_m_s2: float = 3.0
    stop_accel_m_s2: float = 1.5
    integrate_below_m_s: float = 0.3  # the integral runs only below this speed
    max_stop_distance_m: float = 3.0
    max_tilt_deg: float = 15.0

    def __post_init__(self) -> None:
        positive = (self.vertical_omega_rad_s, self.horizontal_omega_rad_s, self.damping,
                    self.integral_time_s, self.brake_accel_m_s2, self.stop_accel_m_s2,
                    self.max_stop_distance_m, self.integrate_below_m_s,
                    self.max_tilt_deg)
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
    target_ned: np.ndarray  # where the vehicle is held
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))  # of the error, m s
    t_s: float | None = None  # of the last step


def _checked(pos: LocalPosition) -> tuple[np.ndarray, np.ndarray]:
    if not pos.is_finite():
        raise CoreError("the local position is not finite")
    return np.asarray(pos.position_ned, float), np.asarray(pos.velocity_ned, float)


def start(params: HoldParams, pos: LocalPosition) -> HoldState:
    """A hold that begins at this sample: its target where braking stops the vehicle."""
    p, v = _checked(pos)
    stop = v * float(np.linalg.norm(v)) / (2.0 * params.stop_accel_m_s2)
    distance = float(np.linalg.norm(stop))
    if distance > params.max_stop_distance_m:
        stop *= params.max_stop_distance_m / distance
    return HoldState(target_ned=p + stop)


def _gains(params: HoldParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = np.array([params.horizontal_omega_rad_s] * 2 + [params.vertical_omega_rad_s])
    kp = w * w
    ki = np.array([0.0, 0.0, kp[2] / params.integral_time_s])  # vertical only
    return kp, 2.0 * params.damping * w, ki


def acceleration(state: HoldState, params: HoldParams, pos: LocalPosition, t_s: float
                 ) -> tuple[HoldState, np.ndarray]:
    """(the next state, the desired acceleration in NED, m/s^2) at time t_s."""
    p, v = _checked(pos)
    dt = 0.0 if state.t_s is None else min(max(t_s - state.t_s, 0.0), 0.1)
    kp, kd, ki = _gains(params)
    e = p - state.target_ned
    pd = -kp * e - kd * v
    norm = float(np.linalg.norm(pd))
    integral = state.integral
    if norm > params.brake_accel_m_s2:
        pd *= params.brake_accel_m_s2 / norm
    # the integral waits while braking, so the approach to the target does not wind it up
    if norm <= params.brake_accel_m_s2 and float(np.linalg.norm(v)) <= params.integrate_below_m_s:
        lim = params.integral_limit_m_s2 / ki[2]  # the integral's share stays within it
        integral = np.clip(integral + e * dt, -lim, lim)
    return replace(state, integral=integral, t_s=t_s), pd - ki * integral


def thrust_vector(accel_ned: np.ndarray, mass_kg: float) -> np.ndarray:
    """The rotor thrust (N, NED) that gives the acceleration `accel_ned` against gravity."""
    return mass_kg * (np.asarray(accel_ned, float) - GRAVITY * E3)


def command(state: HoldState | None, params: HoldParams, pos: LocalPosition, t_s: float,
            yaw_rad: float, mass_kg: float, hover_u: float, limits: ActuationLimits
            ) -> tuple[HoldState, AttitudeCommand]:
    """One hold setpoint (a new hold, braking first, when `state` is None): the attitude at
    `yaw_rad` and the normalized thrust, within the limits and the hold's own tilt limit."""
    state, a = acceleration(start(params, pos) if state is None else state, params, pos, t_s)
    tilt = min(limits.max_tilt_rad, math.radians(params.max_tilt_deg))
    return state, thrust_vector_to_attitude(thrust_vector(a, mass_kg), yaw_rad, mass_kg,
                                            hover_u, replace(limits, max_tilt_rad=tilt))
