"""Quad X motor mixer and the normalized-thrust semantics of docs/WIRE.md §2.8.

Normalized collective thrust T in [0, 1] means a total force m g c(T) / c(T_h) along body
-z, with c(u) = f u^2 + (1 - f) u the motor curve and T_h the hover thrust parameter; each
motor at command u makes F_max c(u) with 4 F_max c(T_h) = m g. The mixer works in relative
thrust per motor (c(u), 0..1) and linearises with the inverse curve at the end.

Saturation priority (like PX4 without airmode): roll/pitch first, then collective thrust,
then yaw. Roll/pitch differential is shrunk only if it alone does not fit in [0, 1]; the
collective is shifted down (never up above the request) to make room; yaw gets what is left.
"""

from __future__ import annotations

import math

from sim.physics.motor_curve import (
    collective_for_force,
    collective_force_n,
    command_for_relative_thrust,
    relative_thrust,
)
from sim.physics.multicopter import MOTOR_DIRECTIONS


def hover_relative_thrust(hover_thrust: float, curve_factor: float) -> float:
    return relative_thrust(hover_thrust, curve_factor)


def thrust_norm_to_force(thrust_norm: float, mass_kg: float, hover_thrust: float,
                         curve_factor: float = 0.0, gravity: float = 9.80665) -> float:
    """Total force (N) the autopilot intends for a normalized thrust (docs/WIRE.md §2.8)."""
    return collective_force_n(min(1.0, max(0.0, thrust_norm)), mass_kg, hover_thrust,
                              curve_factor, gravity)


def force_to_thrust_norm(force_n: float, mass_kg: float, hover_thrust: float,
                         curve_factor: float = 0.0, gravity: float = 9.80665) -> float:
    """Inverse of `thrust_norm_to_force`, clipped to [0, 1]."""
    return min(1.0, max(0.0, collective_for_force(max(0.0, force_n), mass_kg, hover_thrust,
                                                  curve_factor, gravity)))


class QuadXMixer:
    """Collective + body torques -> four motor commands in [0, 1] (PX4 quad X order)."""

    def __init__(self, max_thrust_per_motor_n: float, arm_length_m: float,
                 yaw_moment_per_thrust_m: float, curve_factor: float) -> None:
        if max_thrust_per_motor_n <= 0 or arm_length_m <= 0 or yaw_moment_per_thrust_m <= 0:
            raise ValueError("mixer needs positive max thrust, arm length and yaw moment")
        self.f_max = max_thrust_per_motor_n
        self.curve = curve_factor
        d = arm_length_m / math.sqrt(2.0)
        # Inverse of the (square, symmetric) effectiveness matrix: per-motor relative thrust
        # per N m of roll, pitch and yaw torque. Roll = -sum(y F), pitch = sum(x F),
        # yaw = sum(spin k F).
        self._roll = tuple(-sy / (4.0 * d * self.f_max) for sx, sy, _ in MOTOR_DIRECTIONS)
        self._pitch = tuple(sx / (4.0 * d * self.f_max) for sx, sy, _ in MOTOR_DIRECTIONS)
        self._yaw = tuple(s / (4.0 * yaw_moment_per_thrust_m * self.f_max)
                          for _, _, s in MOTOR_DIRECTIONS)
        self.saturated = False

    def mix(self, collective_rel: float, torque: tuple[float, float, float]) -> list[float]:
        """collective_rel: per-motor relative thrust c(T) wanted; torque: N m, body FRD."""
        # The four motors written out (this runs every physics step): the same operations,
        # in the same order, as the per-motor loops they replace; min/max as comparisons
        # that pick the same element (the first of equals, NaN as the builtins do).
        c = 0.0 if not collective_rel > 0.0 else (1.0 if collective_rel > 1.0 else collective_rel)
        tx, ty, tz = torque
        ro, pi, ya = self._roll, self._pitch, self._yaw
        r0, r1 = tx * ro[0] + ty * pi[0], tx * ro[1] + ty * pi[1]
        r2, r3 = tx * ro[2] + ty * pi[2], tx * ro[3] + ty * pi[3]
        y0, y1, y2, y3 = tz * ya[0], tz * ya[1], tz * ya[2], tz * ya[3]
        saturated = False
        lo = r0
        if r1 < lo:
            lo = r1
        if r2 < lo:
            lo = r2
        if r3 < lo:
            lo = r3
        hi = r0
        if r1 > hi:
            hi = r1
        if r2 > hi:
            hi = r2
        if r3 > hi:
            hi = r3
        if hi - lo > 1.0:
            s = 1.0 / (hi - lo)
            r0, r1, r2, r3 = r0 * s, r1 * s, r2 * s, r3 * s
            lo, hi = lo * s, hi * s
            saturated = True
        if c + hi > 1.0:
            c = 1.0 - hi
            saturated = True
        if c + lo < 0.0:
            # Not enough thrust for the differential: shrink roll/pitch (no thrust boost,
            # which would climb when the pilot asked for little).
            s = c / -lo if lo < 0 else 0.0
            r0, r1, r2, r3 = r0 * s, r1 * s, r2 * s, r3 * s
            saturated = True
        # Yaw: largest fraction of the request that keeps every motor in range.
        k = 1.0
        for r, y in ((r0, y0), (r1, y1), (r2, y2), (r3, y3)):
            if y > 1e-12:
                room = (1.0 - c - r) / y
            elif y < -1e-12:
                room = (c + r) / -y
            else:
                continue
            if room < k:
                k = room
        if k < 1.0:
            k = k if k > 0.0 else 0.0
            saturated = True
        self.saturated = saturated
        m0, m1, m2, m3 = c + r0 + k * y0, c + r1 + k * y1, c + r2 + k * y2, c + r3 + k * y3
        m0 = 0.0 if m0 < 0.0 else (1.0 if m0 > 1.0 else m0)
        m1 = 0.0 if m1 < 0.0 else (1.0 if m1 > 1.0 else m1)
        m2 = 0.0 if m2 < 0.0 else (1.0 if m2 > 1.0 else m2)
        m3 = 0.0 if m3 < 0.0 else (1.0 if m3 > 1.0 else m3)
        f = self.curve
        if f > 1e-9:
            inverse = command_for_relative_thrust
            return [inverse(m0, f), inverse(m1, f), inverse(m2, f), inverse(m3, f)]
        return [m0, m1, m2, m3]
