"""The failsafe's braking thrust (pure): a level setpoint whose thrust stops a vertical
flight-away before the autopilot's hold takes over (docs/SAFETY.md 12)."""

from __future__ import annotations

import math

from companion.core.actuation import ActuationLimits
from companion.core.thrust_model import GRAVITY, inverse_thrust_curve, thrust_curve

# The failsafe setpoint brakes the vertical speed (docs/SAFETY.md 12): a level hover at hover
# thrust keeps a flight-away's climb going until the autopilot's hold takes over. Its force is
# the weight less m v_up / BRAKE_TIME_CONSTANT_S, kept within BRAKE_FORCE_RATIO of the weight:
# 0.5 g of braking from 1.5 m/s up (the thrust stays well above zero, so the attitude loop
# keeps its authority), and at most 1.5 times the weight against a descent.
BRAKE_TIME_CONSTANT_S = 0.3
BRAKE_FORCE_RATIO = (0.5, 1.5)
# The failsafe's thrust may change this fast (normalized per s): the flight limit
# (limits.max_thrust_rate_per_s, 2/s) would take 0.3 s to come down from a climb's thrust,
# in which a 4 m/s climb rises another metre. 10/s is 0.2 per 20 ms tick, about the motors'
# own time constant (30 ms); the attitude is still limited at the flight's tilt rate.
FAILSAFE_THRUST_RATE_PER_S = 10.0


def braking_thrust(hover_u: float, climb_rate_m_s: float | None, limits: ActuationLimits
                   ) -> float:
    """The failsafe's normalized thrust, level: hover thrust less what brakes the measured
    climb rate (m/s up) in BRAKE_TIME_CONSTANT_S, within BRAKE_FORCE_RATIO of the weight and
    the thrust limits; hover thrust when the climb rate is unknown or zero."""
    if climb_rate_m_s is None or not math.isfinite(climb_rate_m_s) or climb_rate_m_s == 0.0:
        return hover_u
    lo, hi = BRAKE_FORCE_RATIO
    ratio = min(max(1.0 - climb_rate_m_s / (GRAVITY * BRAKE_TIME_CONSTANT_S), lo), hi)
    f = limits.motor_curve_factor
    u = inverse_thrust_curve(ratio * thrust_curve(hover_u, f), f)
    return min(max(u, limits.min_thrust), limits.max_thrust)
