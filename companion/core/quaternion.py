"""Quaternions and rotation matrices of the companion (the stand-in has its own, sim/rotations.py).

Hamilton quaternions, scalar first (w, x, y, z), rotating body (FRD) to NED, as in
SET_ATTITUDE_TARGET.q and ATTITUDE_QUATERNION. Euler angles are Z-Y-X (yaw, pitch, roll), as
in the ATTITUDE message. The scalar helpers work on plain float tuples because the
companion's setpoint tick and attitude stream call them hundreds of times a second, where
numpy's per-call overhead would dominate; the matrix helpers return numpy arrays.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.errors import NonFiniteInput

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


def quat_mul(a: Quat, b: Quat) -> Quat:
    """The Hamilton product a b (apply b, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    """q / |q|; a zero or non-finite quaternion is an error, never a NaN attitude."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-9 and math.isfinite(n)):
        raise NonFiniteInput(f"quaternion {tuple(q)!r} is zero or not finite")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_axis_angle(axis: Vec3, angle: float) -> Quat:
    s = math.sin(0.5 * angle)
    return (math.cos(0.5 * angle), axis[0] * s, axis[1] * s, axis[2] * s)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Body->NED quaternion from Z-Y-X Euler angles (radians)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q) -> Vec3:
    """(roll, pitch, yaw) in radians of a body->NED quaternion; yaw in (-pi, pi]."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def quat_to_matrix(q) -> np.ndarray:
    """The body->NED rotation matrix of a quaternion (normalized first)."""
    # an attitude sample's float64 array converts at once (the same floats as one by one)
    values = q.tolist() if isinstance(q, np.ndarray) and q.dtype == np.float64 else q
    w, x, y, z = quat_normalize(tuple(float(v) for v in values))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix_columns(c0: Vec3, c1: Vec3, c2: Vec3) -> Quat:
    """Unit quaternion (w >= 0) of the rotation matrix with these columns (Shepperd's method)."""
    m00, m10, m20 = c0
    m01, m11, m21 = c1
    m02, m12, m22 = c2
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    q = quat_normalize(q)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z], w >= 0, of a rotation matrix."""
    R = np.asarray(R, float)
    return np.array(quat_from_matrix_columns(tuple(R[:, 0]), tuple(R[:, 1]), tuple(R[:, 2])))


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation from q0 (s = 0) to q1 (s = 1), along the shorter arc."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: linear interpolation is exact to rounding
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    q = (math.sin((1.0 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)
