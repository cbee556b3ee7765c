"""The stand-in's rotation helpers (docs/CONVENTIONS.md §2), its own and not the companion's.

Hamilton quaternions, scalar first (w, x, y, z), rotating body (FRD) vectors into NED; Euler
angles intrinsic Z-Y-X (yaw, then pitch, then roll), as MAVLink's ATTITUDE. The physics, the
flight controller and the autopilot call the scalar helpers every step, so they work on plain
float tuples; conversions that are not in a loop go through scipy's Rotation.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a b: the rotation b followed by a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    # scalar part w_a w_b - v_a . v_b, vector part w_a v_b + w_b v_a + v_a x v_b
    return (
        aw * bw - (ax * bx + ay * by + az * bz),
        aw * bx + bw * ax + (ay * bz - az * by),
        aw * by + bw * ay + (az * bx - ax * bz),
        aw * bz + bw * az + (ax * by - ay * bx),
    )


def quat_conj(q: Quat) -> Quat:
    """The inverse rotation of a unit quaternion."""
    w, x, y, z = q
    return (w, -x, -y, -z)


def quat_normalize(q: Quat) -> Quat:
    """q scaled to unit length; a zero or non-finite quaternion is a ValueError."""
    norm = math.hypot(q[0], q[1], q[2], q[3])
    if not (math.isfinite(norm) and norm > 1e-9):
        raise ValueError(f"quaternion {tuple(q)!r} is zero or not finite")
    inv = 1.0 / norm
    return (q[0] * inv, q[1] * inv, q[2] * inv, q[3] * inv)


def quat_from_axis_angle(axis: Vec3, angle: float) -> Quat:
    """Rotation by `angle` (rad) about the unit vector `axis`."""
    half = 0.5 * angle
    s = math.sin(half)
    return (math.cos(half), s * axis[0], s * axis[1], s * axis[2])


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Body->NED attitude of Z-Y-X Euler angles (rad): yaw about z, pitch about y, roll about x."""
    q_yaw = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
    q_pitch = (math.cos(0.5 * pitch), 0.0, math.sin(0.5 * pitch), 0.0)
    q_roll = (math.cos(0.5 * roll), math.sin(0.5 * roll), 0.0, 0.0)
    return quat_mul(quat_mul(q_yaw, q_pitch), q_roll)


def quat_to_euler(q) -> Vec3:
    """(roll, pitch, yaw) in rad of a body->NED unit quaternion; yaw in (-pi, pi].

    From the rotation matrix R(q): pitch = -asin(R31), roll = atan2(R32, R33),
    yaw = atan2(R21, R11).
    """
    w, x, y, z = (float(v) for v in q)
    r31 = 2.0 * (x * z - w * y)
    r32 = 2.0 * (y * z + w * x)
    r33 = 1.0 - 2.0 * (x * x + y * y)
    r21 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (y * y + z * z)
    return (math.atan2(r32, r33), -math.asin(max(-1.0, min(1.0, r31))), math.atan2(r21, r11))


def quat_from_matrix_columns(c0: Vec3, c1: Vec3, c2: Vec3) -> Quat:
    """Unit quaternion (w >= 0) of the rotation matrix whose columns are c0, c1, c2."""
    x, y, z, w = Rotation.from_matrix(np.column_stack((c0, c1, c2))).as_quat()
    if w < 0.0:
        return (-float(w), -float(x), -float(y), -float(z))
    return (float(w), float(x), float(y), float(z))


def quat_to_matrix(q) -> np.ndarray:
    """The body->NED rotation matrix (3, 3) of a quaternion [w, x, y, z] (normalized first)."""
    w, x, y, z = quat_normalize(tuple(float(v) for v in q))
    return Rotation.from_quat((x, y, z, w)).as_matrix()
