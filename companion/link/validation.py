"""Whether a received message's values can be true (pure): checked before anything acts on
them (clock mapping, reboot detection, estimators, the state machine).

Only the types the companion acts on are checked, and only the fields it reads; a message
that fails is dropped whole and counted, with the reason. The bounds are far outside what a
flying multicopter reports, so a real autopilot never trips them.
"""

from __future__ import annotations

import math
from typing import Any

MAX_ANGLE_RAD = 2 * math.pi + 0.01  # ATTITUDE angles (yaw may be reported in 0..2 pi)
MAX_RATE_RAD_S = 100.0  # body rates: far beyond any airframe's gyro range
MAX_SPECIFIC_FORCE_M_S2 = 1000.0  # about 100 g
QUATERNION_NORM_TOLERANCE = 0.1
MAX_POSITION_M = 1e6
MAX_VELOCITY_M_S = 1000.0


RATES = ("rollspeed", "pitchspeed", "yawspeed")
# type -> (fields, largest magnitude, what they are), each group checked in turn
RANGES: dict[str, tuple[tuple[tuple[str, ...], float, str], ...]] = {
    "ATTITUDE": ((("roll", "pitch", "yaw"), MAX_ANGLE_RAD, "angles beyond 2 pi"),
                 (RATES, MAX_RATE_RAD_S, "body rates beyond 100 rad/s")),
    "ATTITUDE_QUATERNION": ((("q1", "q2", "q3", "q4"), 1.0 + QUATERNION_NORM_TOLERANCE,
                             "quaternion components beyond 1"),
                            (RATES, MAX_RATE_RAD_S, "body rates beyond 100 rad/s")),
    "HIGHRES_IMU": ((("xacc", "yacc", "zacc"), MAX_SPECIFIC_FORCE_M_S2,
                     "accelerations beyond 100 g"),
                    (("xgyro", "ygyro", "zgyro"), MAX_RATE_RAD_S,
                     "body rates beyond 100 rad/s")),
    "LOCAL_POSITION_NED": ((("x", "y", "z"), MAX_POSITION_M, "position beyond 1000 km"),
                           (("vx", "vy", "vz"), MAX_VELOCITY_M_S,
                            "velocity beyond 1000 m/s")),
    "NAMED_VALUE_FLOAT": ((("value",), math.inf, "value"),),
}


def invalid_reason(msg: Any) -> str | None:
    """Why this decoded message cannot be true, or None when its values pass."""
    mtype = msg.get_type()
    for fields, bound, what in RANGES.get(mtype, ()):
        values = [getattr(msg, name) for name in fields]
        if not all(math.isfinite(v) for v in values):
            return f"{what.split(' beyond')[0]} not finite"
        if any(abs(v) > bound for v in values):
            return what
    if mtype == "ATTITUDE_QUATERNION":
        norm = math.sqrt(msg.q1 ** 2 + msg.q2 ** 2 + msg.q3 ** 2 + msg.q4 ** 2)
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            return "quaternion not of unit length"
    return None
