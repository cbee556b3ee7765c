"""COMMAND_LONG / COMMAND_INT dispatch: one function per MAV_CMD the stand-in knows.

`command` runs one (or applies a configured wire fault: a forced result, no ACK) and sends
its COMMAND_ACK ahead of whatever the command itself produced (a requested message, texts).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot import telemetry as tel
from sim.autopilot.mavconst import (
    ACCEPTED,
    AP_FORCE_ARM,
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_FLIGHTTERMINATION,
    CMD_DO_LAND_START,
    CMD_DO_REPOSITION,
    CMD_DO_SET_MODE,
    CMD_GET_HOME_POSITION,
    CMD_GET_MESSAGE_INTERVAL,
    CMD_NAV_LAND,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_REQUEST_PROTOCOL_VERSION,
    CMD_SET_MESSAGE_INTERVAL,
    CRITICAL,
    DENIED,
    FAILED,
    PROTOCOL_VERSION_ID,
    PX4_FORCE,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
)

if TYPE_CHECKING:
    from sim.autopilot.core import Autopilot

# (autopilot, message, link, params 1..7) -> MAV_RESULT, or None for no ACK
Command = Callable[["Autopilot", mavlink.MAVLink_message, int, list[float]], "int | None"]


def command(ap: Autopilot, msg, link: int, cmd: int, p: list[float]) -> None:
    """Run MAV_CMD `cmd` with params `p` and acknowledge it on `link`."""
    ap.counters["commands"] += 1
    mark = len(ap.outbox)
    forced = ap.s.forced_results.get(cmd)
    result = forced if forced is not None else _run(ap, msg, link, cmd, p)
    if cmd in ap.s.no_ack_commands:
        ap.counters["ack_suppressed_fault"] += 1
        return
    if result is not None:
        # the ACK goes out before what the command produced (requested message, texts)
        ap.ack(msg, link, cmd, result)
        ap.outbox.move_last_to(mark)


def _run(ap: Autopilot, msg, link: int, cmd: int, p: list[float]) -> int | None:
    run = _COMMANDS.get(cmd)
    if run is None:
        return UNSUPPORTED
    return run(ap, msg, link, p)


def px4_mode_result(ap: Autopilot, info: modes.ModeInfo | None, custom_mode: int) -> int:
    """PX4's answer to a mode request by custom mode (an unknown AUTO sub-mode is refused,
    any other unknown one accepted without a change)."""
    main, _sub = modes.px4_decode(custom_mode)
    if info is None and main == modes.PX4_MAIN_AUTO:
        ap.statustext(CRITICAL, "Unsupported auto mode")
        return TEMPORARILY_REJECTED
    return ap.request_mode(info)


def _arm_disarm(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    if p[0] == 1.0:
        force = p[1] == (PX4_FORCE if ap.px4 else AP_FORCE_ARM)
        return ap.arm(force)
    if p[0] == 0.0:
        return ap.disarm(p[1] == PX4_FORCE)
    ap.statustext(CRITICAL, "Unsupported ARM_DISARM param")
    return UNSUPPORTED


def _set_mode(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    info = modes.from_set_mode_command(ap.dialect, p[0], p[1], p[2])
    if ap.px4:
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if base & 1 and math.isfinite(p[1]) and 0 <= p[1] <= 255:
            sub = int(p[2]) if math.isfinite(p[2]) and 0 <= p[2] <= 255 else 0
            return px4_mode_result(ap, info, modes.px4_custom_mode(int(p[1]), sub))
        if base & 1:
            return DENIED
        return ap.request_mode(info)
    if not (math.isfinite(p[0]) and int(p[0]) & 1):
        return UNSUPPORTED
    return ap.request_mode(info)


def _takeoff(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.takeoff_command(p[6])


def _land(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_mode(modes.resolve(ap.dialect, "land"))


def _return_to_launch(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_mode(modes.resolve(ap.dialect, "rtl"))


def _reposition(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    if not ap.px4:
        return UNSUPPORTED
    if not (math.isfinite(p[1]) and int(p[1]) & 1):
        return UNSUPPORTED
    return ap.request_mode(modes.resolve(Dialect.PX4, "hold"))


def _flight_termination(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    if p[0] > 0.5:
        ap.terminate()
    return ACCEPTED


def _land_start(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return UNSUPPORTED if ap.px4 else FAILED


def _reboot(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return DENIED if ap.armed else UNSUPPORTED


def _request_message(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_message(link, p[0])


def _request_capabilities(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_message(link, tel.AUTOPILOT_VERSION)


def _get_home_position(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_message(link, tel.HOME_POSITION)


def _request_protocol_version(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    return ap.request_message(link, PROTOCOL_VERSION_ID)


def _set_message_interval(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    table = ap.links.get(link)
    if table is None or not math.isfinite(p[0]) or not math.isfinite(p[1]):
        return FAILED
    msgid = int(p[0])
    if msgid == tel.HEARTBEAT:
        return ACCEPTED  # constant rate, never changed (docs/WIRE.md §1.4)
    if not ap.s.position_available and msgid in tel.POSITION_MESSAGES:
        return FAILED
    return ACCEPTED if table.set_interval(msgid, p[1], ap.time_usec) else FAILED


def _get_message_interval(ap: Autopilot, msg, link: int, p: list[float]) -> int:
    table = ap.links.get(link)
    if table is None or not math.isfinite(p[0]):
        return FAILED
    msgid = int(p[0])
    interval = 1_000_000 if msgid == tel.HEARTBEAT else table.get_interval(msgid)
    ap.outbox.send(mavlink.MAVLink_message_interval_message(msgid, interval), link)
    return ACCEPTED


_COMMANDS: dict[int, Command] = {
    CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    CMD_DO_SET_MODE: _set_mode,
    CMD_NAV_TAKEOFF: _takeoff,
    CMD_NAV_LAND: _land,
    CMD_NAV_RETURN_TO_LAUNCH: _return_to_launch,
    CMD_DO_REPOSITION: _reposition,
    CMD_DO_FLIGHTTERMINATION: _flight_termination,
    CMD_DO_LAND_START: _land_start,
    CMD_PREFLIGHT_REBOOT_SHUTDOWN: _reboot,
    CMD_REQUEST_MESSAGE: _request_message,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_capabilities,
    CMD_GET_HOME_POSITION: _get_home_position,
    CMD_REQUEST_PROTOCOL_VERSION: _request_protocol_version,
    CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
    CMD_GET_MESSAGE_INTERVAL: _get_message_interval,
}
