"""From the law's force F to an attitude setpoint: quaternion + normalized collective thrust.

The paper's F (eq. 5) is the total force in the body frame, gravity included:
F = -T e3 + m g R^T e3. The rotor thrust therefore carries F minus gravity; in NED

    thrust_ned = R F - m g e3        (points up, z < 0, in hover)

The desired body z axis points along -thrust_ned, the yaw is held (or commanded) and the
thrust magnitude is normalized with the hover thrust (docs/WIRE.md §2.8: F = m g c(u)/c(u_h)
with c(u) = f u^2 + (1 - f) u; f = 0 is linear: u = |T| / (m g) * u_h).

Saturation never flips the vehicle: the upward component is clipped first (it always stays
positive), then the horizontal component is shortened to respect the tilt limit and the
maximum thrust (vertical priority, as PX4's position controller does). A small pure rate
limiter bounds how fast the thrust direction and magnitude may change between setpoints.

Pure: numbers in, numbers out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.errors import CoreError, NonFiniteInput
from companion.core.linalg3 import cross3
from companion.core.quaternion import matrix_to_quat, quat_to_matrix
from companion.core.thrust_model import (  # noqa: F401  (part of this module's API)
    GRAVITY,
    newtons_to_thrust,
    thrust_to_newtons,
)

E3 = np.array([0.0, 0.0, 1.0])
# The smallest upward thrust (fraction of m g) used to define a direction when the limits
# allow zero thrust: the attitude is then level.
_MIN_UP_FRACTION = 1e-3
# Relative tolerance under which a clip is not reported as saturation.
_SAT_TOL = 1e-9


@dataclass(frozen=True)
class ActuationLimits:
    """Tilt and thrust limits (radians, normalized thrust, per second)."""

    max_tilt_rad: float = math.radians(25.0)
    min_thrust: float = 0.05
    max_thrust: float = 0.9
    max_tilt_rate_rad_s: float = math.radians(180.0)
    max_thrust_rate_per_s: float = 2.0
    motor_curve_factor: float = 0.0  # docs/WIRE.md §2.8 f: 0 = thrust linear in the command

    def __post_init__(self) -> None:
        if not 0.0 < self.max_tilt_rad < math.radians(89.0):
            raise CoreError(f"max tilt must be in (0, 89) degrees, got {math.degrees(self.max_tilt_rad)}")
        if not 0.0 <= self.min_thrust < self.max_thrust <= 1.0:
            raise CoreError(
                f"thrust limits must satisfy 0 <= min < max <= 1, got {self.min_thrust}, {self.max_thrust}"
            )
        if not (self.max_tilt_rate_rad_s > 0 and self.max_thrust_rate_per_s > 0):
            raise CoreError("rate limits must be positive")
        if not 0.0 <= self.motor_curve_factor <= 1.0:
            raise CoreError(f"motor curve factor must be in [0, 1], got {self.motor_curve_factor}")

    @classmethod
    def from_config(cls, limits, motor_curve_factor: float = 0.0) -> ActuationLimits:
        """From a `companion.config.LimitsConfig`."""
        return cls(
            max_tilt_rad=math.radians(limits.max_tilt_deg),
            min_thrust=limits.min_thrust,
            max_thrust=limits.max_thrust,
            max_tilt_rate_rad_s=math.radians(limits.max_tilt_rate_deg_s),
            max_thrust_rate_per_s=limits.max_thrust_rate_per_s,
            motor_curve_factor=motor_curve_factor,
        )


@dataclass(frozen=True)
class AttitudeCommand:
    """One SET_ATTITUDE_TARGET's worth: attitude (body->NED, wxyz) and normalized thrust."""

    q_wxyz: np.ndarray
    thrust: float  # normalized collective thrust 0..1
    thrust_ned: np.ndarray  # the (limited) thrust force vector in NED, N; z < 0 is up
    tilt_rad: float
    yaw_rad: float
    saturated: bool = False  # a tilt or thrust limit clipped the demand
    rate_limited: bool = False  # the rate limiter held the command back

    @property
    def limited(self) -> bool:
        """Any limit acted: what the adaptation's anti-wind-up should look at."""
        return self.saturated or self.rate_limited


# ----------------------------------------------------------------------------- geometry


def attitude_from_z_and_yaw(b3_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotation body->NED whose body z axis is `b3_ned` and whose heading is `yaw_rad`.

    Requires b3 below the horizon (b3_z > 0); the ZYX yaw of the result is then exactly yaw.
    """
    # On Python floats: numpy's np.cross and column_stack cost ~40 us here at 3x3 (this runs
    # at every setpoint); the same operations in the same order.
    x, y, z = (float(v) for v in np.asarray(b3_ned, float).ravel())
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    cx, cy = -math.sin(yaw_rad), math.cos(yaw_rad)  # y_c = (cx, cy, 0)
    b1x, b1y, b1z = cy * z, -cx * z, cx * y - cy * x  # y_c x b3
    m = math.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
    b1x, b1y, b1z = b1x / m, b1y / m, b1z / m
    b2x, b2y, b2z = y * b1z - z * b1y, z * b1x - x * b1z, x * b1y - y * b1x  # b3 x b1
    return np.array([[b1x, b2x, x], [b1y, b2y, y], [b1z, b2z, z]])


# One implementation of the quaternion algebra for the whole project.
rotation_to_quaternion = matrix_to_quat
quaternion_to_rotation = quat_to_matrix


def yaw_of(R_ned_body: np.ndarray) -> float:
    """ZYX (heading) yaw of a body->NED rotation."""
    R = np.asarray(R_ned_body, float)
    return math.atan2(R[1, 0], R[0, 0])


# ------------------------------------------------------------------------------ command


def _command_from_thrust_ned(
    thrust_ned: np.ndarray,
    yaw_rad: float,
    mass_kg: float,
    hover_thrust: float,
    limits: ActuationLimits,
    saturated: bool,
    rate_limited: bool = False,
) -> AttitudeCommand:
    magnitude = float(np.linalg.norm(thrust_ned))
    b3 = -thrust_ned / magnitude
    R_d = attitude_from_z_and_yaw(b3, yaw_rad)
    u = newtons_to_thrust(magnitude, mass_kg, hover_thrust, limits.motor_curve_factor)
    u_clipped = min(max(u, limits.min_thrust), limits.max_thrust)
    return AttitudeCommand(
        q_wxyz=rotation_to_quaternion(R_d),
        thrust=float(u_clipped),
        thrust_ned=np.asarray(thrust_ned, float).copy(),
        tilt_rad=float(math.acos(min(1.0, max(-1.0, b3[2])))),
        yaw_rad=float(yaw_rad),
        saturated=saturated or abs(u_clipped - u) > 1e-9,
        rate_limited=rate_limited,
    )


def limit_thrust_vector(
    thrust_ned: np.ndarray, mass_kg: float, hover_thrust: float, limits: ActuationLimits
) -> tuple[np.ndarray, bool]:
    """Clip a desired thrust vector to the tilt and thrust limits, vertical first.

    Returns (limited vector, whether anything was clipped). The upward component always
    stays positive, so the result is never upside-down, whatever the demand.
    """
    f = limits.motor_curve_factor
    t_min = thrust_to_newtons(limits.min_thrust, mass_kg, hover_thrust, f)
    t_max = thrust_to_newtons(limits.max_thrust, mass_kg, hover_thrust, f)
    floor = max(t_min, _MIN_UP_FRACTION * mass_kg * GRAVITY)
    up_wanted = -float(thrust_ned[2])
    up = min(max(up_wanted, floor), t_max)
    horizontal = np.asarray(thrust_ned[:2], float)
    h_wanted = float(np.linalg.norm(horizontal))
    h_allowed = min(up * math.tan(limits.max_tilt_rad), math.sqrt(max(t_max * t_max - up * up, 0.0)))
    h = min(h_wanted, h_allowed)
    if h_wanted > 0.0:
        horizontal = horizontal * (h / h_wanted)
    # The floor only counts as saturation when the demand is below the configured minimum.
    clipped_up = abs(up - up_wanted) > _SAT_TOL * max(1.0, abs(up_wanted))
    clipped_h = h < h_wanted * (1.0 - _SAT_TOL) - 1e-12
    return np.array([horizontal[0], horizontal[1], -up]), clipped_up or clipped_h


def force_to_attitude(
    F_body: np.ndarray,
    R_ned_body: np.ndarray,
    yaw_rad: float,
    mass_kg: float,
    hover_thrust: float,
    limits: ActuationLimits,
) -> AttitudeCommand:
    """The law's F (body frame, gravity included, eq. 5) -> limited attitude + thrust.

    R_ned_body is the attitude at which F was computed (the frame's attitude): the thrust
    vector is fixed in the inertial frame from then on.
    """
    F = np.asarray(F_body, float).reshape(3)
    R = np.asarray(R_ned_body, float).reshape(3, 3)
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(R)) and math.isfinite(yaw_rad)):
        raise NonFiniteInput(f"actuation input is not finite: F={F}, yaw={yaw_rad}")
    if not (mass_kg > 0 and 0.0 < hover_thrust < 1.0):
        raise CoreError(f"mass and hover thrust out of range: {mass_kg}, {hover_thrust}")
    wanted = R @ F - mass_kg * GRAVITY * E3
    limited, clipped = limit_thrust_vector(wanted, mass_kg, hover_thrust, limits)
    return _command_from_thrust_ned(limited, yaw_rad, mass_kg, hover_thrust, limits, clipped)


def thrust_vector_to_attitude(
    thrust_ned: np.ndarray, yaw_rad: float, mass_kg: float, hover_thrust: float, limits: ActuationLimits
) -> AttitudeCommand:
    """Re-derive the command of a thrust vector held in the inertial frame (between frames)."""
    limited, clipped = limit_thrust_vector(np.asarray(thrust_ned, float), mass_kg, hover_thrust, limits)
    return _command_from_thrust_ned(limited, yaw_rad, mass_kg, hover_thrust, limits, clipped)


def level_command(yaw_rad: float, thrust: float) -> AttitudeCommand:
    """Neutral setpoint: level, yaw held, the given normalized thrust (0 on the ground)."""
    R = attitude_from_z_and_yaw(E3, yaw_rad)
    return AttitudeCommand(
        q_wxyz=rotation_to_quaternion(R),
        thrust=float(min(max(thrust, 0.0), 1.0)),
        thrust_ned=np.array([0.0, 0.0, -1.0]) * max(thrust, 0.0),  # direction only; not N
        tilt_rad=0.0,
        yaw_rad=float(yaw_rad),
    )


def attitude_to_force(
    q_wxyz: np.ndarray,
    thrust: float,
    R_ned_body: np.ndarray,
    mass_kg: float,
    hover_thrust: float,
    motor_curve_factor: float = 0.0,
) -> np.ndarray:
    """Inverse map: the body-frame F (gravity included) a command would produce at attitude R."""
    R_d = quaternion_to_rotation(q_wxyz)
    magnitude = thrust_to_newtons(thrust, mass_kg, hover_thrust, motor_curve_factor)
    thrust_ned = -magnitude * R_d[:, 2]
    return np.asarray(R_ned_body, float).T @ (thrust_ned + mass_kg * GRAVITY * E3)


# -------------------------------------------------------------------------- rate limiter


def _rotate_towards(a: np.ndarray, b: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """Unit vector from a towards b by at most max_angle (great-circle step)."""
    cos_ab = float(np.clip(a @ b, -1.0, 1.0))
    angle = math.acos(cos_ab)
    if angle <= max_angle:
        return b, False
    axis = cross3(a, b)
    n = np.linalg.norm(axis)
    if n < 1e-12:  # opposite vectors cannot happen for two below-horizon directions
        return b, False
    axis /= n
    # Rodrigues rotation of a about axis by max_angle
    rotated = a * math.cos(max_angle) + cross3(axis, a) * math.sin(max_angle)
    return rotated / np.linalg.norm(rotated), True


def rate_limit(
    previous: AttitudeCommand | None,
    desired: AttitudeCommand,
    dt: float,
    mass_kg: float,
    hover_thrust: float,
    limits: ActuationLimits,
) -> AttitudeCommand:
    """Bound the change of thrust direction (tilt) and normalized thrust since `previous`.

    Both commands' directions are below the horizon, so the great-circle step between them
    stays below the horizon too: limiting never flips the vehicle.
    """
    if previous is None or dt <= 0.0:
        return desired
    R_prev = quaternion_to_rotation(previous.q_wxyz)
    R_des = quaternion_to_rotation(desired.q_wxyz)
    b3, limited_dir = _rotate_towards(R_prev[:, 2], R_des[:, 2], limits.max_tilt_rate_rad_s * dt)
    step = limits.max_thrust_rate_per_s * dt
    thrust = min(max(desired.thrust, previous.thrust - step), previous.thrust + step)
    limited_thrust = abs(thrust - desired.thrust) > 1e-12
    if not (limited_dir or limited_thrust):
        return desired
    R_d = attitude_from_z_and_yaw(b3, desired.yaw_rad)
    magnitude = thrust_to_newtons(thrust, mass_kg, hover_thrust, limits.motor_curve_factor)
    return AttitudeCommand(
        q_wxyz=rotation_to_quaternion(R_d),
        thrust=float(thrust),
        thrust_ned=-magnitude * b3,
        tilt_rad=float(math.acos(min(1.0, max(-1.0, b3[2])))),
        yaw_rad=desired.yaw_rad,
        saturated=desired.saturated,
        rate_limited=True,
    )
