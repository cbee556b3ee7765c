"""The MAVLink link: pure helpers (params, STATUSTEXT chunks, clock, URLs) and the link
itself against a scripted fake autopilot over UDP loopback (non-default ports)."""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.link.clock import AutopilotClock
from companion.link.mavlink_link import (
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    RESULT_ACCEPTED,
    LinkError,
    MavlinkLink,
    NoAutopilot,
    ParamTimeout,
)
from companion.link.params import (
    PARAM_INT8,
    PARAM_INT32,
    PARAM_REAL32,
    ParamEncodingError,
    decode_value,
    encode_value,
    values_equal,
)
from companion.link.stamps import MAX_SAMPLES, Stamp, StampCheck
from companion.link.statustext import StatustextAssembler, chunk_text
from companion.link.urls import ConnectionUrlError, parse_connection_url

try:
    from tests.companion.fake_autopilot import FakeAutopilot, Script, free_udp_port
except ImportError:  # pragma: no cover - depends on pytest's import mode
    from fake_autopilot import FakeAutopilot, Script, free_udp_port

pytestmark = pytest.mark.timeout(60)

# ------------------------------------------------------------------------------ params


def test_px4_int_is_bytewise():
    raw = encode_value("px4", 4, PARAM_INT32)
    assert raw == struct.unpack("<f", struct.pack("<i", 4))[0]  # 5.6e-45
    assert raw < 1e-40
    assert decode_value("px4", raw, PARAM_INT32) == 4
    assert decode_value("px4", encode_value("px4", -7, PARAM_INT32), PARAM_INT32) == -7


def test_ardupilot_int_is_cast():
    assert encode_value("ardupilot", 8, PARAM_INT32) == 8.0
    assert decode_value("ardupilot", 8.0, PARAM_INT32) == 8
    assert decode_value("ardupilot", 1.0, PARAM_INT8) == 1


def test_real32_is_the_number_in_both_dialects():
    for dialect in ("px4", "ardupilot"):
        assert encode_value(dialect, 0.42, PARAM_REAL32) == 0.42
        assert decode_value(dialect, 0.42, PARAM_REAL32) == 0.42


def test_param_encoding_refuses_what_does_not_fit():
    with pytest.raises(ParamEncodingError):
        encode_value("ardupilot", 200, PARAM_INT8)
    with pytest.raises(ParamEncodingError):
        encode_value("px4", 1.5, PARAM_INT32)
    with pytest.raises(ParamEncodingError):
        encode_value("px4", math.nan, PARAM_REAL32)


def test_param_echo_equality_at_float32_precision():
    assert values_equal(0.1, struct.unpack("<f", struct.pack("<f", 0.1))[0], PARAM_REAL32)
    assert not values_equal(0.1, 0.2, PARAM_REAL32)
    assert values_equal(4, 4.0, PARAM_INT32)

# -------------------------------------------------------------------------- statustext


def test_short_text_is_one_message_with_id_zero():
    assert chunk_text("hello", 5) == [(b"hello", 0, 0)]


def test_long_text_is_chunked_and_terminated():
    chunks = chunk_text("x" * 120, 9)
    assert [(len(c), i, s) for c, i, s in chunks] == [(50, 9, 0), (50, 9, 1), (20, 9, 2)]
    exact = chunk_text("y" * 100, 3)
    assert [len(c) for c, _, _ in exact] == [50, 50, 0]  # the NUL needs its own chunk


def test_assembler_rebuilds_chunked_text():
    asm = StatustextAssembler()
    text = "".join(chr(65 + i % 26) for i in range(130))
    out = None
    for data, sid, seq in chunk_text(text, 4):
        out = asm.add((1, 1), 4, data.decode(), sid, seq, now_s=0.0) or out
    assert out == (4, text)
    # an unterminated text is still delivered once it is stale
    asm.add((1, 1), 3, "z" * 50, 7, 0, now_s=0.0)
    assert asm.expire(now_s=5.0) == [(3, "z" * 50 + "...")]

# ------------------------------------------------------------------------------- clock


def test_clock_timesync_prefers_the_shortest_round_trip():
    clock = AutopilotClock()
    true_offset = 50.0
    # (sent, rtt, asymmetry) - the reply is stamped at sent + asym * rtt
    for sent, rtt, asym in [(1.0, 0.2, 0.9), (2.0, 0.002, 0.5), (3.0, 0.05, 0.1)]:
        clock.add_timesync(sent, sent + asym * rtt + true_offset, sent + rtt)
    est = clock.estimate()
    assert est.source == "timesync"
    assert abs(est.offset_s - true_offset) <= est.uncertainty_s + 1e-9
    assert est.uncertainty_s == pytest.approx(0.001)


def test_clock_one_way_takes_the_least_delayed_sample():
    clock = AutopilotClock()
    for i, latency in enumerate([0.030, 0.004, 0.012]):
        t_ap = 10.0 + i
        clock.add_one_way(t_ap, t_ap - 7.0 + latency)  # autopilot = local + 7
    assert clock.estimate().offset_s == pytest.approx(7.0 - 0.004)
    assert clock.to_local_s(17.0) == pytest.approx(10.004)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(-2.0, 2.0), st.booleans()),
                min_size=1, max_size=120))
def test_clock_estimate_is_that_of_its_current_samples(steps):
    """Asked after every sample, the estimate is the one a clock given the same samples and
    asked only at the end has."""
    def add(clock: AutopilotClock, local: float, offset: float, timesync: bool) -> None:
        if timesync:
            clock.add_timesync(local - 0.01, local + offset, local)
        else:
            clock.add_one_way(local + offset, local)

    stamped = [(sum(dt for dt, _, _ in steps[:n + 1]), offset, timesync)
               for n, (_, offset, timesync) in enumerate(steps)]
    asked = AutopilotClock(window_s=3.0, max_samples=40)
    for n, sample in enumerate(stamped, 1):
        add(asked, *sample)
        fresh = AutopilotClock(window_s=3.0, max_samples=40)
        for earlier in stamped[:n]:
            add(fresh, *earlier)
        assert asked.estimate() == fresh.estimate()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.3), st.floats(-0.4, 0.4)), min_size=1,
                max_size=700))
def test_stamp_reference_is_the_largest_recent_offset(steps):
    """The reference offset is the largest accepted offset among the newest MAX_SAMPLES
    accepted within the reference window (the newest always counts): a stamp is accepted
    exactly when it fits that largest one."""
    check = StampCheck()
    accepted: list[tuple[float, float]] = []  # (local, offset), every accepted stamp
    local = 0.0
    for dt, offset in steps:
        local += dt
        kept = accepted[-MAX_SAMPLES:]
        recent = [o for t, o in kept if local - t <= check.reference_window_s] or (
            [kept[-1][1]] if kept else [])
        ref = max(recent) if recent else None
        verdict = check.stamped(100.0 + local + offset, local)
        fits = ref is None or -check.reboot_step_s <= 100.0 + offset - ref <= (
            check.forward_tolerance_s)
        assert (verdict is Stamp.ACCEPT) == fits
        if fits:
            accepted.append((local, 100.0 + offset))

# -------------------------------------------------------------------------------- urls


@pytest.mark.parametrize("url,kind,device", [
    ("udpin:0.0.0.0:14540", "udpin", "udpin:0.0.0.0:14540"),
    ("udpin://0.0.0.0:14540", "udpin", "udpin:0.0.0.0:14540"),
    ("udpout:127.0.0.1:14580", "udpout", "udpout:127.0.0.1:14580"),
    ("tcp:127.0.0.1:5760", "tcp", "tcp:127.0.0.1:5760"),
    ("/dev/ttyAMA0", "serial", "/dev/ttyAMA0"),
    ("serial:///dev/ttyACM0:57600", "serial", "/dev/ttyACM0"),
])
def test_connection_urls_users_know(url, kind, device):
    parsed = parse_connection_url(url, baud=115200)
    assert (parsed.kind, parsed.device) == (kind, device)


def test_serial_baud_from_url_or_flag():
    assert parse_connection_url("serial:/dev/ttyS0:57600").baud == 57600
    assert parse_connection_url("/dev/ttyS0", baud=460800).baud == 460800


@pytest.mark.parametrize("url", ["", "udpin:14540x", "bogus:1.2.3.4:5", "udpout:host:99999"])
def test_bad_connection_urls_are_explained(url):
    with pytest.raises(ConnectionUrlError) as info:
        parse_connection_url(url)
    assert "udpin" in str(info.value) or "port" in str(info.value)

# ---------------------------------------------------------------------------- loopback


async def _connected(dialect="px4", script=None, system_id=1, **link_kw):
    port = free_udp_port()
    fake = FakeAutopilot(port, dialect, system_id=system_id, script=script).start()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", **link_kw)
    try:
        await link.connect(timeout_s=5.0)
    except BaseException:
        await link.close()
        fake.stop()
        raise
    return fake, link


@pytest.fixture
async def px4():
    fake, link = await _connected("px4", Script(gcs_heartbeats=True, garbage=True,
                                                deny_arm_text="Arming denied: no RC"))
    yield fake, link
    await link.close()
    fake.stop()


@pytest.fixture
async def ardupilot():
    fake, link = await _connected("ardupilot", system_id=3)
    yield fake, link
    await link.close()
    fake.stop()


async def test_detects_px4_and_ignores_gcs_and_garbage(px4):
    fake, link = px4
    assert link.identity.dialect == "px4"
    assert (link.identity.system_id, link.identity.component_id) == (1, 1)
    await asyncio.sleep(0.5)  # a few heartbeat periods with GCS traffic and junk
    assert link.heartbeat.mode_name == "hold"
    c = link.counters
    assert c.ignored_heartbeats >= 1 and c.other_systems >= 1
    assert c.bad_crc >= 1 and c.garbage >= 1
    assert link.rate_hz("HEARTBEAT") == pytest.approx(5.0, rel=0.3)


async def test_detects_ardupilot_and_adopts_its_system_id(ardupilot):
    fake, link = ardupilot
    assert link.identity.dialect == "ardupilot" and link.identity.system_id == 3
    await asyncio.sleep(1.2)  # our 1 Hz heartbeat
    ours = [m for m in fake.received if m.get_type() == "HEARTBEAT"]
    assert ours, "the companion sent no HEARTBEAT"
    hb = ours[-1]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 191)
    assert (hb.type, hb.autopilot) == (18, 8)
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing


async def test_no_autopilot_message_says_what_was_heard():
    port = free_udp_port()
    fake = FakeAutopilot(port, "px4", script=Script(gcs_heartbeats=True), system_id=1).start()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", autopilot_system=42)
    try:
        with pytest.raises(NoAutopilot) as info:
            await link.connect(timeout_s=0.8)
        text = str(info.value)
        assert "no autopilot HEARTBEAT" in text and "42" in text and "255/190" in text
    finally:
        await link.close()
        fake.stop()


async def test_nothing_arrives_message():
    link = MavlinkLink(f"udpin:127.0.0.1:{free_udp_port()}")
    try:
        with pytest.raises(NoAutopilot, match="Nothing arrived on UDP port"):
            await link.connect(timeout_s=0.3)
    finally:
        await link.close()


async def test_mode_change_accepted_and_confirmed(px4):
    fake, link = px4
    res = await link.set_mode("land")
    assert res.accepted and res.confirmed and res.ok
    assert link.heartbeat.mode_name == "land"
    cmd = [m for m in fake.commands if m.command == CMD_DO_SET_MODE][-1]
    assert (cmd.param1, cmd.param2, cmd.param3) == (1.0, 4.0, 6.0)
    assert (cmd.target_system, cmd.target_component) == (1, 1)


async def test_denial_carries_the_autopilot_statustext(px4):
    fake, link = px4
    res = await link.arm()
    assert not res.accepted and res.result == 1  # TEMPORARILY_REJECTED
    assert any("Arming denied: no RC" in t for _, t in res.statustexts)
    assert "Arming denied" in res.describe()


async def test_armed_offboard_without_stream_is_refused_then_accepted_with_stream(px4):
    fake, link = px4
    assert (await link.arm(force=True)).ok
    refused = await link.set_mode("offboard")
    assert refused.result == 1 and "currently not available" in refused.describe()
    for _ in range(10):  # 0.5 s of 20 Hz level setpoints
        link.send_attitude_target(link.time_boot_ms(), [1, 0, 0, 0], 0.0)
        await asyncio.sleep(0.05)
    res = await link.set_mode("offboard")
    assert res.ok, res.describe()
    sp = fake.setpoints[-1][1]
    assert sp.type_mask == 7 and list(sp.q) == [1.0, 0.0, 0.0, 0.0]


async def test_silent_autopilot_times_out_after_retries():
    fake, link = await _connected("px4", Script(silent_commands={CMD_COMPONENT_ARM_DISARM}))
    try:
        res = await link.command_long(CMD_COMPONENT_ARM_DISARM, [1], ack_timeout_s=0.2,
                                      retries=2)
        assert res.timed_out and res.attempts == 3
        await asyncio.sleep(0.1)
        confirmations = [m.confirmation for m in fake.commands]
        assert confirmations == [0, 1, 2]
    finally:
        await link.close()
        fake.stop()


async def test_accepted_but_not_confirmed():
    fake, link = await _connected("px4", Script(ack_without_change={CMD_DO_SET_MODE}))
    try:
        res = await link.set_mode("land", confirm_timeout_s=0.5)
        assert res.accepted and res.confirmed is False and not res.ok
        assert "still shows AUTO.LOITER" in res.detail
    finally:
        await link.close()
        fake.stop()


async def test_in_progress_then_accepted():
    fake, link = await _connected("px4", Script(in_progress_first={CMD_DO_SET_MODE}))
    try:
        res = await link.set_mode("land")
        assert res.result == RESULT_ACCEPTED and res.attempts == 1 and res.ok
    finally:
        await link.close()
        fake.stop()


async def test_params_px4(px4):
    fake, link = px4
    p = await link.param_get("COM_OBL_RC_ACT")
    assert (p.value, p.param_type) == (0, PARAM_INT32)
    assert (await link.param_get("MPC_THR_HOVER")).value == pytest.approx(0.5)
    echoed = await link.param_set("COM_OBL_RC_ACT", 4)
    assert echoed.value == 4 and fake.params["COM_OBL_RC_ACT"][0] == 4
    with pytest.raises(ParamTimeout):
        await link.param_get("NOPE_NOT_HERE", timeout_s=0.2, retries=1)


async def test_params_ardupilot(ardupilot):
    fake, link = ardupilot
    echoed = await link.param_set("GUID_OPTIONS", 8)
    assert echoed.value == 8 and fake.params["GUID_OPTIONS"][0] == 8
    boost = await link.param_get("ATC_ANGLE_BOOST")
    assert boost.value == 1 and boost.param_type == PARAM_INT8


async def test_streams_requested_and_measured(px4):
    fake, link = px4
    checks = await link.configure_streams(
        {"ATTITUDE": 100, "HIGHRES_IMU": 50, "ODOMETRY": 10}, measure_s=1.0)
    by = {c.name: c for c in checks}
    assert by["ATTITUDE"].ok and by["ATTITUDE"].measured_hz >= 80
    assert by["HIGHRES_IMU"].ok and by["HIGHRES_IMU"].measured_hz >= 40
    assert not by["ODOMETRY"].ok and by["ODOMETRY"].result == 4  # FAILED: unsupported
    assert link.rate_hz("ATTITUDE") == pytest.approx(100, rel=0.25)


async def test_clock_estimate_from_timesync(px4):
    fake, link = px4
    await asyncio.sleep(1.3)  # at least one 1 Hz TIMESYNC round trip
    est = link.autopilot_clock.estimate()
    assert est is not None and est.source == "timesync"
    local = link.now()
    # the fake's time since boot is local monotonic minus its boot instant
    assert link.autopilot_clock.to_autopilot_s(local) == pytest.approx(local - fake.boot,
                                                                        abs=0.02)


async def test_setpoint_validation_never_sends_nan(px4):
    fake, link = px4
    with pytest.raises(ValueError):
        link.send_attitude_target(0, [math.nan, 0, 0, 0], 0.5)
    with pytest.raises(ValueError):
        link.send_attitude_target(0, [1, 0, 0, 0], math.inf)
    with pytest.raises(ValueError):
        link.send_attitude_target(0, [0, 0, 0, 0], 0.5)
    link.send_attitude_target(123, [2, 0, 0, 0], 1.7, body_rates=[0.1, 0, 0])
    await asyncio.sleep(0.2)
    sp = fake.setpoints[-1][1]
    assert sp.time_boot_ms == 123 and sp.q[0] == pytest.approx(1.0)
    assert sp.thrust == pytest.approx(1.0) and sp.type_mask == 0
    assert sp.body_roll_rate == pytest.approx(0.1)


async def test_statustext_and_named_value_reach_the_autopilot(px4):
    fake, link = px4
    assert link.send_statustext(4, "w" * 60) == 2
    link.send_named_value_float(5, "dhat", 1.25)
    link.send_named_value_int(6, "state", 3)
    with pytest.raises(ValueError):
        link.send_named_value_float(5, "a_name_too_long", 1.0)
    await asyncio.sleep(0.2)
    texts = [m for m in fake.received if m.get_type() == "STATUSTEXT"]
    assert [(m.chunk_seq, len(m.text)) for m in texts] == [(0, 50), (1, 10)]
    assert texts[0].id == texts[1].id != 0
    nvf = [m for m in fake.received if m.get_type() == "NAMED_VALUE_FLOAT"][-1]
    assert (nvf.name, nvf.value) == ("dhat", 1.25)
    nvi = [m for m in fake.received if m.get_type() == "NAMED_VALUE_INT"][-1]
    assert (nvi.name, nvi.value, nvi.time_boot_ms) == ("state", 3, 6)


async def test_subscriptions_callback_and_queue(px4):
    fake, link = px4
    seen = []
    unsubscribe = link.subscribe("HEARTBEAT", seen.append)
    q = link.queue("ATTITUDE", maxsize=4)
    await link.set_message_interval("ATTITUDE", 50)
    msg = await asyncio.wait_for(q.get(), 2.0)
    assert msg.get_type() == "ATTITUDE"
    await asyncio.sleep(0.5)
    assert q.qsize() <= 4  # bounded: oldest dropped
    unsubscribe()
    n = len(seen)
    assert n >= 1
    await asyncio.sleep(0.4)
    assert len(seen) == n
    link.unqueue(q)
    assert link.last("ATTITUDE")[0].get_type() == "ATTITUDE"
    assert link.age_s("ATTITUDE") < 0.5


async def test_commands_need_an_autopilot_first():
    link = MavlinkLink(f"udpin:127.0.0.1:{free_udp_port()}")
    await link.open()
    try:
        with pytest.raises(LinkError, match="no autopilot yet"):
            await link.command_long(400, [1])
    finally:
        await link.close()


async def test_open_reports_missing_serial_port():
    link = MavlinkLink("/dev/does-not-exist-ibvs", baud=57600)
    with pytest.raises(LinkError) as info:
        await link.open()
    assert "pyserial" in str(info.value) or "does not exist" in str(info.value)


async def test_tcp_link_and_peer_close():
    import socket
    import threading

    from pymavlink.dialects.v20 import ardupilotmega as mav2

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]

    def serve() -> None:
        conn, _ = srv.accept()
        enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        for _ in range(3):
            conn.sendall(mav2.MAVLink_heartbeat_message(2, 3, 81, 5, 3, 3).pack(enc))
        threading.Event().wait(0.3)
        conn.close()
        srv.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    link = MavlinkLink(f"tcp:127.0.0.1:{port}")
    try:
        ident = await link.connect(timeout_s=3.0)
        assert ident.dialect == "ardupilot" and link.heartbeat.mode_name == "loiter"
        for _ in range(100):
            if link.closed_reason:
                break
            await asyncio.sleep(0.05)
        assert link.closed_reason == "the TCP peer closed the connection"
        link.send_statustext(6, "after the end")  # dropped and counted, never raises
        assert link.counters.send_dropped >= 1
    finally:
        await link.close()
        t.join(2)


async def test_request_message_autopilot_version(px4):
    fake, link = px4
    version = await link.request_message("AUTOPILOT_VERSION")
    assert version is not None and version.capabilities == 58575
    assert link.has_set_attitude_target(version)
    assert await link.request_message("HOME_POSITION", timeout_s=0.5) is None  # DENIED


async def test_random_bytes_never_break_the_link():
    import random
    import socket

    rng = random.Random(1234)
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    await link.open()
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fake = FakeAutopilot(port, "px4")
    try:
        for _ in range(300):
            size = rng.randint(1, 300)
            data = bytes(rng.getrandbits(8) for _ in range(size))
            if rng.random() < 0.3:
                data = bytes([rng.choice([0xFD, 0xFE])]) + data  # fake frame starts
            junk.sendto(data, ("127.0.0.1", port))
            if rng.random() < 0.1:
                await asyncio.sleep(0)
        fake.start()
        ident = await link.wait_autopilot(5.0)  # still finds the autopilot afterwards
        assert ident.dialect == "px4"
        c = link.counters
        assert c.garbage + c.bad_crc + c.unknown_messages >= 100
        assert (await link.set_mode("land")).ok
    finally:
        junk.close()
        await link.close()
        fake.stop()


@pytest.mark.slow
def test_mavlink2_even_if_pymavlink_was_imported_first_without_mavlink20():
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    code = ("from pymavlink import mavutil; assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == '1.0';"
            "import companion.link.mavlink_link as m; print(m.mavlink.WIRE_PROTOCOL_VERSION,"
            " mavutil.mavlink.WIRE_PROTOCOL_VERSION)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["2.0", "2.0"]


async def test_a_link_read_when_asked_takes_in_its_messages_only_then_or_after_its_wait(px4):
    """Read when asked: nothing is taken in between two asks (however much arrives), all of
    it at the ask; and when nobody asks, the fallback reads within its wait."""
    fake, link = px4
    seen = []
    link.subscribe("ATTITUDE", seen.append)
    await link.set_message_interval("ATTITUDE", 50)
    await asyncio.wait_for(link.wait_message("ATTITUDE", 2.0), 3.0)
    link.read_when_asked(max_wait_s=60.0)  # the fallback never fires within this test
    link.read_pending()
    before = len(seen)
    await asyncio.sleep(0.3)  # ~15 ATTITUDE sent meanwhile (50 Hz)
    assert len(seen) == before  # none taken in without an ask
    link.read_pending()
    assert len(seen) > before  # all that arrived, at the ask
    link.read_when_asked(max_wait_s=0.05)  # already reading when asked: unchanged
    n = len(seen)
    await asyncio.sleep(0.3)
    assert len(seen) == n


async def test_the_fallback_reads_a_link_nobody_asks(ardupilot):
    fake, link = ardupilot
    link.read_when_asked(max_wait_s=0.05)
    seen = []
    link.subscribe("ATTITUDE", seen.append)
    await link.set_message_interval("ATTITUDE", 50)  # its COMMAND_ACK comes by the fallback
    deadline = asyncio.get_running_loop().time() + 5.0
    while not seen and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.05)
    assert seen
