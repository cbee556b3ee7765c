"""MAVLink 2 as the companion's link speaks it: pymavlink in v2 framing, the ids, commands
and results it uses, readable names for them, undecoded frames, and the link's errors."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported (docs/WIRE.md §4.6 item 4)

from pymavlink import mavutil  # noqa: E402

from companion.link import modes  # noqa: E402

if os.environ.get("MAVLINK20") != "1" or mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # pymavlink was imported before us without MAVLINK20: reload its dialect in v2 framing
    mavutil.set_dialect(getattr(mavutil, "current_dialect", "ardupilotmega"))
mavlink = mavutil.mavlink

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
AUTOPILOT_DIALECT_IDS = (modes.MAV_AUTOPILOT_PX4, modes.MAV_AUTOPILOT_ARDUPILOTMEGA)

# MAV_CMD
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
PX4_FORCE_MAGIC = 21196  # PX4 force arm/disarm; ArduPilot force disarm
ARDUPILOT_FORCE_ARM_MAGIC = 2989

# MAV_RESULT
RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
RESULT_FAILED = 4
RESULT_IN_PROGRESS = 5
RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
}
LANDED_STATE_NAMES = {0: "undefined", 1: "on ground", 2: "in air", 3: "taking off",
                      4: "landing"}
SYSTEM_STATUS_NAMES = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE",
                       5: "CRITICAL", 6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}
AUTOPILOT_VERSION_CAP_SET_ATTITUDE_TARGET = 64

MAVLINK2_MAGIC = 0xFD
MAVLINK2_HEADER_LEN = 10
MAVLINK_IFLAG_SIGNED = 0x01
MSG_NAMES = {msg_id: cls.msgname for msg_id, cls in mavlink.mavlink_map.items()}
CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink.mavlink_map.items()}


class RawFrame:
    """A valid MAVLink frame nobody asked to see decoded: its type and its bytes, decoded
    only if `MavlinkLink.last()` is asked for it."""

    __slots__ = ("msg_id", "name", "data")

    def __init__(self, msg_id: int, name: str, data: bytes) -> None:
        self.msg_id = msg_id
        self.name = name
        self.data = data


class LinkError(RuntimeError):
    """The link cannot do what was asked; the message says why in words."""


class NoAutopilot(LinkError):
    """No autopilot HEARTBEAT arrived in time."""


class ParamTimeout(LinkError):
    """The autopilot did not answer a parameter request (unknown name or wrong type)."""


class ParamRejected(LinkError):
    """The autopilot answered a PARAM_SET with a different value than the one sent."""


def command_name(command: int) -> str:
    entry = mavlink.enums.get("MAV_CMD", {}).get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {command}"


def message_id(name_or_id: str | int) -> int:
    """MAVLink message id for a name such as "ATTITUDE" (or an id, passed through)."""
    if isinstance(name_or_id, int):
        return name_or_id
    try:
        return int(getattr(mavlink, f"MAVLINK_MSG_ID_{name_or_id.upper()}"))
    except AttributeError:
        raise LinkError(f"unknown MAVLink message {name_or_id!r}") from None


def message_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"message {msg_id}"
