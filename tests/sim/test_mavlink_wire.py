"""The stand-in on the wire: a pymavlink client over loopback (stand-in in a thread).

Rates are measured on the autopilot clock (time_boot_ms of the messages), never the wall
clock, so a loaded machine cannot fail them.
"""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest
from standin_harness import RunningSim, command, connect, drain, free_port, wait_for

from companion.link import modes

pytestmark = pytest.mark.timeout(120)

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def _rate_hz(conn, mtype: str, n: int = 40, timeout: float = 6.0) -> float:
    """Rate of a stream from the autopilot timestamps of n consecutive messages."""
    stamps = []
    deadline = time.monotonic() + timeout
    while len(stamps) < n and time.monotonic() < deadline:
        m = conn.recv_match(type=mtype, blocking=True, timeout=0.5)
        if m is not None:
            stamps.append(m.time_usec / 1000.0 if hasattr(m, "time_usec") else m.time_boot_ms)
    assert len(stamps) == n, f"only {len(stamps)} {mtype} messages"
    return (n - 1) / ((stamps[-1] - stamps[0]) / 1000.0)


@pytest.fixture(scope="module")
def px4():
    with RunningSim("px4") as rs:
        api = connect(rs.api_port)
        gcs = connect(rs.gcs_port)
        assert wait_for(api, "HEARTBEAT", 5) is not None
        assert wait_for(gcs, "HEARTBEAT", 5) is not None
        yield rs, api, gcs
        api.close()
        gcs.close()


def test_heartbeat_fields_sent_unsolicited_on_both_links(px4):
    rs, api, gcs = px4
    for conn in (api, gcs):
        hb = wait_for(conn, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1)
        assert hb.get_srcSystem() == 1
        assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
        info = modes.from_heartbeat(hb.autopilot, hb.custom_mode)
        assert info is not None and info.name == "hold"  # PX4 without sticks starts in Hold
        assert hb.base_mode & 1


def test_stream_rates_per_link_and_set_message_interval(px4):
    rs, api, gcs = px4
    assert _rate_hz(api, "ATTITUDE", 60) == pytest.approx(100, rel=0.1)
    assert _rate_hz(api, "HIGHRES_IMU", 30) == pytest.approx(50, rel=0.1)
    assert _rate_hz(gcs, "ATTITUDE", 20) == pytest.approx(15, rel=0.1)
    ack = command(api, 511, 105, 5000)  # HIGHRES_IMU at 200 Hz on the API link only
    assert ack is not None and ack.result == ACCEPTED
    drain(api)
    assert _rate_hz(api, "HIGHRES_IMU", 100) == pytest.approx(200, rel=0.1)
    assert command(api, 511, 105, 0).result == ACCEPTED  # back to the default
    assert command(api, 511, 60000, 1000).result == FAILED  # unknown message id


def test_highres_imu_reports_specific_force_at_rest(px4):
    rs, api, _ = px4
    imu = wait_for(api, "HIGHRES_IMU", 3)
    assert imu.zacc == pytest.approx(-9.81, abs=0.3)
    assert abs(imu.xacc) < 0.3 and abs(imu.yacc) < 0.3
    assert imu.fields_updated == 0x1BFF


def test_commands_get_one_honest_ack_each(px4):
    rs, api, gcs = px4
    ack = command(api, 512, 148)
    assert ack is not None and ack.result == ACCEPTED
    version = wait_for(api, "AUTOPILOT_VERSION", 3)
    assert version is not None and version.capabilities & 8192  # MAVLINK2
    assert command(api, 512, 435).result == DENIED  # AVAILABLE_MODES not implemented
    assert command(api, 31999).result == UNSUPPORTED
    assert command(gcs, 400, 7).result == UNSUPPORTED  # arm p1 not 0/1
    # MAVProxy's disarm goes to component 0
    assert command(gcs, 400, 0, target=(1, 0)).result == ACCEPTED
    # a retransmission gets its own ACK
    assert command(api, 176, 1, 4, 3).result == ACCEPTED
    assert command(api, 176, 1, 4, 3).result == ACCEPTED


def test_params_list_read_set_px4(px4):
    rs, api, _ = px4
    drain(api)
    api.mav.param_request_list_send(1, 1)
    values = {}
    deadline = time.monotonic() + 5
    count = None
    while time.monotonic() < deadline and (count is None or len(values) < count):
        m = api.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None:
            values[m.param_id] = m
            count = m.param_count
    assert count == len(values) == len(rs.sim.ap.params)
    assert values["MPC_THR_HOVER"].param_value == pytest.approx(0.5)
    assert values["COM_OBL_RC_ACT"].param_type == 6
    # INT32 bytewise
    wire = struct.unpack("<f", struct.pack("<i", 5))[0]
    api.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", wire, 6)
    echo = wait_for(api, "PARAM_VALUE", 3, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 5
    api.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.42, 9)
    echo = wait_for(api, "PARAM_VALUE", 3, lambda m: m.param_id == "MPC_THR_HOVER")
    assert echo.param_value == pytest.approx(0.42)
    api.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.5, 9)
    assert wait_for(api, "PARAM_VALUE", 3, lambda m: m.param_id == "MPC_THR_HOVER")
    api.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    assert wait_for(api, "PARAM_VALUE", 1.0, lambda m: m.param_id == "NO_SUCH_PARAM") is None


def test_timesync_and_ping(px4):
    rs, api, _ = px4
    api.mav.timesync_send(0, 777)
    reply = wait_for(api, "TIMESYNC", 3, lambda m: m.ts1 == 777)
    assert reply is not None and reply.tc1 > 0
    api.mav.ping_send(123456, 9, 0, 0)
    pong = wait_for(api, "PING", 3, lambda m: m.seq == 9)
    assert pong is not None and pong.target_system == 255


def test_forwarding_between_links(px4):
    rs, api, gcs = px4
    drain(gcs)
    # a companion (1/191) STATUSTEXT on the API link reaches the ground station
    comp = connect_as_companion(rs)
    comp.mav.statustext_send(6, b"companion says hi")
    got = wait_for(gcs, "STATUSTEXT", 3, lambda m: m.text == "companion says hi")
    assert got is not None and got.get_srcComponent() == 191
    # a udpout client is answered: it gets the stand-in's traffic once it has spoken
    assert wait_for(comp, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1) is not None
    # a command for the companion (1/191) from the GCS is forwarded, not executed
    gcs.mav.command_long_send(1, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    fwd = wait_for(comp, "COMMAND_LONG", 3, lambda m: m.target_component == 191)
    assert fwd is not None and fwd.command == 400
    assert not rs.sim.ap.armed
    comp.close()


def connect_as_companion(rs):
    from pymavlink import mavutil

    # the companion talks to the stand-in's bound API port (udpout), as MAVSDK-as-companion
    port = rs.sim.links[0].bound_port
    return mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=191)


def test_garbage_is_counted_and_ignored(px4):
    rs, api, gcs = px4
    port = rs.sim.links[0].bound_port
    rng = np.random.default_rng(3)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    packer = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    arm = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(packer)
    before = rs.sim.summary(1.0).counters
    for _ in range(50):
        raw.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(),
                   ("127.0.0.1", port))
    raw.sendto(arm[:9], ("127.0.0.1", port))  # truncated
    corrupt = bytearray(arm)
    corrupt[12] ^= 0xFF  # payload flipped: CRC fails
    raw.sendto(bytes(corrupt), ("127.0.0.1", port))
    # valid frames with absurd values / for someone else
    for msg in (
        mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, [math.nan, 0, 0, 0], 0, 0, 0,
                                                    math.inf),
        mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 1e30, -5, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(77, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),  # not us
        mavlink.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", math.nan, 9),
        mavlink.MAVLink_command_long_message(1, 1, 511, 0, math.nan, math.inf, 0, 0, 0, 0, 0),
    ):
        raw.sendto(msg.pack(packer), ("127.0.0.1", port))
    time.sleep(0.5)
    assert rs.alive
    after = rs.sim.summary(1.0).counters
    assert after.get("api_garbage_frames", 0) > before.get("api_garbage_frames", 0)
    assert after.get("ap_bad_setpoint", 0) > before.get("ap_bad_setpoint", 0)
    assert not rs.sim.ap.armed
    assert rs.sim.ap.params.get("MPC_THR_HOVER") == pytest.approx(0.5, abs=0.1)
    raw.close()
    # still answering
    assert command(api, 512, 148).result == ACCEPTED


def test_offboard_entry_refused_without_setpoints_then_loss_failsafe(px4):
    rs, api, gcs = px4
    comp = connect_as_companion(rs)
    try:
        assert command(api, 176, 1, 4, 3).result == ACCEPTED  # Hold
        ack = command(api, 400, 1)
        assert ack.result == ACCEPTED
        assert command(api, 176, 1, 6, 0).result == TEMPORARILY_REJECTED
        text = wait_for(api, "STATUSTEXT", 2, lambda m: "Offboard" in m.text)
        assert text is not None and "not available" in text.text
        hover = [1.0, 0.0, 0.0, 0.0]
        t_end = time.monotonic() + 1.4
        while time.monotonic() < t_end:  # stream > 1 s at 20 Hz
            comp.mav.set_attitude_target_send(0, 1, 1, 7, hover, 0, 0, 0, 0.55)
            time.sleep(0.05)
        ack = command(api, 176, 1, 6, 0)
        assert ack.result == ACCEPTED
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            comp.mav.set_attitude_target_send(0, 1, 1, 7, hover, 0, 0, 0, 0.55)
            time.sleep(0.05)
        hb = wait_for(api, "HEARTBEAT", 2, lambda m: m.get_srcComponent() == 1)
        assert modes.from_heartbeat(hb.autopilot, hb.custom_mode).name == "offboard"
        assert hb.base_mode & 128
        drain(api)
        # stop the stream: after COM_OF_LOSS_T the autopilot holds, with a STATUSTEXT
        lost = wait_for(api, "STATUSTEXT", 4, lambda m: "Offboard control lost" in m.text)
        assert lost is not None and lost.severity <= 2
        hb = wait_for(api, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1
                      and modes.from_heartbeat(m.autopilot, m.custom_mode).name == "hold")
        assert hb is not None and hb.system_status == 5  # CRITICAL while the failsafe lasts
    finally:
        comp.close()
        command(api, 21, 0, 0, 0, math.nan, 0, 0, 0)  # land
        command(api, 400, 0, 21196)  # and kill, for the next tests


def test_ardupilot_dialect_on_udp_and_tcp():
    from pymavlink import mavutil

    tcp_port = free_port(socket.SOCK_STREAM)
    with RunningSim("ardupilot", links={"tcp_port": tcp_port}) as rs:
        api = connect(rs.api_port)
        hb = wait_for(api, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
        assert (hb.autopilot, hb.custom_mode, hb.base_mode) == (3, 0, 81)
        assert _rate_hz(api, "ATTITUDE", 10) == pytest.approx(4, rel=0.15)  # MAVProxy profile
        tcp = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=255)
        tcp.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert wait_for(tcp, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
        assert command(tcp, 176, 1, 20).result == ACCEPTED  # GUIDED_NOGPS
        assert command(tcp, 176, 0, 20).result == UNSUPPORTED  # no CUSTOM flag
        hb = wait_for(api, "HEARTBEAT", 3,
                      lambda m: m.get_srcComponent() == 1 and m.custom_mode == 20)
        assert hb is not None
        tcp.mav.param_request_read_send(1, 1, b"GUID_OPTIONS", -1)
        pv = wait_for(tcp, "PARAM_VALUE", 3, lambda m: m.param_id == "GUID_OPTIONS")
        assert pv.param_value == 0.0 and pv.param_type == 6
        tcp.close()
        api.close()


def test_no_position_sends_no_position_messages():
    with RunningSim("px4", autopilot={"position_available": False}) as rs:
        api = connect(rs.api_port)
        assert wait_for(api, "HEARTBEAT", 5)
        seen = set()
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:
            m = api.recv_match(blocking=True, timeout=0.3)
            if m is not None:
                seen.add(m.get_type())
        assert {"ATTITUDE", "HIGHRES_IMU", "SYS_STATUS"} <= seen
        assert not seen & {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
                           "HOME_POSITION"}
        assert command(api, 22, *[math.nan] * 7).result == TEMPORARILY_REJECTED
        api.close()


def test_signing_required_signs_everything_and_drops_unsigned_commands():
    key = bytes(range(32))
    with RunningSim("px4", signing={"key_hex": key.hex()},
                    autopilot={"params": {"MAV_SIGN_CFG": 1}}) as rs:
        signed = connect(rs.api_port)
        signed.setup_signing(key, sign_outgoing=True)
        hb = wait_for(signed, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
        assert hb is not None and hb.get_signed()
        assert command(signed, 512, 148).result == ACCEPTED
        plain = connect(rs.gcs_port)  # no key: reads signed frames, its commands are dropped
        assert wait_for(plain, "HEARTBEAT", 5) is not None
        assert command(plain, 400, 1, timeout=1.5) is None
        assert not rs.sim.ap.armed
        assert rs.sim.summary(1.0).counters.get("gcs_rejected_signature", 0) >= 1
        # SETUP_SIGNING with an all-zero key turns signing off again
        signed.mav.setup_signing_send(1, 1, [0] * 32, 0)
        deadline = time.monotonic() + 3
        while rs.sim.signing_key is not None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rs.sim.signing_key is None
        signed.close()
        plain.close()


def test_mav_proto_ver_0_starts_in_mavlink1_and_switches_on_the_first_v2_frame():
    with RunningSim("px4", autopilot={"params": {"MAV_PROTO_VER": 0}}) as rs:
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.bind(("127.0.0.1", rs.api_port))
        raw.settimeout(2.0)
        data, addr = raw.recvfrom(65535)
        assert data[0] == 0xFE  # MAVLink 1 framing first
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        packer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        raw.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(packer), addr)
        deadline = time.monotonic() + 3
        seen_v2 = False
        while time.monotonic() < deadline and not seen_v2:
            data, _ = raw.recvfrom(65535)
            seen_v2 = data[0] == 0xFD
        raw.close()
        assert seen_v2


def test_protocol_version_for_qgc(px4):
    """QGC 4.x asks for PROTOCOL_VERSION (300) and must get it in a v2 frame."""
    rs, api, gcs = px4
    ack = command(gcs, 512, 300)
    assert ack is not None and ack.result == ACCEPTED
    # pymavlink 2.4.50 cannot decode id 300: look for the raw v2 frame instead
    deadline = time.monotonic() + 3
    found = False
    while time.monotonic() < deadline and not found:
        m = gcs.recv_match(blocking=True, timeout=0.3)
        found = m is not None and m.get_type() == "UNKNOWN_300"
    assert found
    assert command(gcs, 519, 1).result == ACCEPTED  # legacy REQUEST_PROTOCOL_VERSION
