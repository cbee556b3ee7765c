"""MAVLink framing for the stand-in's links: unsigned frames packed without pymavlink's
header objects (the same bytes as `msg.pack(mav)`, a few times cheaper, for the hundreds of
telemetry frames per second), frames joined into datagrams, the frame identity the link
faults hash, MAVLink 2 signing settings and a robust per-source parser."""

from __future__ import annotations

import operator
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# Bytes of MAVLink frames per batched datagram: below a 1500-byte Ethernet MTU with IP and UDP
# headers, so a real network never fragments it (a frame is at most 280 bytes).
MAX_BATCH_BYTES = 1400


def join_frames(frames: list[bytes], limit: int = MAX_BATCH_BYTES) -> list[bytes]:
    """Whole frames, in order, joined into as few chunks of at most `limit` bytes as a
    greedy fill gives (a frame longer than `limit` travels alone; no frame is ever split)."""
    chunks: list[bytes] = []
    group: list[bytes] = []
    size = 0
    for frame in frames:
        if group and size + len(frame) > limit:
            chunks.append(b"".join(group))
            group, size = [], 0
        group.append(frame)
        size += len(frame)
    if group:
        chunks.append(b"".join(group))
    return chunks


# ------------------------------------------------------------------------------ framing

# pymavlink's X.25 CRC (fastcrc's, in C), or None when fastcrc is missing: then every frame
# is packed by pymavlink itself.
_MCRF4XX = getattr(mavlink, "mcrf4xx", None)
_V2_HEADER = struct.Struct("<BBBBBBHB")  # len, incompat, compat, seq, sys, comp, id (24 bit)
_V1_HEADER = struct.Struct("<BBBBB")  # len, seq, sys, comp, id
# message class -> (payload packer, message id, CRC extra as a byte), or None: pymavlink packs
_FRAMING: dict[type, tuple[Callable[[object], bytes], int, bytes] | None] = {}


def _payload_packer(cls: type) -> Callable[[object], bytes] | None:
    """What pymavlink's generated `pack` hands its framing: the struct-packed payload, fields
    in wire order, arrays flattened, char arrays as the raw bytes given (`_<name>_raw`).
    None for a class without pymavlink's usual metadata (it is then packed by pymavlink)."""
    try:
        names = list(cls.ordered_fieldnames)  # type: ignore[attr-defined]
        lengths = list(cls.array_lengths)  # type: ignore[attr-defined]
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))  # type: ignore[attr-defined]
        pack = cls.unpacker.pack  # type: ignore[attr-defined]
    except (AttributeError, TypeError, ValueError):
        return None
    if len(names) != len(lengths) or not names or set(names) != set(types):
        return None
    attrs = [f"_{n}_raw" if types[n] == "char" and k else n
             for n, k in zip(names, lengths, strict=True)]
    get = operator.attrgetter(*attrs)
    arrays = [(i, k) for i, (n, k) in enumerate(zip(names, lengths, strict=True))
              if k and types[n] != "char"]
    single = len(attrs) == 1  # attrgetter of one name gives the value, not a tuple
    if not arrays:
        return (lambda msg: pack(get(msg))) if single else (lambda msg: pack(*get(msg)))

    def packer(msg) -> bytes:
        values = (get(msg),) if single else get(msg)
        flat: list = []
        start = 0
        for i, k in arrays:  # each array's first k elements in place of the array
            flat.extend(values[start:i])
            flat.extend(values[i][j] for j in range(k))
            start = i + 1
        flat.extend(values[start:])
        return pack(*flat)

    return packer


def _framing(cls: type) -> tuple[Callable[[object], bytes], int, bytes] | None:
    spec = _FRAMING.get(cls, False)
    if spec is False:
        packer = _payload_packer(cls) if _MCRF4XX is not None else None
        msgid, extra = getattr(cls, "id", None), getattr(cls, "crc_extra", None)
        spec = None if packer is None or not isinstance(msgid, int) or not isinstance(
            extra, int) else (packer, msgid, bytes((extra,)))
        _FRAMING[cls] = spec
    return spec  # type: ignore[return-value]


def frame_unsigned(msg, seq: int, sysid: int, compid: int, mavlink1: bool = False) -> bytes | None:
    """The unsigned frame pymavlink's `msg.pack(mav)` makes (same bytes), several times
    cheaper: no header object, one CRC call per part. None if this message must be packed by
    pymavlink (no fastcrc, an unusual class, or an id MAVLink 1 cannot carry)."""
    spec = _FRAMING.get(msg.__class__) or _framing(msg.__class__)
    if spec is None:
        return None
    packer, msgid, extra = spec
    payload = packer(msg)
    if mavlink1:
        if msgid > 255:
            return None
        head = _V1_HEADER.pack(len(payload), seq, sysid, compid, msgid)
        magic = b"\xfe"
    else:
        # MAVLink 2 drops the payload's trailing zeros (keeping at least one byte)
        if payload[-1:] == b"\x00":
            payload = payload.rstrip(b"\x00") or payload[:1]
        head = _V2_HEADER.pack(len(payload), 0, 0, seq, sysid, compid, msgid & 0xFFFF,
                               msgid >> 16)
        magic = b"\xfd"
    body = head + payload
    crc = _MCRF4XX(extra, _MCRF4XX(body, 0xFFFF))  # type: ignore[misc]
    return magic + body + crc.to_bytes(2, "little")


@dataclass
class Signing:
    """MAVLink 2 signing of one stand-in (docs/WIRE.md §5.3).

    key: 32-byte secret, None = signing off (accept everything, sign nothing).
    accept_unsigned(msg_id) -> bool: whether an unsigned (or badly signed) frame of that id
    is still accepted while a key is set (PX4 MAV_SIGN_CFG, ArduPilot's allow-list).
    """

    key: bytes | None = None
    accept_unsigned: object = None  # Callable[[int], bool]


def frame_identity(buf: bytes) -> bytes:
    """A MAVLink frame without what its sender's sequence and signing change: MAVLink 2 all
    but the sequence byte, the CRC and a signature; MAVLink 1 all but the sequence and CRC."""
    if len(buf) >= 12 and buf[0] == 0xFD:
        end = len(buf) - 2 - (13 if buf[2] & 0x01 else 0)
        return buf[:4] + buf[5:end]
    if len(buf) >= 8 and buf[0] == 0xFE:
        return buf[:2] + buf[3:-2]
    return buf


def signing_timestamp_now() -> int:
    """Signing timestamp: units of 10 us since 2015-01-01 00:00:00 UTC (wall clock)."""
    return int((time.time() - 1420070400.0) * 1e5)


class Parser:
    """A robust pymavlink parser for one source; counts what it had to throw away."""

    def __init__(self, counters: Counter, signing: Signing | None = None):
        self.counters = counters
        self._new_mav(signing)

    def _new_mav(self, signing: Signing | None) -> None:
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.apply_signing(signing)

    def apply_signing(self, signing: Signing | None) -> None:
        self._signing = signing
        sg = self.mav.signing
        if signing is None or signing.key is None:
            sg.secret_key = None
            sg.allow_unsigned_callback = None
            return
        sg.secret_key = signing.key
        sg.timestamp = signing_timestamp_now()
        accept = signing.accept_unsigned
        sg.allow_unsigned_callback = (lambda _mav, msg_id: bool(accept(msg_id))) if accept \
            else None

    def feed(self, data: bytes) -> list:
        out = []
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            self.counters["garbage_frames"] += 1
            return out
        except Exception:  # noqa: BLE001 - a parser bug must never stop the stand-in
            self.counters["parser_errors"] += 1
            self._new_mav(self._signing)
            return out
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                if "signature" in reason:
                    self.counters["rejected_signature"] += 1  # dropped silently, no ACK
                else:
                    self.counters["garbage_frames"] += 1
                continue
            out.append(msg)
        return out
