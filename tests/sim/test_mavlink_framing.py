"""The stand-in's own framing (sim/mavlink_io/links.py `frame_unsigned`): for every message
class of the dialect, MAVLink 2 and MAVLink 1, the very bytes pymavlink's `msg.pack(mav)`
makes, so telemetry on the wire is unchanged; signed frames are still pymavlink's."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.mavlink_io import extra_dialect
from sim.mavlink_io.framing import Signing, frame_unsigned
from sim.mavlink_io.links import Link

pytestmark = pytest.mark.timeout(60)

_INT_RANGES = {
    "uint8_t": (0, 2**8), "int8_t": (-2**7, 2**7), "uint16_t": (0, 2**16),
    "int16_t": (-2**15, 2**15), "uint32_t": (0, 2**32), "int32_t": (-2**31, 2**31),
    "uint64_t": (0, 2**64), "int64_t": (-2**63, 2**63), "uint8_t_mavlink_version": (0, 2**8),
}


def _message_classes(module) -> list[type]:
    """The generated message classes (not MAVLink_unknown and MAVLink_bad_data)."""
    return [cls for cls in vars(module).values()
            if isinstance(cls, type) and issubclass(cls, mavlink.MAVLink_message)
            and hasattr(cls, "unpacker") and isinstance(getattr(cls, "id", None), int)
            and list(inspect.signature(cls.__init__).parameters)[1:] == list(cls.fieldnames)]


def _value(rng: np.random.Generator, ftype: str, length: int, zero_tail: bool):
    """A random value of one field; `zero_tail`: zeros (to exercise the v2 trimming)."""
    if ftype == "char":
        n = max(length, 1)
        text = bytes(rng.integers(32, 127, n).tolist())
        return (b"\x00" * n if zero_tail else text) if length else text[:1]

    def one():
        if zero_tail:
            return 0 if ftype in _INT_RANGES else 0.0
        if ftype in _INT_RANGES:
            lo, hi = _INT_RANGES[ftype]
            return int(rng.integers(lo, hi, dtype=np.uint64 if hi > 2**63 else np.int64))
        return float(np.float32(rng.normal(0.0, 100.0)))

    return [one() for _ in range(length)] if length else one()


def _instance(cls: type, rng: np.random.Generator, zero_tail: bool):
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    params = list(inspect.signature(cls.__init__).parameters)[1:]
    # the second half of the fields zero (trimmed in MAVLink 2), or random everywhere
    values = {n: _value(rng, types[n], lengths[n], zero_tail and k >= len(params) // 2)
              for k, n in enumerate(params)}
    return cls(**values)


@pytest.mark.parametrize("zero_tail", [False, True])
def test_every_dialect_message_frames_as_pymavlink_packs_it(zero_tail):
    rng = np.random.default_rng(7)
    classes = _message_classes(mavlink)
    extra = extra_dialect.load()
    if extra is not None:
        classes += _message_classes(extra)
    assert len(classes) > 250
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for seq, cls in enumerate(classes):
        msg = _instance(cls, rng, zero_tail)
        mav.seq = seq % 256
        ours = frame_unsigned(msg, mav.seq, 1, 1)
        assert ours == msg.pack(mav), cls.__name__
        if cls.id <= 255:
            assert frame_unsigned(msg, mav.seq, 1, 1, mavlink1=True) == msg.pack(
                mav, force_mavlink1=True), cls.__name__
        else:  # MAVLink 1 cannot carry it: left to pymavlink (which refuses it)
            assert frame_unsigned(msg, mav.seq, 1, 1, mavlink1=True) is None


def test_a_link_frames_with_its_ids_and_sequence_and_signs_with_pymavlink():
    link = Link(0, "test", "onboard", 42, 7)
    ref = mavlink.MAVLink(None, srcSystem=42, srcComponent=7)
    msg = mavlink.MAVLink_attitude_message(5, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0)
    for _ in range(300):  # the sequence wraps at 256
        assert link.pack(msg) == msg.pack(ref)
        ref.seq = (ref.seq + 1) % 256
    link.set_signing(Signing(bytes(range(32))))
    signed = link.pack(msg)
    assert signed[2] & mavlink.MAVLINK_IFLAG_SIGNED and len(signed) == len(msg.pack(ref)) + 13
    parser = mavlink.MAVLink(None)
    parser.signing.secret_key = bytes(range(32))
    got = parser.parse_buffer(signed)
    assert [m.get_type() for m in got] == ["ATTITUDE"] and got[0].get_signed()


def test_without_fastcrc_every_frame_is_left_to_pymavlink(monkeypatch):
    from sim.mavlink_io import framing

    monkeypatch.setattr(framing, "_MCRF4XX", None)
    monkeypatch.setattr(framing, "_FRAMING", {})
    msg = mavlink.MAVLink_attitude_message(5, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0)
    assert frame_unsigned(msg, 0, 1, 1) is None
    link = Link(0, "test", "onboard", 1, 1)
    assert link.pack(msg) == msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
