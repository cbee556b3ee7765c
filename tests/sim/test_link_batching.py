"""Batched output (sim/mavlink_io/links.py, docs/STANDIN.md): the stand-in writes each link's
frames of a loop iteration as few datagrams of at most MAX_BATCH_BYTES, as PX4 does, and every
MAVLink parser reads them all; faults still act per frame, signing still verifies, and in
lockstep a tick's telemetry leaves as that tick's datagrams (the marker after them: the peer
tests in test_lockstep.py)."""

from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from standin_harness import sim_config

from sim.mavlink_io.framing import MAX_BATCH_BYTES, Signing, join_frames
from sim.mavlink_io.links import Link, LinkFaults
from sim.runner import Simulation

pytestmark = pytest.mark.timeout(60)

KEY = bytes(range(32))


class _Recorder(Link):
    """A link whose 'socket' keeps every datagram it is given."""

    def __init__(self, faults: LinkFaults | None = None):
        super().__init__(0, "test", "onboard", 1, 1, faults, seed=3)
        self.datagrams: list[bytes] = []

    def _transmit(self, buf: bytes) -> None:
        self.datagrams.append(buf)


def _telemetry(i: int) -> list:
    """A mix of small and large frames, as one step's telemetry."""
    return [
        mavlink.MAVLink_attitude_message(i, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03),
        mavlink.MAVLink_highres_imu_message(i * 1000, 0.1, 0.2, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0,
                                            0.4, 1013.0, 0.0, 10.0, 25.0, 0x1BFF, 0),
        mavlink.MAVLink_statustext_message(6, b"x" * 50),
    ]


def _parse(datagrams: list[bytes], signing_key: bytes | None = None) -> list:
    parser = mavlink.MAVLink(None)
    if signing_key is not None:
        parser.signing.secret_key = signing_key
        parser.signing.allow_unsigned_callback = None
    out = []
    for d in datagrams:
        msgs = parser.parse_buffer(d) or []
        assert parser.buf_len() == 0  # no frame spans two datagrams
        out.extend(msgs)
    return out


def test_join_frames_fills_chunks_in_order_and_never_splits_a_frame():
    frames = [bytes([i]) * n for i, n in enumerate([300, 600, 500, 280, 900, 1500, 20, 30])]
    chunks = join_frames(frames, 1400)
    assert b"".join(chunks) == b"".join(frames)  # nothing lost, nothing reordered
    assert [len(c) for c in chunks] == [1400, 1180, 1500, 50]  # greedy; the big one alone
    assert join_frames([], 1400) == []
    assert join_frames([b"abc"], 1400) == [b"abc"]


def test_batched_frames_leave_as_few_datagrams_that_parse_back_in_order():
    link = _Recorder()
    link.begin_batch()
    sent = []
    for i in range(20):
        for msg in _telemetry(i):
            link.send(msg, 0.0)
            sent.append(msg)
    assert link.datagrams == []  # held until the end of the loop iteration
    link.send_batch()
    sizes = [len(d) for d in link.datagrams]
    assert all(s <= MAX_BATCH_BYTES for s in sizes)
    total = sum(sizes)
    assert len(sizes) <= total // (MAX_BATCH_BYTES - 280) + 1  # each but the last nearly full
    got = _parse(link.datagrams)
    assert [m.get_type() for m in got] == [m.get_type() for m in sent]
    assert [m.get_seq() for m in got] == [i % 256 for i in range(len(sent))]
    assert link.counters["tx_messages"] == len(sent)
    assert link.counters["tx_datagrams"] == len(sizes)
    # end_batch writes what is left and sends at once again
    link.send(_telemetry(99)[0], 0.0)
    link.end_batch()
    assert not link.batching and len(link.datagrams) == len(sizes) + 1
    link.send(_telemetry(100)[0], 0.0)
    assert len(link.datagrams) == len(sizes) + 2


def test_faults_act_per_frame_before_batching():
    """A lost frame is lost on its own; a delayed one goes out in a later batch."""
    link = _Recorder(LinkFaults(loss=0.3))
    link.begin_batch()
    for i in range(200):
        link.send(_telemetry(i)[0], 0.0)
    link.send_batch()
    got = _parse(link.datagrams)
    lost = link.counters["tx_dropped_fault"]
    assert 30 < lost < 90 and len(got) == 200 - lost  # seeded: 30 % of 200, give or take
    delayed = _Recorder(LinkFaults(delay_ms=50.0))
    delayed.begin_batch()
    delayed.send(_telemetry(1)[0], 0.0)
    for t in (0.0, 0.02, 0.04):  # loop iterations before the delay has passed
        delayed.flush(t)
        delayed.send_batch()
    assert delayed.datagrams == []
    delayed.flush(0.06)
    assert delayed.datagrams == []  # released into the batch ...
    delayed.send_batch()
    assert len(_parse(delayed.datagrams)) == 1  # ... and out with it


def test_signed_frames_verify_when_batched_and_mavlink1_frames_mix():
    link = _Recorder()
    link.set_signing(Signing(KEY))
    link.begin_batch()
    for i in range(10):
        link.send(_telemetry(i)[0], 0.0)
    link.send_batch()
    got = _parse(link.datagrams, signing_key=KEY)
    assert len(got) == 10 and all(m.get_type() == "ATTITUDE" for m in got)
    assert all(m.get_signed() for m in got)
    plain = _Recorder()
    plain.begin_batch()
    plain.send(_telemetry(0)[0], 0.0)
    plain.set_mavlink1(True)  # MAV_PROTO_VER 0 before the first v2 frame
    plain.send(_telemetry(1)[0], 0.0)
    plain.send_batch()
    (datagram,) = plain.datagrams
    assert datagram[0] == 0xFD and [m.get_type() for m in _parse(plain.datagrams)] == [
        "ATTITUDE", "ATTITUDE"]


def test_lockstep_tick_datagrams_hold_that_tick_and_end_before_the_next():
    """A free-running lockstep stand-in: about one datagram per tick per link, each at most
    MAX_BATCH_BYTES, the telemetry inside stamped within its tick (20 ms)."""
    cfg, api_port, _ = sim_config("px4")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    client.bind(("127.0.0.1", api_port))
    client.settimeout(0.5)
    sim = Simulation(cfg, seed=1, lockstep=True, camera=False)
    try:
        summary = sim.run(1.0)
    finally:
        sim.close()
    datagrams = []
    try:
        while True:
            datagrams.append(client.recvfrom(65535)[0])
    except TimeoutError:
        pass
    finally:
        client.close()
    ticks = round(1.0 / (cfg.lockstep.tick_ms / 1000.0))
    sent = summary.counters["api_tx_messages"]
    assert sent > 300  # the onboard profile's streams: hundreds of messages per second
    assert ticks <= len(datagrams) <= 2 * ticks + 2  # not one datagram per message
    assert max(len(d) for d in datagrams) <= MAX_BATCH_BYTES
    msgs_per_datagram = []
    parser = mavlink.MAVLink(None)
    for d in datagrams:
        msgs = parser.parse_buffer(d) or []
        msgs_per_datagram.append(msgs)
        stamps = [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]
        if stamps:  # one tick's telemetry: within (t_k - 20 ms, t_k]
            assert max(stamps) - min(stamps) < cfg.lockstep.tick_ms
    assert sum(len(m) for m in msgs_per_datagram) == sent
