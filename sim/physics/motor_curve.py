"""The stand-in's motor thrust curve and the normalized-thrust semantics (docs/WIRE.md §2.8).

Written from the documented convention, not shared with the companion: a cross-check test
(tests/sim/test_standin_models_agree.py) holds the two to the same numbers.

- A motor at command u in [0, 1] makes the relative thrust c(u) = u ((1 - f) + f u) of its
  maximum, f the curve factor (PX4's THR_MDL_FAC; 0 is linear).
- A normalized collective thrust T means the total force m g c(T) / c(T_h) along body -z,
  T_h the hover thrust parameter (MPC_THR_HOVER / MOT_THST_HOVER): hover at T_h is true by
  construction for the nominal vehicle, whose motors together make m g / c(T_h) at most.

Plain floats: the physics and the mixer call these every physics step.
"""

from __future__ import annotations

import math

# Standard gravity (m/s^2): the autopilot's nominal g in the hover semantics.
STANDARD_GRAVITY = 9.80665


def relative_thrust(u: float, curve_factor: float) -> float:
    """c(u): the fraction of its maximum thrust a motor makes at command u."""
    return u * ((1.0 - curve_factor) + curve_factor * u)


def command_for_relative_thrust(c: float, curve_factor: float) -> float:
    """The command u >= 0 with relative_thrust(u) = c (c <= 0 gives 0).

    The root of f u^2 + (1 - f) u - c = 0 in the cancellation-free form
    u = 2 c / ((1 - f) + sqrt((1 - f)^2 + 4 f c)), which is also right at f = 0.
    """
    if not c > 0.0:  # no thrust (and f = 1, where the form below is 0 / 0)
        return 0.0
    b = 1.0 - curve_factor
    return 2.0 * c / (b + math.sqrt(b * b + 4.0 * curve_factor * c))


def collective_force_n(thrust_norm: float, mass_kg: float, hover_thrust: float,
                       curve_factor: float, gravity: float = STANDARD_GRAVITY) -> float:
    """Total force (N) a normalized collective thrust means: m g c(T) / c(T_h)."""
    return mass_kg * gravity * relative_thrust(thrust_norm, curve_factor) / relative_thrust(
        hover_thrust, curve_factor)


def collective_for_force(force_n: float, mass_kg: float, hover_thrust: float,
                         curve_factor: float, gravity: float = STANDARD_GRAVITY) -> float:
    """The normalized collective thrust that means `force_n` (inverse of collective_force_n)."""
    wanted = force_n / (mass_kg * gravity) * relative_thrust(hover_thrust, curve_factor)
    return command_for_relative_thrust(wanted, curve_factor)
