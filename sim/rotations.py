"""The stand-in's rotation helpers (docs/CONVENTIONS.md §2), its own and not the companion's.

Hamilton quaternions, scalar first (w, x, y, z), rotating body (FRD) vectors into NED; Euler
angles intrinsic Z-Y-X (yaw, then pitch, then roll), as MAVLink's ATTITUDE. The physics, the
flight controller, the autopilot and the renderer call them every step or frame, so they work
on plain floats (numpy's and scipy's per-call overheads would dominate); the tests check them
against scipy's Rotation.
"""

from __future__ import annotations

import math

import numpy as np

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
    """Unit quaternion (w >= 0) of the rotation matrix whose columns are c0, c1, c2.

    The diagonal gives four times each squared component (4 w^2 = 1 + tr R,
    4 x^2 = 1 + R11 - R22 - R33, ...); the largest is taken from it, the other three from the
    off-diagonal sums and differences divided by it (4 w x = R32 - R23, 4 x y = R12 + R21,
    ...), which keeps full precision at every angle, half turns included.
    """
    r11, r21, r31 = c0
    r12, r22, r32 = c1
    r13, r23, r33 = c2
    sizes = (1.0 + r11 + r22 + r33, 1.0 + r11 - r22 - r33, 1.0 - r11 + r22 - r33,
             1.0 - r11 - r22 + r33)
    k = max(range(4), key=sizes.__getitem__)
    s = 2.0 * math.sqrt(max(sizes[k], 1e-300))  # 4 times the largest component
    wx, wy, wz = r32 - r23, r13 - r31, r21 - r12
    xy, xz, yz = r12 + r21, r13 + r31, r23 + r32
    q = ((0.25 * s, wx / s, wy / s, wz / s), (wx / s, 0.25 * s, xy / s, xz / s),
         (wy / s, xy / s, 0.25 * s, yz / s), (wz / s, xz / s, yz / s, 0.25 * s))[k]
    w, x, y, z = quat_normalize(q)
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


def quat_to_matrix(q) -> np.ndarray:
    """The body->NED rotation matrix (3, 3) of a quaternion [w, x, y, z] (normalized first):
    R = (w^2 - |v|^2) I + 2 v v^T + 2 w [v]x."""
    w, x, y, z = quat_normalize(tuple(float(v) for v in q))
    d = w * w - (x * x + y * y + z * z)
    return np.array([
        [d + 2 * x * x, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), d + 2 * y * y, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), d + 2 * z * z],
    ])
