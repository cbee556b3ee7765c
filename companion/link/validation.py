"""Whether a received message's values can be true (pure): checked before anything acts on
them (clock mapping, reboot detection, estimators, the state machine).

Only the types the companion acts on are checked, and only the fields it reads; a message
that fails is dropped whole and counted, with the reason. The bounds are far outside what a
flying multicopter reports, so a real autopilot never trips them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

MAX_ANGLE_RAD = 2 * math.pi + 0.01  # ATTITUDE angles (yaw may be reported in 0..2 pi)
MAX_RATE_RAD_S = 100.0  # body rates: far beyond any airframe's gyro range
MAX_SPECIFIC_FORCE_M_S2 = 1000.0  # about 100 g
QUATERNION_NORM_TOLERANCE = 0.1
MAX_POSITION_M = 1e6
MAX_VELOCITY_M_S = 1000.0


def _finite_within(values: tuple[float, ...], bound: float) -> bool:
    return all(math.isfinite(v) and abs(v) <= bound for v in values)


def _attitude(m: Any) -> str | None:
    if not _finite_within((m.roll, m.pitch, m.yaw), MAX_ANGLE_RAD):
        return "angles not finite or beyond 2 pi"
    if not _finite_within((m.rollspeed, m.pitchspeed, m.yawspeed), MAX_RATE_RAD_S):
        return "body rates not finite or beyond 100 rad/s"
    return None


def _attitude_quaternion(m: Any) -> str | None:
    q = (m.q1, m.q2, m.q3, m.q4)
    if not all(math.isfinite(v) for v in q):
        return "quaternion not finite"
    if abs(math.sqrt(sum(v * v for v in q)) - 1.0) > QUATERNION_NORM_TOLERANCE:
        return "quaternion not of unit length"
    if not _finite_within((m.rollspeed, m.pitchspeed, m.yawspeed), MAX_RATE_RAD_S):
        return "body rates not finite or beyond 100 rad/s"
    return None


def _highres_imu(m: Any) -> str | None:
    if not _finite_within((m.xacc, m.yacc, m.zacc), MAX_SPECIFIC_FORCE_M_S2):
        return "accelerations not finite or beyond 100 g"
    if not _finite_within((m.xgyro, m.ygyro, m.zgyro), MAX_RATE_RAD_S):
        return "body rates not finite or beyond 100 rad/s"
    return None


def _local_position(m: Any) -> str | None:
    if not _finite_within((m.x, m.y, m.z), MAX_POSITION_M):
        return "position not finite or beyond 1000 km"
    if not _finite_within((m.vx, m.vy, m.vz), MAX_VELOCITY_M_S):
        return "velocity not finite or beyond 1000 m/s"
    return None


def _named_value_float(m: Any) -> str | None:
    return None if math.isfinite(m.value) else "value not finite"


CHECKS: dict[str, Callable[[Any], str | None]] = {
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "HIGHRES_IMU": _highres_imu,
    "LOCAL_POSITION_NED": _local_position,
    "NAMED_VALUE_FLOAT": _named_value_float,
}


def invalid_reason(msg: Any) -> str | None:
    """Why this decoded message cannot be true, or None when its values pass."""
    check = CHECKS.get(msg.get_type())
    return None if check is None else check(msg)
