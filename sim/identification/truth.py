"""The simulator's true state as each real SITL reports it over MAVLink, in one form.

ArduPilot SITL sends SIM_STATE (its physics' own attitude quaternion, NED speeds, altitude;
libraries/SITL/SITL.cpp `sim_state_send`); PX4 SIH sends HIL_STATE_QUATERNION from its
ground-truth topics (src/modules/mavlink/streams/HIL_STATE_QUATERNION.hpp: the
`vehicle_*_groundtruth` topics SIH publishes). The stand-in's own truth is its truth.csv.
Pure: a message's fields (a dict, as pymavlink's `to_dict`) in, a `TruthSample` out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# The message carrying each SITL's true state, by MAVLink name and id.
TRUTH_MESSAGE = {"ardupilot": ("SIM_STATE", 108), "px4": ("HIL_STATE_QUATERNION", 115)}


@dataclass(frozen=True)
class TruthSample:
    """True attitude (rad), height above mean sea level (m, up), vertical speed (m/s, up) and
    the horizontal velocity (m/s, north and east)."""

    roll: float
    pitch: float
    yaw: float
    alt_m: float
    climb_m_s: float
    quat_wxyz: tuple[float, float, float, float]
    north_m_s: float = 0.0
    east_m_s: float = 0.0


def euler_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of a body-to-NED quaternion."""
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def truth_from_message(fields: dict) -> TruthSample | None:
    """The true state a SIM_STATE or HIL_STATE_QUATERNION carries; None for other messages."""
    kind = fields.get("mavpackettype")
    if kind == "SIM_STATE":
        q = (fields["q1"], fields["q2"], fields["q3"], fields["q4"])
        return TruthSample(fields["roll"], fields["pitch"], fields["yaw"], fields["alt"],
                           -fields["vd"], q, fields["vn"], fields["ve"])
    if kind == "HIL_STATE_QUATERNION":
        q = tuple(fields["attitude_quaternion"])
        roll, pitch, yaw = euler_from_quat(*q)
        return TruthSample(roll, pitch, yaw, fields["alt"] * 1e-3, -fields["vz"] * 1e-2,
                           q, fields["vx"] * 1e-2, fields["vy"] * 1e-2)  # type: ignore[arg-type]
    return None
