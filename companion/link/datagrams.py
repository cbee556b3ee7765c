"""Reading MAVLink datagrams whole: the cheap path for clean ones, repair for the rest.

A frame never spans UDP datagrams, so a datagram is parsed completely and what is left over
is junk to drop (pymavlink's `mavudp.recv_msg` parses one frame at a time and, given junk
ending in a start byte 0xFE/0xFD, swallows up to 280 bytes of the good frames that follow).
The usual datagram (unsigned MAVLink 2 frames back to back, every CRC good) is split and
checked here; frames of types nobody reads stay undecoded `RawFrame`s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from companion.link.protocol import (
    CRC_EXTRA,
    MAVLINK2_HEADER_LEN,
    MAVLINK2_MAGIC,
    MAVLINK_IFLAG_SIGNED,
    MSG_NAMES,
    RawFrame,
    mavlink,
)
from companion.link.results import LinkCounters

_NATIVE_CRC = mavlink.mcrf4xx  # pymavlink's native CRC function (fastcrc), None without it


def _crc16(buf: bytes) -> int:
    """pymavlink's MAVLink CRC of `buf`: its native function when it has one (its x25crc
    object around it costs several times more per frame), else that object."""
    if _NATIVE_CRC is not None:
        return _NATIVE_CRC(buf, 0xFFFF)
    return mavlink.x25crc(buf).crc


# wants_decoded(type name, source system, source component): must it become a message?
WantsDecoded = Callable[[str, int, int], bool]


def split_clean_datagram(mav: Any, data: bytes, wants_decoded: WantsDecoded
                         ) -> list[Any] | None:
    """The usual datagram, cheaply: unsigned MAVLink 2 frames back to back filling it
    exactly, every CRC good. Frames `wants_decoded` refuses stay undecoded `RawFrame`s; the
    rest are decoded by pymavlink (`mav`, without mavutil's `post_message` bookkeeping,
    which nothing here reads). None: the datagram is anything else (garbage, MAVLink 1,
    signing, a bad CRC, an unknown type), to be parsed the general way."""
    view = memoryview(data)
    size = len(data)
    spans: list[tuple[int, int, int]] = []
    pos = 0
    while pos < size:
        if size - pos < MAVLINK2_HEADER_LEN + 2 or data[pos] != MAVLINK2_MAGIC:
            return None
        if data[pos + 2] & MAVLINK_IFLAG_SIGNED:
            return None
        end = pos + MAVLINK2_HEADER_LEN + data[pos + 1] + 2
        if end > size:
            return None
        msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
        crc_extra = CRC_EXTRA.get(msg_id)
        if crc_extra is None:
            return None
        # pymavlink's CRC: header after the magic, payload, extra
        crc = _crc16(data[pos + 1:end - 2] + crc_extra)
        if crc != data[end - 2] | data[end - 1] << 8:
            return None
        spans.append((msg_id, pos, end))
        pos = end
    out: list[Any] = []
    for msg_id, start, end in spans:
        name = MSG_NAMES[msg_id]
        if wants_decoded(name, data[start + 5], data[start + 6]):
            out.append(mav.decode(bytearray(view[start:end])))
        else:
            out.append(RawFrame(msg_id, name, bytes(view[start:end])))
    return out


def read_datagram(conn: Any, wants_decoded: WantsDecoded, counters: LinkCounters) -> list[Any]:
    """Parse one UDP datagram of a pymavlink connection completely; junk left over after
    the general parse is counted as garbage and dropped with the parser's partial state."""
    conn.pre_message()
    data = conn.recv()
    if not data:
        return []
    if conn.first_byte:
        conn.auto_mavlink_version(data)
    mav = conn.mav
    # A signing link parses everything the general way: pymavlink checks the signatures.
    fast = None if mav.signing.secret_key is not None else split_clean_datagram(
        mav, data, wants_decoded)
    if fast is not None:
        return fast
    msgs = mav.parse_buffer(data) or []
    if mav.buf_len() > 0:
        counters.garbage += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    for msg in msgs:
        conn.post_message(msg)
    return msgs
