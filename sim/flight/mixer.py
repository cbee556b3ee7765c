"""Quad X motor mixer and the normalized-thrust semantics of MAVLINK.md 2.8.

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

from companion.core.thrust_model import (
    newtons_to_thrust,
    thrust_curve,
    thrust_to_newtons,
)
from sim.physics.multicopter import MOTOR_DIRECTIONS


def hover_relative_thrust(hover_thrust: float, curve_factor: float) -> float:
    return thrust_curve(hover_thrust, curve_factor)


def thrust_norm_to_force(thrust_norm: float, mass_kg: float, hover_thrust: float,
                         curve_factor: float = 0.0, gravity: float = 9.80665) -> float:
    """Total force (N) the autopilot intends for a normalized thrust (MAVLINK.md 2.8)."""
    return thrust_to_newtons(min(1.0, max(0.0, thrust_norm)), mass_kg, hover_thrust, curve_factor,
                             gravity)


def force_to_thrust_norm(force_n: float, mass_kg: float, hover_thrust: float,
                         curve_factor: float = 0.0, gravity: float = 9.80665) -> float:
    """Inverse of `thrust_norm_to_force`, clipped to [0, 1]."""
    return min(1.0, max(0.0, newtons_to_thrust(max(0.0, force_n), mass_kg, hover_thrust,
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
        c = 0.0 if not collective_rel > 0.0 else (1.0 if collective_rel > 1.0 else collective_rel)
        tx, ty, tz = torque
        ro, pi, ya = self._roll, self._pitch, self._yaw
        rp = [tx * ro[0] + ty * pi[0], tx * ro[1] + ty * pi[1],
              tx * ro[2] + ty * pi[2], tx * ro[3] + ty * pi[3]]
        yw = [tz * ya[0], tz * ya[1], tz * ya[2], tz * ya[3]]
        saturated = False
        lo, hi = min(rp), max(rp)
        if hi - lo > 1.0:
            s = 1.0 / (hi - lo)
            rp = [v * s for v in rp]
            lo, hi = lo * s, hi * s
            saturated = True
        if c + hi > 1.0:
            c = 1.0 - hi
            saturated = True
        if c + lo < 0.0:
            # Not enough thrust for the differential: shrink roll/pitch (no thrust boost,
            # which would climb when the pilot asked for little).
            s = c / -lo if lo < 0 else 0.0
            rp = [v * s for v in rp]
            saturated = True
        # Yaw: largest fraction of the request that keeps every motor in range.
        k = 1.0
        for i in range(4):
            y = yw[i]
            if y > 1e-12:
                room = (1.0 - c - rp[i]) / y
            elif y < -1e-12:
                room = (c + rp[i]) / -y
            else:
                continue
            if room < k:
                k = room
        if k < 1.0:
            k = k if k > 0.0 else 0.0
            saturated = True
        self.saturated = saturated
        out = [c + rp[0] + k * yw[0], c + rp[1] + k * yw[1], c + rp[2] + k * yw[2],
               c + rp[3] + k * yw[3]]
        out = [0.0 if r < 0.0 else (1.0 if r > 1.0 else r) for r in out]
        f = self.curve
        if f > 1e-9:
            # inverse_thrust_curve written out (f > 1e-12 here): the same operations
            b = 1.0 - f
            bb, f4, f2 = b * b, 4.0 * f, 2.0 * f
            out = [(-b + math.sqrt(bb + f4 * r)) / f2 for r in out]
        return out
