"""The autopilot's message handlers: one per MAVLink message type it answers.

Each handler takes the `Autopilot` facade, the message and the link it came in on; replies
go to the facade's outbox (COMMAND_LONG/INT are dispatched in sim.autopilot.commands).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot import telemetry as tel
from sim.autopilot.commands import command, px4_mode_result
from sim.autopilot.mavconst import (
    CMD_DO_SET_MODE,
    CMD_SET_MODE_MESSAGE,
    MAV_TYPE_GCS,
    THROTTLE_IGNORE,
    UNSUPPORTED,
    WARNING,
)
from sim.autopilot.setpoints import (
    LocalSetpoint,
    Setpoint,
    check_attitude_target,
    check_local_target,
)

if TYPE_CHECKING:
    from sim.autopilot.core import Autopilot

Handler = Callable[["Autopilot", mavlink.MAVLink_message, int], None]


def on_heartbeat(ap: Autopilot, msg, link: int) -> None:
    ap.counters["peer_heartbeats"] += 1
    if msg.type == MAV_TYPE_GCS:  # data-link liveness (COM_DL_LOSS_T / FS_GCS)
        ap.gcs_heartbeat()


def on_set_mode(ap: Autopilot, msg, link: int) -> None:
    if msg.target_system not in (0, ap.sysid):
        return
    if ap.px4:
        if not msg.base_mode & modes.MODE_FLAG_CUSTOM_MODE_ENABLED:
            info = modes.from_set_mode_command(Dialect.PX4, msg.base_mode, math.nan, math.nan)
        else:
            info = modes.from_custom_mode(Dialect.PX4, msg.custom_mode)
        result = px4_mode_result(ap, info, msg.custom_mode)
        ap.ack(msg, link, CMD_DO_SET_MODE, result)
    else:
        info = modes.from_custom_mode(Dialect.ARDUPILOT, msg.custom_mode)
        result = ap.request_mode(info) if info else UNSUPPORTED
        ap.ack(msg, link, CMD_SET_MODE_MESSAGE, result)


def on_set_attitude_target(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    target = check_attitude_target(msg, ap.px4)
    if target is None:
        ap.counters["bad_setpoint"] += 1
        return
    thrust = target.thrust
    if ap.px4:
        thrust = min(max(thrust, 0.0), 1.0)
    mode = ap.mode.name
    if not ap.px4 and mode not in ("guided", "guided_nogps"):
        ap.counters["setpoint_ignored_mode"] += 1  # ArduPilot drops them silently
        return
    offboard = ap.offboard
    offboard.proof_of_life(ap.t_s)
    if target.type_mask & THROTTLE_IGNORE and offboard.setpoint is not None and ap.px4:
        thrust = offboard.setpoint.thrust
    offboard.setpoint = Setpoint(ap.t_s, target.type_mask, target.q, target.rates, thrust)
    offboard.local_setpoint = None  # the newest kind of setpoint is the one flown
    ap.counters["setpoints"] += 1
    if not ap.px4 and mode == "guided":
        ap.commander.state.ap_angle_mode = True  # a setpoint in GUIDED ends position hold


def on_set_position_target_local_ned(ap: Autopilot, msg, link: int) -> None:
    """Position or velocity offboard (MAVSDK set_position_ned / set_velocity_ned).

    Only MAV_FRAME_LOCAL_NED (1); needs a position estimate (ignored without)."""
    if not ap.addressed_to_me(msg):
        return
    if msg.coordinate_frame != 1 or not ap.s.position_available:
        ap.counters["position_target_ignored"] += 1
        return
    target = check_local_target(msg)
    if target is None:
        ap.counters["bad_setpoint"] += 1
        return
    kind, vector, yaw = target
    if kind == "position":  # the local frame to the truth's (docs/STANDIN.md: local origin)
        vector = vector + ap.telemetry.local_origin
    if not ap.px4 and ap.mode.name != "guided":
        ap.counters["setpoint_ignored_mode"] += 1
        return
    offboard = ap.offboard
    offboard.proof_of_life(ap.t_s)
    offboard.local_setpoint = LocalSetpoint(ap.t_s, kind, vector, yaw)
    offboard.setpoint = None
    ap.counters["position_targets"] += 1
    if not ap.px4:
        ap.commander.state.ap_angle_mode = True  # GUIDED now follows the target, not its hold


def on_command_long(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
              msg.param7]
    command(ap, msg, link, int(msg.command), [float(p) for p in params])


def on_command_int(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
              msg.z]
    command(ap, msg, link, int(msg.command), [float(p) for p in params])


# parameters ------------------------------------------------------------------------

def _param_value(ap: Autopilot, name: str) -> mavlink.MAVLink_param_value_message:
    pid, value, ptype, count, index = ap.params.wire(name)
    return mavlink.MAVLink_param_value_message(pid.encode(), value, ptype, count, index)


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


def on_param_request_list(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    for name in ap.params.names():
        ap.outbox.send(_param_value(ap, name), link)


def on_param_request_read(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    if msg.param_index >= 0:
        name = ap.params.name_at(msg.param_index)
    else:
        name = _param_id(msg.param_id)
        name = name if name in ap.params else None
    if name is None:
        ap.counters["param_unknown"] += 1
        return  # no reply for unknown ids (docs/WIRE.md §2.9)
    ap.outbox.send(_param_value(ap, name), link)


def on_param_set(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    name = _param_id(msg.param_id)
    echo, warning = ap.params.handle_set(name, float(msg.param_value), int(msg.param_type))
    if warning:
        ap.statustext(WARNING, warning)
    if echo:
        ap.outbox.send(_param_value(ap, name), link)
    else:
        ap.counters["param_set_refused"] += 1


# misc ------------------------------------------------------------------------------

def on_timesync(ap: Autopilot, msg, link: int) -> None:
    if msg.tc1 == 0:
        now_ns = int(round(ap.t_s * 1e9))
        ap.outbox.send(mavlink.MAVLink_timesync_message(now_ns, msg.ts1), link)


def on_ping(ap: Autopilot, msg, link: int) -> None:
    if msg.target_system == 0 and msg.target_component == 0:
        ap.outbox.send(mavlink.MAVLink_ping_message(
            msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()), link)


def on_mission_request_list(ap: Autopilot, msg, link: int) -> None:
    if not ap.addressed_to_me(msg):
        return
    mission_type = getattr(msg, "mission_type", 0)  # a MAVLink 2 extension field
    ap.outbox.send(mavlink.MAVLink_mission_count_message(
        msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type), link)


def on_ftp(ap: Autopilot, msg, link: int) -> None:
    """No MAVLink-FTP: NAK every request at once (FileNotFound) so MAVProxy falls back."""
    if msg.target_system not in (0, ap.sysid) or ap.s.silent_ftp:
        return
    req = list(msg.payload)
    seq = req[0] | (req[1] << 8)
    session, opcode = req[2], req[3]
    reply = [0] * 251
    nxt = (seq + 1) & 0xFFFF
    reply[0], reply[1] = nxt & 0xFF, nxt >> 8
    reply[2] = session
    reply[3] = 129  # NAK
    reply[4] = 1  # size
    reply[5] = opcode  # req_opcode
    reply[12] = 10  # FileNotFound
    ap.outbox.send(mavlink.MAVLink_file_transfer_protocol_message(
        0, msg.get_srcSystem(), msg.get_srcComponent(), reply), link)


def on_request_data_stream(ap: Autopilot, msg, link: int) -> None:
    if ap.px4 or not ap.addressed_to_me(msg):
        return  # PX4 ignores REQUEST_DATA_STREAM
    table = ap.links.get(link)
    if table is None:
        return
    rate = float(msg.req_message_rate) if msg.start_stop else 0.0
    groups = list(tel.AP_GROUPS) if msg.req_stream_id == 0 else [msg.req_stream_id]
    for group in groups:
        for msgid in tel.AP_GROUPS.get(group, ()):
            if ap.s.position_available or msgid not in tel.POSITION_MESSAGES:
                table.set_rate_hz(msgid, rate, ap.time_usec)


def on_rc_channels_override(ap: Autopilot, msg, link: int) -> None:
    """ArduPilot takes the sticks from RC_CHANNELS_OVERRIDE (the throttle is what its
    LOITER, ALT_HOLD and POSHOLD read); PX4 takes MANUAL_CONTROL instead and ignores it."""
    if ap.px4 or msg.target_system not in (0, ap.sysid):
        return
    ap.drivers.override_throttle(int(msg.chan3_raw))


HANDLERS: dict[str, Handler] = {
    "HEARTBEAT": on_heartbeat,
    "SET_MODE": on_set_mode,
    "SET_ATTITUDE_TARGET": on_set_attitude_target,
    "SET_POSITION_TARGET_LOCAL_NED": on_set_position_target_local_ned,
    "COMMAND_LONG": on_command_long,
    "COMMAND_INT": on_command_int,
    "PARAM_REQUEST_LIST": on_param_request_list,
    "PARAM_REQUEST_READ": on_param_request_read,
    "PARAM_SET": on_param_set,
    "TIMESYNC": on_timesync,
    "PING": on_ping,
    "MISSION_REQUEST_LIST": on_mission_request_list,
    "FILE_TRANSFER_PROTOCOL": on_ftp,
    "REQUEST_DATA_STREAM": on_request_data_stream,
    "RC_CHANNELS_OVERRIDE": on_rc_channels_override,
}


def setup_signing_refusal(ap: Autopilot, msg, keyed: bool) -> str | None:
    """Why a SETUP_SIGNING is not honoured (a counter's name), or None to install its key.

    As the autopilots do (docs/WIRE.md 5.3): addressed to us; once keyed, only when it is
    itself signed with the current key (an unsigned one is a stranger's, even where
    MAV_SIGN_CFG = 0 lets other unsigned traffic in); never while armed (ArduPilot refuses
    then, and a key change in flight would cut the companion off).
    """
    if msg.target_system not in (0, ap.sysid) or msg.target_component not in (0, ap.COMPID):
        return "setup_signing_not_for_us"
    if keyed and not msg.get_signed():
        return "setup_signing_refused_unsigned"
    if ap.armed:
        return "setup_signing_refused_armed"
    return None
