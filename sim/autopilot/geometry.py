"""Small quaternion helpers for the autopilot emulation (Hamilton, [w, x, y, z], body->NED)."""

from __future__ import annotations

import math

import numpy as np


def euler_from_quat(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, Z-Y-X intrinsic, yaw in (-pi, pi]."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def yaw_from_quat(q) -> float:
    return euler_from_quat(q)[2]


def cos_tilt(q) -> float:
    """Cosine of the angle between body z and NED z (1 when level)."""
    w, x, y, z = (float(v) for v in q)
    return 1.0 - 2.0 * (x * x + y * y)
