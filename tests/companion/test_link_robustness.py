"""The link and the service when the autopilot reboots or the connection drops, and the flight
log header carrying the autopilot's version.

- an autopilot reboot (time_boot_ms back, or a HEARTBEAT gap) makes the link ask again for
  every stream it had set (the scripted UDP fake of `fake_autopilot.py` forgets its streams
  when it "reboots", as PX4 and ArduPilot do);
- a TCP link whose peer closed is reopened with backoff and the streams are re-requested;
  meanwhile the service's state machine sees the link closed and sends nothing, and after
  the reopen it is back in `ready`, never engaged by itself;
- the flight log's first line carries the autopilot's identity and decoded version.
Bounded loops with timeouts; nothing asserts on wall-clock durations.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time

import pytest

from companion.config import CONFIG_DIR
from companion.link.mavlink_link import MavlinkLink, message_id
from companion.link.port import AutopilotVersion
from companion.service import state_machine as sm
from companion.service.config import load_companion_config
from companion.service.flight_log import FlightLog, read_flight_log
from companion.service.service import CompanionService, autopilot_version_info

try:
    from tests.companion.fake_autopilot import FakeAutopilot, free_udp_port, mavlink
except ImportError:  # pragma: no cover - depends on pytest's import mode
    from fake_autopilot import FakeAutopilot, free_udp_port, mavlink

pytestmark = pytest.mark.timeout(60)

ATT_Q = message_id("ATTITUDE_QUATERNION")
SYSTEM_TIME = message_id("SYSTEM_TIME")


async def wait_for(predicate, timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def reboot(fake: FakeAutopilot, default_streams: dict[int, float] | None = None,
           silence_s: float = 0.0) -> None:
    """What an autopilot reboot looks like on the wire: silence, then time since boot from
    zero and only its default streams (the ones the companion asked for are forgotten)."""
    hz = fake.heartbeat_hz
    if silence_s > 0:
        fake.heartbeat_hz = 1.0 / (silence_s + 10.0)  # no HEARTBEAT while "booting"
        fake.intervals.clear()
        time.sleep(silence_s)
    fake.heartbeat_hz = hz
    fake.restart(default_streams)


# ---------------------------------------------------------------------- reboots over UDP


async def test_reboot_seen_from_time_boot_ms_rerequests_streams():
    port = free_udp_port()
    with FakeAutopilot(port) as fake:
        link = MavlinkLink(f"udpin:127.0.0.1:{port}")
        reasons: list[str] = []
        link.on_autopilot_restart(reasons.append)
        try:
            await link.connect(timeout_s=5.0)
            assert (await link.set_message_interval("ATTITUDE_QUATERNION", 50.0)).accepted
            await wait_for(lambda: link.rate_hz("ATTITUDE_QUATERNION") > 10, 5.0, "stream")
            # A quick reboot: no HEARTBEAT gap, but SYSTEM_TIME (a default stream) restarts at 0.
            fake.intervals[SYSTEM_TIME] = 0.05
            await wait_for(lambda: link.last("SYSTEM_TIME") is not None, 5.0, "SYSTEM_TIME")
            await asyncio.get_running_loop().run_in_executor(
                None, reboot, fake, {SYSTEM_TIME: 0.05})
            await wait_for(lambda: link.counters.reboots == 1, 5.0, "reboot detected")
            await wait_for(lambda: ATT_Q in fake.intervals, 5.0, "stream re-requested")
            assert fake.intervals[ATT_Q] == pytest.approx(0.02)
            assert link.counters.stream_restores == 1
            assert reasons and "rebooted" in reasons[0]
            requests = [m for m in fake.received if m.get_type() == "COMMAND_LONG"
                        and m.command == 511 and int(m.param1) == ATT_Q]
            assert len(requests) >= 2  # the first request and the restore
        finally:
            await link.close()


async def test_heartbeat_gap_rerequests_streams():
    port = free_udp_port()
    with FakeAutopilot(port, heartbeat_hz=10.0) as fake:
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat_gap_s=0.6)
        reasons: list[str] = []
        link.on_autopilot_restart(reasons.append)
        try:
            await link.connect(timeout_s=5.0)
            assert (await link.set_message_interval("ATTITUDE_QUATERNION", 40.0)).accepted
            await wait_for(lambda: ATT_Q in fake.intervals, 2.0, "stream set")
            # A reboot that sends nothing with time_boot_ms: only the HEARTBEAT gap shows it.
            await asyncio.get_running_loop().run_in_executor(None, reboot, fake, None, 1.0)
            await wait_for(lambda: ATT_Q in fake.intervals, 5.0, "stream re-requested")
            assert fake.intervals[ATT_Q] == pytest.approx(0.025)
            assert any("HEARTBEAT" in r for r in reasons)
            assert link.counters.stream_restores == 1
        finally:
            await link.close()


async def test_no_restore_without_a_restart():
    port = free_udp_port()
    with FakeAutopilot(port, heartbeat_hz=10.0):
        link = MavlinkLink(f"udpin:127.0.0.1:{port}")
        try:
            await link.connect(timeout_s=5.0)
            assert (await link.set_message_interval("ATTITUDE_QUATERNION", 50.0)).accepted
            await wait_for(lambda: link.rate_hz("ATTITUDE_QUATERNION") > 10, 5.0, "stream")
            await asyncio.sleep(0.5)
            assert link.counters.reboots == 0 and link.counters.stream_restores == 0
            assert link.snapshot()["streams_requested_hz"] == {"ATTITUDE_QUATERNION": 50.0}
        finally:
            await link.close()


# --------------------------------------------------------------- a TCP autopilot that drops


class TcpFakeAutopilot:
    """A PX4-like autopilot serving MAVLink on a TCP port (as SITL does), one client at a time.

    Per connection ("session"): HEARTBEAT at 20 Hz, ACCEPTED for every COMMAND_LONG,
    AUTOPILOT_VERSION on request, the streams asked for with SET_MESSAGE_INTERVAL (a new
    session starts with none, like a rebooted autopilot). `drop()` closes the current client.
    """

    def __init__(self) -> None:
        self.port = 0
        self.server: socket.socket | None = self._listen()
        self.port = self.server.getsockname()[1]
        self.sessions = 0
        self.interval_requests: list[tuple[int, int, float]] = []  # (session, msg id, us)
        self.setpoints: list[tuple[int, float]] = []  # (session, thrust)
        self.accepting = True
        self._drop = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="tcp-fake-ap")

    def __enter__(self) -> TcpFakeAutopilot:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(3.0)
        if self.server is not None:
            self.server.close()

    def _listen(self) -> socket.socket:
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", self.port))
        server.listen(1)
        server.settimeout(0.1)
        return server

    def drop(self) -> None:
        self._drop.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.accepting:  # "down": nobody listens, connections are refused
                if self.server is not None:
                    self.server.close()
                    self.server = None
                time.sleep(0.02)
                continue
            if self.server is None:
                self.server = self._listen()
            try:
                conn, _ = self.server.accept()
            except (TimeoutError, OSError):
                continue
            self.sessions += 1
            self._drop.clear()
            with conn:
                self._session(conn, self.sessions)

    def _session(self, conn: socket.socket, session: int) -> None:
        conn.setblocking(False)
        out = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        boot = time.monotonic()
        streams: dict[int, float] = {}
        next_send: dict[int, float] = {}
        next_hb = 0.0

        def send(msg) -> None:
            with contextlib.suppress(OSError):
                conn.sendall(msg.pack(out))

        while not (self._stop.is_set() or self._drop.is_set()):
            now = time.monotonic()
            ms = int((now - boot) * 1000)
            if now >= next_hb:
                send(mavlink.MAVLink_heartbeat_message(2, 12, 1, 3 << 16, 3, 3))
                send(mavlink.MAVLink_extended_sys_state_message(0, 1))
                next_hb = now + 0.05
            for msg_id, period in streams.items():
                if now >= next_send.get(msg_id, 0.0) and msg_id == ATT_Q:
                    send(mavlink.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0))
                    next_send[msg_id] = now + period
            try:
                data = conn.recv(65536)
            except BlockingIOError:
                data = None
            except OSError:
                return
            if data == b"":
                return
            for msg in parser.parse_buffer(data or b"") or []:
                self._handle(msg, session, send, streams)
            time.sleep(0.002)

    def _handle(self, msg, session: int, send, streams: dict[int, float]) -> None:
        mtype = msg.get_type()
        if mtype == "SET_ATTITUDE_TARGET":
            self.setpoints.append((session, float(msg.thrust)))
        elif mtype == "COMMAND_LONG":
            if msg.command == 511:
                self.interval_requests.append((session, int(msg.param1), float(msg.param2)))
                streams[int(msg.param1)] = max(float(msg.param2), 1000.0) / 1e6
            send(mavlink.MAVLink_command_ack_message(msg.command, 0, 0, 0, msg.get_srcSystem(),
                                                     msg.get_srcComponent()))
            if msg.command == 512 and int(msg.param1) == 148:
                send(mavlink.MAVLink_autopilot_version_message(
                    64 | 4, 0x010E03FF, 0, 0, 0, bytes.fromhex("0123456789abcdef"), bytes(8),
                    bytes(8), 0, 0, 0))


async def test_tcp_link_reopened_with_streams_rerequested():
    with TcpFakeAutopilot() as fake:
        link = MavlinkLink(f"tcp:127.0.0.1:{fake.port}")
        try:
            await link.connect(timeout_s=5.0)
            assert (await link.set_message_interval("ATTITUDE_QUATERNION", 50.0)).accepted
            await wait_for(lambda: link.rate_hz("ATTITUDE_QUATERNION") > 10, 5.0, "stream")
            fake.accepting = False  # the autopilot is down for a while: reopens fail
            fake.drop()
            await wait_for(lambda: link.closed_reason is not None, 5.0, "link lost")
            link.send_statustext(6, "while lost")  # dropped and counted, never raises
            assert link.counters.send_dropped >= 1
            await wait_for(lambda: link.counters.reopen_attempts >= 2, 5.0, "reopen attempts")
            assert link.closed_reason is not None
            fake.accepting = True
            await wait_for(lambda: link.closed_reason is None, 10.0, "link reopened")
            assert link.counters.reopens == 1 and fake.sessions == 2
            await wait_for(lambda: any(s == 2 and m == ATT_Q
                                       for s, m, _ in fake.interval_requests), 5.0,
                           "stream re-requested on the new connection")
            await wait_for(lambda: link.rate_hz("ATTITUDE_QUATERNION") > 10, 5.0,
                           "stream flowing again")
        finally:
            await link.close()
    assert link.counters.stream_restores >= 1


async def test_service_commands_nothing_while_the_link_is_down_then_is_ready(tmp_path):
    with TcpFakeAutopilot() as fake:
        cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
        svc = cfg.service.model_copy(update={
            "link_url": f"tcp:127.0.0.1:{fake.port}", "log_dir": str(tmp_path),
            "stream_check_s": 0.2, "tlog": False})
        cfg = cfg.model_copy(update={"service": svc})
        service = CompanionService(cfg, open_camera=False, control_socket=False)
        await service.start()
        try:
            await wait_for(lambda: service.machine.state == sm.State.READY, 5.0, "ready")
            await wait_for(lambda: service.setup.done, 8.0, "autopilot setup")
            await wait_for(lambda: any(s == 1 for s, _ in fake.setpoints), 3.0, "setpoints")
            fake.accepting = False
            fake.drop()
            await wait_for(lambda: service.machine.state == sm.State.IDLE, 5.0, "idle")
            sent = service.setpoints_sent
            await asyncio.sleep(0.3)
            assert service.setpoints_sent == sent  # nothing commanded while the link is down
            fake.accepting = True
            await wait_for(lambda: service.machine.state == sm.State.READY, 10.0, "ready again")
            await wait_for(lambda: any(s == 2 for s, _ in fake.setpoints), 3.0,
                           "neutral setpoints on the new connection")
            # Neutral, never engaged by itself: thrust 0 on the ground (landed state 1).
            assert all(th == pytest.approx(0.0, abs=1e-6) for s, th in fake.setpoints if s == 2)
            assert not any(t.to_state == sm.State.ENGAGED for t in service.transitions)
            await wait_for(lambda: {m for s, m, _ in fake.interval_requests if s == 2}
                           >= {ATT_Q}, 5.0, "streams re-requested")
        finally:
            await service.shutdown()
    header = next(iter(read_flight_log(service.log_path)))
    assert header["kind"] == "header"
    assert header["autopilot"]["dialect"] == "px4"
    assert header["autopilot"]["flight_sw_version_text"] == "1.14.3 official"
    assert header["autopilot"]["flight_custom_version"] == "0123456789abcdef"
    events = [r["text"] for r in read_flight_log(service.log_path) if r["kind"] == "event"]
    assert any("re-requesting the streams" in text for text in events)


async def test_service_after_an_autopilot_reboot_is_ready_on_the_new_clock(tmp_path):
    port = free_udp_port()
    cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
    svc = cfg.service.model_copy(update={
        "link_url": f"udpin:127.0.0.1:{port}", "log_dir": str(tmp_path),
        "stream_check_s": 0.2, "tlog": False})
    cfg = cfg.model_copy(update={"service": svc})
    with FakeAutopilot(port, heartbeat_hz=10.0) as fake:
        service = CompanionService(cfg, open_camera=False, control_socket=False)
        await service.start()
        try:
            await wait_for(lambda: service.setup.done, 8.0, "autopilot setup")
            await wait_for(lambda: service.machine.state == sm.State.READY, 5.0, "ready")
            await wait_for(lambda: service.inputs.attitude_t is not None and service.inputs.attitude_t > 50,
                           5.0, "attitude on the old clock (the fake booted 100 s ago)")
            fake.intervals[SYSTEM_TIME] = 0.05
            await wait_for(lambda: service.link.last("SYSTEM_TIME") is not None, 5.0,
                           "SYSTEM_TIME")
            await asyncio.get_running_loop().run_in_executor(
                None, reboot, fake, {SYSTEM_TIME: 0.05})
            await wait_for(lambda: ATT_Q in fake.intervals, 5.0, "attitude stream re-requested")
            await wait_for(lambda: service.inputs.attitude_t is not None and service.inputs.attitude_t < 50,
                           5.0, "attitude on the new clock")
            await wait_for(lambda: service.inputs.heartbeat_t is not None and service.inputs.heartbeat_t < 50, 5.0,
                           "the HEARTBEAT timer on the new clock")
            steps = service.steps
            await wait_for(lambda: service.steps >= steps + 3, 5.0, "steps on the new clock")
            assert service.machine.state == sm.State.READY
            assert not any(t.to_state == sm.State.ENGAGED for t in service.transitions)
        finally:
            await service.shutdown()
    events = [r["text"] for r in read_flight_log(service.log_path) if r["kind"] == "event"]
    assert any("it rebooted" in text for text in events)


# --------------------------------------------------------------------- flight log header


def test_header_rewritten_in_place_keeps_later_records(tmp_path):
    log = FlightLog(tmp_path / "f.jsonl")
    log.header(config={"gains": {"k": 0.4}}, seed=7)
    log.write("step", {"t": 0.1, "state": "ready"})
    log.flush()
    with open(log.path, encoding="utf-8") as fh:
        assert json.loads(fh.readline())["autopilot"] is None  # readable before it is known
    assert log.set_autopilot({"dialect": "ardupilot", "flight_sw_version_text": "4.5.1 official"})
    log.write("step", {"t": 0.2, "state": "ready"})
    log.close()
    records = list(read_flight_log(log.path))
    assert [r["kind"] for r in records] == ["header", "step", "step"]
    assert records[0]["autopilot"]["flight_sw_version_text"] == "4.5.1 official"
    assert records[0]["seed"] == 7 and records[0]["config"]["gains"]["k"] == 0.4
    assert [r["t"] for r in records[1:]] == [0.1, 0.2]


def test_header_too_small_for_the_autopilot_is_refused_not_corrupted(tmp_path):
    log = FlightLog(tmp_path / "f.jsonl")
    log.header(config={}, seed=1)
    log.write("event", {"text": "x"})
    assert not log.set_autopilot({"blob": "y" * 10_000})
    log.close()
    records = list(read_flight_log(log.path))
    assert records[0]["autopilot"] is None and records[1]["text"] == "x"


def test_header_must_come_first(tmp_path):
    log = FlightLog(tmp_path / "f.jsonl")
    log.write("event", {"text": "early"})
    with pytest.raises(RuntimeError):
        log.header(config={}, seed=1)
    log.close()


def test_autopilot_version_decoded_or_marked_unanswered():
    version = AutopilotVersion(flight_sw_version=0x04050100 | 255,
                               flight_custom_version=bytes([0xAB, 0xCD, 0, 0, 0, 0, 0, 1]),
                               board_version=3, capabilities=64)
    info = autopilot_version_info(version)
    assert info["flight_sw_version_text"] == "4.5.1 official"
    assert info["flight_custom_version"] == "abcd000000000001"
    assert info["version_status"] == "answered"
    missing = autopilot_version_info(None)
    assert missing["flight_sw_version"] is None and "not answered" in missing["version_status"]
