"""Normalized thrust and force: the motor curve both autopilots use (docs/WIRE.md §2.8).

A motor command u in [0, 1] gives a relative thrust c(u) = f u^2 + (1 - f) u (PX4's
THR_MDL_FAC f; 0 is linear). A normalized collective thrust T means the total force
m g c(T) / c(T_h), with T_h the hover thrust. The companion's actuation and hover-thrust
estimate use it; the stand-in has its own implementation (sim/physics/motor_curve.py), so a
convention error cannot cancel out between them.
"""

from __future__ import annotations

import math

GRAVITY = 9.80665


def thrust_curve(u: float, f: float) -> float:
    """Relative thrust of a motor command u (0..1) for curve factor f."""
    return f * u * u + (1.0 - f) * u


def inverse_thrust_curve(c: float, f: float) -> float:
    """The command u with thrust_curve(u, f) = c (the positive root)."""
    if f <= 1e-12:
        return c
    b = 1.0 - f
    # the positive root (-b + sqrt(b^2 + 4 f c)) / (2 f), written without its cancellation
    # (for a small f the textbook form loses most of its digits)
    return 2.0 * c / (b + math.sqrt(b * b + 4.0 * f * c))


def thrust_to_newtons(u: float, mass_kg: float, hover_thrust: float, f: float = 0.0,
                      gravity: float = GRAVITY) -> float:
    """Total force (N) of normalized thrust u for a vehicle whose hover thrust is `hover_thrust`."""
    return mass_kg * gravity * thrust_curve(u, f) / thrust_curve(hover_thrust, f)


def newtons_to_thrust(force_n: float, mass_kg: float, hover_thrust: float, f: float = 0.0,
                      gravity: float = GRAVITY) -> float:
    """Normalized thrust that produces `force_n` (the inverse of `thrust_to_newtons`)."""
    return inverse_thrust_curve(force_n / (mass_kg * gravity) * thrust_curve(hover_thrust, f), f)
