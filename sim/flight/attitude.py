"""The attitude and rate loops' geometry, in plain floats (they run every step).

Quaternions are (w, x, y, z), Hamilton, body(FRD) -> NED, as everywhere in the project
(docs/CONVENTIONS.md §2); the quaternion algebra is the stand-in's own, sim.rotations
(re-exported here for the flight code).
"""

from __future__ import annotations

import math

from sim.rotations import (  # noqa: F401  (re-exported for sim.flight)
    Quat,
    Vec3,
    quat_conj,
    quat_from_axis_angle,
    quat_from_euler,
    quat_from_matrix_columns,
    quat_mul,
    quat_normalize,
    quat_to_euler,
)


def body_z_in_ned(q: Quat) -> Vec3:
    """Third column of R(q): where the body z (thrust opposite) axis points in NED."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def tilt_angle(q: Quat) -> float:
    """Angle between body z and NED down."""
    return math.acos(max(-1.0, min(1.0, body_z_in_ned(q)[2])))


def limit_tilt(q: Quat, max_tilt_rad: float) -> Quat:
    """Same heading (the body x axis seen from above), tilt clamped to `max_tilt_rad`.

    The thrust axis is tipped back toward vertical in its own vertical plane, so the
    direction of the tilt is kept and only its size shrinks.
    """
    zx, zy, zz = body_z_in_ned(q)
    if math.acos(max(-1.0, min(1.0, zz))) <= max_tilt_rad:
        return q
    h = math.hypot(zx, zy)
    if h < 1e-12:  # upside down exactly: no tilt direction, pick north
        zx, zy, h = 1.0, 0.0, 1.0
    s, c = math.sin(max_tilt_rad), math.cos(max_tilt_rad)
    z_new = (s * zx / h, s * zy / h, c)
    w, x, y, z = q
    heading = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return attitude_from_thrust_dir((-z_new[0], -z_new[1], -z_new[2]), heading)


def attitude_from_thrust_dir(specific_thrust_ned: Vec3, yaw: float) -> Quat:
    """Attitude whose body -z carries `specific_thrust_ned` (points up in hover), heading yaw.

    PX4's bodyz-to-attitude construction: body y stays horizontal when possible.
    """
    fx, fy, fz = specific_thrust_ned
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    zb = (0.0, 0.0, 1.0) if n < 1e-6 else (-fx / n, -fy / n, -fz / n)
    yc = (-math.sin(yaw), math.cos(yaw), 0.0)
    # x_b = y_c x z_b
    xb = (yc[1] * zb[2] - yc[2] * zb[1], yc[2] * zb[0] - yc[0] * zb[2],
          yc[0] * zb[1] - yc[1] * zb[0])
    xn = math.sqrt(xb[0] ** 2 + xb[1] ** 2 + xb[2] ** 2)
    # Thrust horizontal along the heading's y axis: any x will do.
    xb = (math.cos(yaw), math.sin(yaw), 0.0) if xn < 1e-6 else (xb[0] / xn, xb[1] / xn,
                                                                 xb[2] / xn)
    yb = (zb[1] * xb[2] - zb[2] * xb[1], zb[2] * xb[0] - zb[0] * xb[2],
          zb[0] * xb[1] - zb[1] * xb[0])
    return quat_from_matrix_columns(xb, yb, zb)



def attitude_error_rates(q: Quat, q_sp: Quat, k_rp: float, k_yaw: float,
                         max_rate_rp: float, max_rate_yaw: float) -> Vec3:
    """Body rate setpoint from the attitude error (P on the error quaternion's vector part).

    The error is the rotation from the current to the desired attitude in body axes; the
    shorter way round is taken. Rates are clamped per axis.
    """
    # quat_mul(quat_conj(q), q_sp) written out (the same operations, without the calls)
    aw, ax, ay, az = q[0], -q[1], -q[2], -q[3]
    bw, bx, by, bz = q_sp
    e0 = aw * bw - ax * bx - ay * by - az * bz
    s = 2.0 if e0 >= 0 else -2.0
    rx = k_rp * s * (aw * bx + ax * bw + ay * bz - az * by)
    ry = k_rp * s * (aw * by - ax * bz + ay * bw + az * bx)
    rz = k_yaw * s * (aw * bz + ax * by - ay * bx + az * bw)
    # max(-m, min(m, r)) as comparisons (no builtin calls), NaN -> +m as before
    rx = rx if rx < max_rate_rp else max_rate_rp
    ry = ry if ry < max_rate_rp else max_rate_rp
    rz = rz if rz < max_rate_yaw else max_rate_yaw
    return (rx if rx > -max_rate_rp else -max_rate_rp,
            ry if ry > -max_rate_rp else -max_rate_rp,
            rz if rz > -max_rate_yaw else -max_rate_yaw)


class RateController:
    """PID on body rates, output angular acceleration (rad/s^2) per axis.

    Derivative on the measured rate (no setpoint kick), integrator clamped and frozen while
    the mixer saturates (anti-windup), reset while landed.
    """

    def __init__(self, kp: Vec3, ki: Vec3, kd: Vec3, i_limit: float, dt_s: float) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.i_limit = i_limit
        self.dt = dt_s
        self.integral = [0.0, 0.0, 0.0]
        self._prev: Vec3 | None = None

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._prev = None

    def update(self, rate_sp: Vec3, rate: Vec3, integrate: bool = True) -> Vec3:
        prev = self._prev if self._prev is not None else rate
        self._prev = rate
        kp, ki, kd, dt = self.kp, self.ki, self.kd, self.dt
        integral = self.integral
        e0, e1, e2 = rate_sp[0] - rate[0], rate_sp[1] - rate[1], rate_sp[2] - rate[2]
        if integrate:  # the three axes written out: this runs every physics step
            lim = self.i_limit
            v = integral[0] + ki[0] * e0 * dt
            integral[0] = -lim if v < -lim else (lim if v > lim else v)
            v = integral[1] + ki[1] * e1 * dt
            integral[1] = -lim if v < -lim else (lim if v > lim else v)
            v = integral[2] + ki[2] * e2 * dt
            integral[2] = -lim if v < -lim else (lim if v > lim else v)
        return (kp[0] * e0 + integral[0] - kd[0] * (rate[0] - prev[0]) / dt,
                kp[1] * e1 + integral[1] - kd[1] * (rate[1] - prev[1]) / dt,
                kp[2] * e2 + integral[2] - kd[2] * (rate[2] - prev[2]) / dt)


def shape_toward(shaped: Quat, target: Quat, alpha: float, dt: float) -> tuple[Quat, Vec3]:
    """One step of a first-order attitude shaping: move `shaped` the fraction `alpha` of the
    way to `target` (about the body-frame error axis, the shorter way) and return it with the
    body rate of that move (rad/s), the rate a shaped target feeds forward."""
    err = quat_mul(quat_conj(shaped), target)
    if err[0] < 0.0:
        err = (-err[0], -err[1], -err[2], -err[3])
    vx, vy, vz = err[1], err[2], err[3]
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    if s < 1e-12:
        return target, (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(s, err[0]) * alpha
    axis = (vx / s, vy / s, vz / s)
    moved = quat_normalize(quat_mul(shaped, quat_from_axis_angle(axis, angle)))
    rate = angle / dt
    return moved, (axis[0] * rate, axis[1] * rate, axis[2] * rate)
