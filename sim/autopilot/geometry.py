"""Small quaternion helpers for the autopilot emulation (Hamilton, [w, x, y, z], body->NED)."""

from __future__ import annotations

import numpy as np

from sim import rotations

euler_from_quat = rotations.quat_to_euler


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body->NED quaternion [w, x, y, z] as an array, for MAVLink fields."""
    return np.array(rotations.quat_from_euler(roll, pitch, yaw))


def yaw_from_quat(q) -> float:
    return euler_from_quat(q)[2]


def cos_tilt(q) -> float:
    """Cosine of the angle between body z and NED z (1 when level)."""
    w, x, y, z = (float(v) for v in q)
    return 1.0 - 2.0 * (x * x + y * y)
