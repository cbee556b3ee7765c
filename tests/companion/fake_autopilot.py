"""A small scripted fake autopilot over UDP loopback, for the link and CLI tests.

Not the stand-in (that is `sim/`): no physics, just enough MAVLink behaviour to exercise the
companion's link: HEARTBEAT (PX4 or ArduPilot), COMMAND_ACKs with scripted refusals and
silences, STATUSTEXT reasons, mode / arm state that the HEARTBEAT then reports, parameters in
each dialect's encoding, SET_MESSAGE_INTERVAL streams, TIMESYNC replies, and optional extra
traffic (a GCS heartbeat, garbage bytes) to test the filters. Runs in a background thread.

`FakePort` is the other kind of fake: an in-process autopilot behind the service's typed
port (`companion.link.port.AutopilotPort`), for the service's parts without any MAVLink.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from companion.link import modes  # noqa: E402
from companion.link.clock import AutopilotClock  # noqa: E402
from companion.link.control_socket import (  # noqa: E402
    ControlRefused,
    ControlServer,
    register_link_commands,
)
from companion.link.mavlink_link import MavlinkLink, ParamTimeout  # noqa: E402
from companion.link.params import (  # noqa: E402
    PARAM_INT32,
    PARAM_REAL32,
    ParamValue,
    decode_value,
    encode_value,
)
from companion.link.port import (  # noqa: E402
    AutopilotIdentity,
    AutopilotVersion,
    HeartbeatState,
    ModeAccepted,
)
from companion.link.results import CommandResult, StreamCheck  # noqa: E402

mavlink = mavutil.mavlink


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PX4_PARAMS = {
    "COM_OF_LOSS_T": (1.0, PARAM_REAL32), "COM_OBL_RC_ACT": (0, PARAM_INT32),
    "MPC_THR_HOVER": (0.5, PARAM_REAL32), "MIS_TAKEOFF_ALT": (2.5, PARAM_REAL32),
    "COM_DISARM_PRFLT": (10.0, PARAM_REAL32),
}
AP_PARAMS = {
    "GUID_OPTIONS": (0, PARAM_INT32), "GUID_TIMEOUT": (3.0, PARAM_REAL32),
    "ATC_ANGLE_BOOST": (1, 2), "MOT_THST_HOVER": (0.35, PARAM_REAL32),
}


@dataclass
class Script:
    """Knobs a test turns to make the fake misbehave."""

    deny_arm_text: str | None = None  # refuse arming with this STATUSTEXT
    silent_commands: set[int] = field(default_factory=set)  # never ACK these
    ack_without_change: set[int] = field(default_factory=set)  # ACK ACCEPTED, change nothing
    deny_modes_when_armed: set[str] = field(default_factory=set)
    in_progress_first: set[int] = field(default_factory=set)  # IN_PROGRESS, then ACCEPTED
    gcs_heartbeats: bool = False  # also emit a GCS heartbeat from 255/190
    garbage: bool = False  # also emit junk bytes and a frame with a broken CRC


class FakeAutopilot:
    """A fake PX4 or ArduPilot that sends to `127.0.0.1:companion_port` (udpout)."""

    def __init__(self, companion_port: int, dialect: str = "px4", system_id: int = 1,
                 heartbeat_hz: float = 5.0, boot_offset_s: float = 100.0,
                 script: Script | None = None) -> None:
        self.dialect = modes.check_dialect(dialect)
        self.system_id = system_id
        self.heartbeat_hz = heartbeat_hz
        self.script = script or Script()
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{companion_port}", source_system=system_id, source_component=1)
        self.gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{companion_port}", source_system=255, source_component=190)
        self.boot = time.monotonic() - boot_offset_s  # our "time since boot" is not theirs
        self.mode = modes.resolve(self.dialect, "hold" if dialect == "px4" else "stabilize")
        self.armed = False
        table = PX4_PARAMS if dialect == "px4" else AP_PARAMS
        self.params = {k: [v, t] for k, (v, t) in table.items()}
        self.intervals: dict[int, float] = {}  # msg id -> period s
        self._next_send: dict[int, float] = {}
        self.received: list = []
        self.setpoints: list = []
        self.commands: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fake-autopilot")
        self._in_progress_sent: set[int] = set()

    # ----------------------------------------------------------------------------- life
    def start(self) -> FakeAutopilot:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()
        self.gcs.close()

    def __enter__(self) -> FakeAutopilot:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.boot) * 1000)

    def restart(self, default_streams: dict[int, float] | None = None) -> None:
        """Come back from a reboot: time since boot from zero, only `default_streams`
        (message id -> period s) streaming, and a HEARTBEAT at once."""
        self.boot = time.monotonic()
        self.intervals.clear()
        self._next_send.clear()
        for msg_id, period_s in (default_streams or {}).items():
            self.intervals[msg_id] = period_s
        self._heartbeat()

    # ----------------------------------------------------------------------------- loop
    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + 1.0 / self.heartbeat_hz
            for msg_id, period in list(self.intervals.items()):
                if now >= self._next_send.get(msg_id, 0.0):
                    self._stream(msg_id)
                    self._next_send[msg_id] = max(self._next_send.get(msg_id, now) + period,
                                                  now - period)
            while True:
                msg = self.conn.recv_msg()
                if msg is None:
                    break
                self._handle(msg)
            time.sleep(0.001)

    def _heartbeat(self) -> None:
        base = self.mode.base_mode(self.armed)
        autopilot = (modes.MAV_AUTOPILOT_PX4 if self.dialect == "px4"
                     else modes.MAV_AUTOPILOT_ARDUPILOTMEGA)
        self.conn.mav.heartbeat_send(2, autopilot, base, self.mode.custom_mode,
                                     4 if self.armed else 3)
        if self.script.gcs_heartbeats:
            self.gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
        if self.script.garbage:
            self.conn.write(b"\x00\x13\x37 not mavlink at all \xfe\xfd")
            buf = bytearray(mavlink.MAVLink_system_time_message(0, self.boot_ms()).pack(
                self.conn.mav))
            buf[-1] ^= 0xFF  # break the CRC
            self.conn.write(bytes(buf))

    def _stream(self, msg_id: int) -> None:
        t = self.boot_ms()
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            self.conn.mav.attitude_send(t, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.conn.mav.attitude_quaternion_send(t, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif msg_id == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            self.conn.mav.highres_imu_send(t * 1000, 0, 0, -9.81, 0, 0, 0, 0.2, 0, 0.4,
                                           1013.0, 0, 0, 20.0, 0x3F)
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.conn.mav.extended_sys_state_send(0, 2 if self.armed else 1)
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            self.conn.mav.system_time_send(int(time.time() * 1e6), t)

    def statustext(self, severity: int, text: str) -> None:
        self.conn.mav.statustext_send(severity, text.encode()[:50])

    def _ack(self, msg, result: int) -> None:
        self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                       msg.get_srcComponent())

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.received.append(msg)
        if mtype == "SET_ATTITUDE_TARGET":
            self.setpoints.append((time.monotonic(), msg))
        elif mtype == "COMMAND_LONG":
            self.commands.append(msg)
            self._command(msg)
        elif mtype == "PARAM_REQUEST_READ":
            self._param_read(msg.param_id)
        elif mtype == "PARAM_SET":
            entry = self.params.get(msg.param_id)
            if entry is None or entry[1] != msg.param_type:
                return  # PX4: unknown name or wrong type -> no reply
            entry[0] = decode_value(self.dialect, msg.param_value, msg.param_type)
            self._param_read(msg.param_id)
        elif mtype == "TIMESYNC" and msg.tc1 == 0:
            self.conn.mav.timesync_send(self.boot_ms() * 1_000_000, msg.ts1)

    def _param_read(self, name: str) -> None:
        entry = self.params.get(name)
        if entry is None:
            return
        value, ptype = entry
        names = list(self.params)
        self.conn.mav.param_value_send(name.encode(), encode_value(self.dialect, value, ptype),
                                       ptype, len(names), names.index(name))

    def _streaming_setpoints(self) -> bool:
        recent = [t for t, _ in self.setpoints if time.monotonic() - t < 1.0]
        return len(recent) >= 2

    def _command(self, msg) -> None:
        cmd = msg.command
        s = self.script
        if cmd in s.silent_commands:
            return
        if cmd in s.in_progress_first and cmd not in self._in_progress_sent:
            self._in_progress_sent.add(cmd)
            self._ack(msg, 5)
            time.sleep(0.2)
        if cmd in s.ack_without_change:
            self._ack(msg, 0)
            return
        if cmd == 176:  # DO_SET_MODE
            info = modes.from_set_mode_command(self.dialect, msg.param1, msg.param2,
                                               msg.param3)
            if info is None:
                self._ack(msg, 3)
                return
            refuse = info.name in s.deny_modes_when_armed or (
                info.name == "offboard" and not self._streaming_setpoints())
            if self.armed and refuse:
                self.statustext(2, f"Switching to {info.label} is currently not available")
                self._ack(msg, 1 if self.dialect == "px4" else 4)
                return
            self.mode = info
            self._ack(msg, 0)
        elif cmd == 400:  # ARM_DISARM
            if msg.param1 == 1:
                if s.deny_arm_text and msg.param2 not in (21196, 2989):
                    self.statustext(2, s.deny_arm_text)
                    self._ack(msg, 1 if self.dialect == "px4" else 4)
                    return
                self.armed = True
            else:
                self.armed = False
            self._ack(msg, 0)
        elif cmd == 511:  # SET_MESSAGE_INTERVAL
            msg_id, interval = int(msg.param1), msg.param2
            supported = {30, 31, 105, 245, 2}
            if msg_id not in supported:
                self._ack(msg, 4)
                return
            if interval < 0:
                self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = max(interval, 1000.0) / 1e6
            self._ack(msg, 0)
        elif cmd == 22:  # NAV_TAKEOFF
            if not self.armed:
                self.statustext(2, "Takeoff denied: disarmed")
                self._ack(msg, 1 if self.dialect == "px4" else 4)
                return
            if self.dialect == "px4":
                self.mode = modes.resolve("px4", "takeoff")
            self._ack(msg, 0)
        elif cmd == 512:  # REQUEST_MESSAGE
            if int(msg.param1) == 148:
                self._ack(msg, 0)
                self.conn.mav.autopilot_version_send(
                    58575, 0x010F04FF, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)
            else:
                self._ack(msg, 2)
        else:
            self._ack(msg, 3)


def bytewise(value: int) -> float:
    """An int32 as PX4 puts it into a float field."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


class CompanionThread:
    """A minimal companion in a thread: a link (to the fake or the stand-in) plus a control
    socket with engage/disengage/status handlers, for the CLI tests."""

    def __init__(self, url: str, socket_path) -> None:
        self.url = url
        self.socket_path = socket_path
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.state = "ready"
        self._stop: asyncio.Event | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main())
        except BaseException as exc:  # surfaced by __enter__
            self.error = exc
            self.ready.set()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        link = MavlinkLink(self.url)
        await link.connect(5.0)
        server = ControlServer(self.socket_path)
        register_link_commands(server, link)

        async def engage(args):
            if not (link.heartbeat and link.heartbeat.armed):
                raise ControlRefused("the autopilot is not armed")
            self.state = "engaged"
            return {"state": self.state}

        async def disengage(args):
            self.state = "ready"
            return {"state": self.state, "detail": "streaming a level setpoint"}

        async def status(args):
            return {"companion": {"state": self.state}, "link": link.snapshot()}

        for op, fn in (("engage", engage), ("disengage", disengage), ("status", status)):
            server.register(op, fn)
        async with server:
            self.ready.set()
            await self._stop.wait()
        await link.close()

    def __enter__(self) -> CompanionThread:
        self.thread.start()
        self.ready.wait(10)
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(5)


class FakePort:
    """An autopilot behind the service's port, in-process (no socket, no pymavlink): it
    implements `companion.link.port.AutopilotPort`. A test pushes typed samples
    (`push_heartbeat`, `push`) and reads what the service sent (`sent`, `mode_requests`)."""

    def __init__(self, dialect: str = "px4") -> None:
        autopilot = modes.MAV_AUTOPILOT_PX4 if dialect == "px4" else modes.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.identity: AutopilotIdentity | None = AutopilotIdentity(1, 1, dialect, 2, autopilot)
        self.heartbeat: HeartbeatState | None = None
        self.mode_accepted: ModeAccepted | None = None
        self.is_open = False
        self.closed_reason: str | None = None
        self.autopilot_clock = AutopilotClock()
        self.tick_gate = False
        self.t_ms = 0
        self.landed: int | None = None
        self.version: AutopilotVersion | None = AutopilotVersion(0x010E03FF, bytes(8), 0, 64)
        self.params: dict[str, float | int] = {}
        self.streams: dict[str, float] = {}
        self.mode_requests: list[str] = []
        self.sent: list[tuple[str, tuple]] = []
        self.batches = 0
        self.gate_releases = 0
        self.restarts_ignored = False
        self._callbacks: dict[str, list] = {}

    # ------------------------------------------------------------ test drivers
    def push(self, kind: str, sample: object) -> None:
        """Deliver a sample to the service's callbacks of `kind` ("attitude", "imu", ...)."""
        for cb in list(self._callbacks.get(kind, ())):
            cb(sample)

    def push_heartbeat(self, mode: str, armed: bool = False, system_status: int = 4,
                       received_s: float | None = None) -> HeartbeatState:
        assert self.identity is not None
        info = modes.resolve(self.identity.dialect, mode)
        self.heartbeat = HeartbeatState(info.custom_mode, info.base_mode(armed), system_status,
                                        info, time.monotonic() if received_s is None else received_s)
        self.push("heartbeat", self.heartbeat)
        return self.heartbeat

    def _add(self, kind: str, callback) -> Callable[[], None]:
        callbacks = self._callbacks.setdefault(kind, [])
        callbacks.append(callback)
        return lambda: callback in callbacks and callbacks.remove(callback)

    # ------------------------------------------------------------ the port
    def time_boot_ms(self) -> int:
        return self.t_ms

    def landed_state(self) -> int | None:
        return self.landed

    def snapshot(self) -> dict:
        return {"url": "fake", "identity": self.identity, "link_lost": self.closed_reason}

    async def open(self) -> None:
        self.is_open = True

    async def close(self) -> None:
        self.is_open = False

    def ignore_restarts(self) -> None:
        self.restarts_ignored = True

    def read_when_asked(self, max_wait_s: float) -> None:
        pass  # pushed samples reach their callbacks at once

    def read_pending(self) -> None:
        pass

    def on_heartbeat(self, callback):
        return self._add("heartbeat", callback)

    def on_attitude(self, callback):
        return self._add("attitude", callback)

    def on_imu(self, callback):
        return self._add("imu", callback)

    def on_local_position(self, callback):
        return self._add("position", callback)

    def on_named_int(self, callback):
        return self._add("named_int", callback)

    def on_statustext(self, callback):
        return self._add("statustext", callback)

    def on_autopilot_restart(self, callback):
        return self._add("restart", callback)

    def record_traffic(self, write_frame):
        return self._add("traffic", write_frame)

    @contextlib.contextmanager
    def batched(self):
        self.batches += 1
        yield

    def send_attitude_target(self, time_boot_ms, quat_wxyz, thrust, body_rates=None,
                             type_mask=None) -> None:
        self.sent.append(("SET_ATTITUDE_TARGET", (time_boot_ms, tuple(quat_wxyz), thrust)))

    def send_named_value_float(self, time_boot_ms, name, value) -> None:
        self.sent.append(("NAMED_VALUE_FLOAT", (time_boot_ms, name, value)))

    def send_named_value_int(self, time_boot_ms, name, value) -> None:
        self.sent.append(("NAMED_VALUE_INT", (time_boot_ms, name, value)))

    def send_statustext(self, severity, text) -> int:
        self.sent.append(("STATUSTEXT", (severity, text)))
        return 1

    def release_tick_gate(self, everything: bool = False) -> None:
        self.gate_releases += 1

    async def set_mode(self, name, *, confirm_timeout_s=3.0, **command_kwargs) -> CommandResult:
        self.mode_requests.append(name)
        return CommandResult(176, 0, 1, 0.0, confirmed=True)

    async def request_autopilot_version(self, timeout_s: float) -> AutopilotVersion | None:
        return self.version

    async def set_message_interval(self, msg, rate_hz, **command_kwargs) -> CommandResult:
        self.streams[str(msg).upper()] = rate_hz
        return CommandResult(511, 0, 1, 0.0)

    async def configure_streams(self, rates_hz, *, measure_s=1.0, min_fraction=0.8):
        self.streams.update({k.upper(): v for k, v in rates_hz.items()})
        return [StreamCheck(k.upper(), float(v), 0, float(v), min_fraction)
                for k, v in rates_hz.items()]

    async def param_get(self, name, *, timeout_s=1.0, retries=2) -> ParamValue:
        if name not in self.params:
            raise ParamTimeout(f"no parameter {name}")
        value = self.params[name]
        return ParamValue(name, value, PARAM_REAL32 if isinstance(value, float) else PARAM_INT32)
