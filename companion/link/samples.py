"""pymavlink messages to the port's typed samples (`companion.link.port`).

The arithmetic is the service's own (the flights depend on it bit for bit): time_boot_ms / 1000
and time_usec / 1e6 as floats, ATTITUDE's Euler angles through `quat_from_euler`.
"""

from __future__ import annotations

import math
from typing import Any

from companion.core.quaternion import quat_from_euler
from companion.link.port import (
    AttitudeSample,
    AutopilotVersion,
    ImuSample,
    NamedInt,
    PositionStamp,
    Statustext,
)

HIGHRES_IMU_ACCEL_GYRO_BITS = 0x3F  # xacc..zacc, xgyro..zgyro updated (docs/WIRE.md §4.5)


def boot_s(time_boot_ms: int) -> float:
    return int(time_boot_ms) / 1000.0


def attitude_from_quaternion(msg: Any) -> AttitudeSample:
    """ATTITUDE_QUATERNION."""
    return AttitudeSample(boot_s(msg.time_boot_ms), (msg.q1, msg.q2, msg.q3, msg.q4),
                          (msg.rollspeed, msg.pitchspeed, msg.yawspeed))


def attitude_from_euler(msg: Any) -> AttitudeSample:
    """ATTITUDE (Z-Y-X Euler angles)."""
    return AttitudeSample(boot_s(msg.time_boot_ms), quat_from_euler(msg.roll, msg.pitch, msg.yaw),
                          (msg.rollspeed, msg.pitchspeed, msg.yawspeed))


def imu_sample(msg: Any) -> ImuSample:
    """HIGHRES_IMU."""
    valid = (int(msg.fields_updated) & HIGHRES_IMU_ACCEL_GYRO_BITS
             == HIGHRES_IMU_ACCEL_GYRO_BITS)
    return ImuSample(int(msg.time_usec) / 1e6,
                     (float(msg.xacc), float(msg.yacc), float(msg.zacc)), valid)


def position_stamp(msg: Any) -> PositionStamp:
    """LOCAL_POSITION_NED."""
    z, vz = float(msg.z), float(msg.vz)
    p = (float(msg.x), float(msg.y), z)
    v = (float(msg.vx), float(msg.vy), vz)
    return PositionStamp(boot_s(msg.time_boot_ms), z if math.isfinite(z) else None,
                         vz if math.isfinite(vz) else None,
                         p if all(map(math.isfinite, p)) else None,
                         v if all(map(math.isfinite, v)) else None)


def named_int(msg: Any, from_autopilot: bool = True) -> NamedInt:
    return NamedInt(int(msg.time_boot_ms), str(msg.name).rstrip("\x00"), int(msg.value),
                    from_autopilot)


def statustext(msg: Any) -> Statustext:
    return Statustext(int(msg.severity), str(msg.text).rstrip("\x00"))


def autopilot_version(msg: Any) -> AutopilotVersion:
    return AutopilotVersion(
        flight_sw_version=int(msg.flight_sw_version),
        # a list of ints (pymavlink) or bytes
        flight_custom_version=bytes(int(b) & 0xFF for b in msg.flight_custom_version),
        board_version=int(msg.board_version),
        capabilities=int(msg.capabilities),
    )
