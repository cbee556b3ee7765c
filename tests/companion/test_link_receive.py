"""The link's receive fast path: clean datagrams split and CRC-checked by the link, frames of
types nobody reads kept undecoded (but counted, timed, cached and in the raw feed), anything
irregular parsed the general way. Pure: frames are built with pymavlink and fed directly."""

from __future__ import annotations

import pytest

from companion.link.datagrams import read_datagram, split_clean_datagram
from companion.link.mavlink_link import AutopilotIdentity, MavlinkLink, RawFrame, mavlink
from companion.wire import lockstep as wire


class _Collect:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, data: bytes) -> None:
        self.data += data


def _frames(*build) -> list[bytes]:
    """Each message packed as its own MAVLink 2 frame from system 1, component 1."""
    out = []
    for fn in build:
        sink = _Collect()
        mav = mavlink.MAVLink(sink, srcSystem=1, srcComponent=1)
        mav.robust_parsing = True
        fn(mav)
        out.append(bytes(sink.data))
    return out


def _attitude(mav):
    mav.attitude_send(1500, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03)


def _global_position(mav):
    mav.global_position_int_send(1500, 473977418, 85455939, 500000, 3000, 12, -5, 7, 9000)


def _vfr_hud(mav):
    mav.vfr_hud_send(1.5, 1.4, 90, 50, 3.0, -0.1)


def _link() -> MavlinkLink:
    link = MavlinkLink("udpout:127.0.0.1:9")  # never opened: frames are fed directly
    link.identity = AutopilotIdentity(1, 1, "px4", 2, 12)
    return link


def _receive(link: MavlinkLink, datagram: bytes) -> list:
    mav = mavlink.MAVLink(None)
    msgs = split_clean_datagram(mav, datagram, link.router.wants_decoded)
    assert msgs is not None, "a clean datagram takes the fast path"
    for msg in msgs:
        link.router.handle(msg)
    return msgs


def test_unread_types_stay_raw_but_are_counted_cached_and_logged():
    link = _link()
    seen, raw = [], []
    link.subscribe("ATTITUDE", seen.append)
    link.subscribe_raw(raw.append)
    frames = _frames(_attitude, _global_position, _vfr_hud)
    msgs = _receive(link, b"".join(frames))

    assert [type(m) is RawFrame for m in msgs] == [False, True, True]
    assert len(seen) == 1 and seen[0].roll == pytest.approx(0.1)
    assert raw == frames  # every frame, byte for byte, in arrival order (the .tlog)
    assert link.counters.received == 3
    assert link.message_types() == ["ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD"]
    gpi, _ = link.last("GLOBAL_POSITION_INT")  # decoded when asked for
    assert gpi.get_type() == "GLOBAL_POSITION_INT"
    assert (gpi.lat, gpi.lon, gpi.relative_alt, gpi.hdg) == (473977418, 85455939, 3000, 9000)
    assert link.last("VFR_HUD")[0].groundspeed == pytest.approx(1.4)


def test_a_star_subscriber_gets_every_type_decoded():
    link = _link()
    everything = []
    link.subscribe("*", everything.append)
    msgs = _receive(link, b"".join(_frames(_attitude, _global_position, _vfr_hud)))
    assert not any(type(m) is RawFrame for m in msgs)
    assert [m.get_type() for m in everything] == ["ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD"]


def test_before_identification_everything_is_decoded():
    link = _link()
    link.identity = None  # the autopilot's HEARTBEAT decides who it is
    msgs = split_clean_datagram(mavlink.MAVLink(None), b"".join(_frames(_vfr_hud)),
                                link.router.wants_decoded)
    assert msgs is not None and type(msgs[0]) is not RawFrame


@pytest.mark.parametrize("damage", ["crc", "garbage_tail", "truncated", "v1_magic"])
def test_irregular_datagrams_take_the_general_path(damage):
    frames = _frames(_attitude, _vfr_hud)
    data = bytearray(b"".join(frames))
    if damage == "crc":
        data[len(frames[0]) - 1] ^= 0xFF
    elif damage == "garbage_tail":
        data += b"\x01\x02\x03"
    elif damage == "truncated":
        del data[-3:]
    else:
        data[0] = 0xFE
    link = _link()
    assert split_clean_datagram(mavlink.MAVLink(None), bytes(data),
                                link.router.wants_decoded) is None


def test_general_path_still_counts_a_bad_crc():
    """End to end through `read_datagram`: the damaged frame is counted, the other kept."""
    frames = _frames(_attitude, _vfr_hud)
    data = bytearray(b"".join(frames))
    data[len(frames[0]) - 1] ^= 0xFF  # the ATTITUDE frame's CRC

    class _Conn:
        first_byte = False

        def __init__(self) -> None:
            self.mav = mavlink.MAVLink(None)
            self.mav.robust_parsing = True

        def pre_message(self) -> None:
            pass

        def recv(self) -> bytes:
            return bytes(data)

        def post_message(self, msg) -> None:
            pass

    link = _link()
    for msg in read_datagram(_Conn(), link.router.wants_decoded, link.counters):
        link.router.handle(msg)
    assert link.counters.bad_crc == 1
    assert link.message_types() == ["VFR_HUD"]


def _marker(t_ms: int) -> tuple[int, bytes, int]:
    """A lockstep tick marker's fields (no frame published yet)."""
    marker = wire.tick_marker(t_ms, wire.NO_FRAME)
    return marker.time_boot_ms, marker.name_bytes, marker.value


def _decoded(*build) -> list:
    parser = mavlink.MAVLink(None)
    return [parser.decode(bytearray(frame)) for frame in _frames(*build)]


def test_tick_gate_hands_each_tick_over_only_when_the_last_one_was_stepped():
    """docs/LOCKSTEP.md "Pipelined peers": the stand-in may already be sending tick k+1
    while the service steps tick k. With the gate on, nothing after a TICK marker reaches
    the subscribers until the service releases the gate, one tick at a time; a TICK from
    anyone but the autopilot does not close it."""
    link = _link()
    seen: list[tuple[str, int]] = []
    link.subscribe("ATTITUDE", lambda m: seen.append(("att", m.time_boot_ms)))
    link.subscribe("NAMED_VALUE_INT", lambda m: seen.append(("tick", m.time_boot_ms)))
    link.tick_gate = True
    msgs = _decoded(lambda m: m.attitude_send(10, 0, 0, 0, 0, 0, 0),
                    lambda m: m.named_value_int_send(*_marker(20)),
                    lambda m: m.attitude_send(30, 0, 0, 0, 0, 0, 0),
                    lambda m: m.named_value_int_send(*_marker(40)),
                    lambda m: m.attitude_send(50, 0, 0, 0, 0, 0, 0))
    link.gate.feed(msgs)
    assert seen == [("att", 10), ("tick", 20)]
    link.release_tick_gate()
    assert seen[2:] == [("att", 30), ("tick", 40)]
    link.release_tick_gate()
    assert seen[4:] == [("att", 50)]
    # a stray TICK from another system is passed on, but does not hold anything back
    stray_sink = _Collect()
    stray = mavlink.MAVLink(stray_sink, srcSystem=7, srcComponent=1)
    stray.named_value_int_send(*_marker(60))
    stray_msg = mavlink.MAVLink(None).decode(bytearray(stray_sink.data))
    link.gate.feed([stray_msg, *_decoded(lambda m: m.attitude_send(70, 0, 0, 0, 0, 0, 0))])
    assert seen[-1] == ("att", 70)


def test_tick_gate_that_nobody_releases_fails_open_and_counts_it():
    link = _link()
    link.tick_gate = True
    link.gate.limit = 5
    got: list[int] = []
    link.subscribe("ATTITUDE", lambda m: got.append(m.time_boot_ms))
    link.gate.feed(_decoded(lambda m: m.named_value_int_send(*_marker(20))))
    link.gate.feed(_decoded(*[(lambda m, i=i: m.attitude_send(i, 0, 0, 0, 0, 0, 0))
                                  for i in range(8)]))
    assert got[:6] == list(range(6)) and link.counters.gate_overflows == 1


def test_batched_sends_go_out_as_one_datagram_while_they_fit():
    """MavlinkLink.batched(): the service's step messages in one write (one datagram on
    UDP) in the order sent; above 1400 bytes a new one starts; outside, one write each."""
    class _Conn:
        def __init__(self) -> None:
            self.writes: list[bytes] = []
            self.mav = mavlink.MAVLink(self, srcSystem=1, srcComponent=191)

        def write(self, data: bytes) -> None:
            self.writes.append(bytes(data))

    link = _link()
    conn = _Conn()
    link.attach_connection(conn)
    with link.batched():
        link.send_named_value_float(1000, "dhat", 2.0)
        link.send_attitude_target(1000, [1.0, 0.0, 0.0, 0.0], 0.5)
        assert conn.writes == []
    assert len(conn.writes) == 1
    parsed = mavlink.MAVLink(None).parse_buffer(conn.writes[0])
    assert [m.get_type() for m in parsed] == ["NAMED_VALUE_FLOAT", "SET_ATTITUDE_TARGET"]
    conn.writes.clear()
    with link.batched():
        for i in range(100):  # 100 x ~21 bytes: more than one datagram's worth
            link.send_named_value_float(i, "x", float(i))
    assert len(conn.writes) == 2 and all(len(w) <= 1400 for w in conn.writes)
    assert len(mavlink.MAVLink(None).parse_buffer(b"".join(conn.writes))) == 100
    conn.writes.clear()
    link.send_named_value_float(1, "y", 1.0)
    assert len(conn.writes) == 1  # unbatched: as before
