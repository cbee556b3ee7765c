"""The raw-frame protocol: roundtrips, validation of every header field, resynchronisation."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.io.frame_protocol import (
    FLAG_LOCKSTEP,
    HEADER_SIZE,
    MAGIC,
    FrameDecoder,
    FrameProtocolError,
    pack_frame,
    pack_header,
    pack_tick,
    parse_header,
)


def _image(rng, shape=(48, 64, 3)):
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def _with_field(header: bytes, fmt: str, offset: int, value: int, fix_crc: bool = True) -> bytes:
    raw = bytearray(header)
    struct.pack_into(fmt, raw, offset, value)
    if fix_crc:
        struct.pack_into("<I", raw, 40, zlib.crc32(bytes(raw[:40])))
    return bytes(raw)


def test_header_is_44_bytes_little_endian():
    h = pack_header(7, 123456789, 640, 480, 1, FLAG_LOCKSTEP)
    assert len(h) == HEADER_SIZE == 44
    assert h[:4] == MAGIC
    assert struct.unpack_from("<HHQQIIHHI", h, 4) == (1, 44, 7, 123456789, 640, 480, 1, 1, 921600)


def test_roundtrip_bgr_and_gray_in_any_chunking():
    rng = np.random.default_rng(1)
    imgs = [_image(rng), _image(rng, (30, 20)), _image(rng, (1, 1, 3))]
    stream = b"".join(pack_frame(i, 1000 * i + 5, img) for i, img in enumerate(imgs))
    for chunk in (1, 7, 44, 1000, len(stream)):
        dec = FrameDecoder(strict=True)
        frames = []
        for k in range(0, len(stream), chunk):
            frames += dec.feed(stream[k:k + chunk])
        assert [f.seq for f in frames] == [0, 1, 2]
        assert [f.exposure_us for f in frames] == [5, 1005, 2005]
        for f, img in zip(frames, imgs, strict=True):
            assert f.image.shape == img.shape and np.array_equal(f.image, img)
        assert dec.errors == 0 and dec.buffered == 0


@pytest.mark.parametrize(
    "fmt, offset, value, message",
    [
        ("<H", 4, 2, "version 2"),
        ("<H", 6, 12, "header_size"),
        ("<I", 24, 0, "frame size"),
        ("<I", 28, 9000, "frame size"),
        ("<H", 32, 9, "pixel format"),
        ("<I", 36, 5, "payload_len"),
    ],
)
def test_invalid_fields_give_clear_errors(fmt, offset, value, message):
    bad = _with_field(pack_header(1, 2, 64, 48, 1), fmt, offset, value)
    with pytest.raises(FrameProtocolError, match=message):
        parse_header(bad)
    with pytest.raises(FrameProtocolError, match=message):
        FrameDecoder(strict=True).feed(bad + bytes(64 * 48 * 3))


def test_bad_magic_and_checksum():
    with pytest.raises(FrameProtocolError, match="bad magic"):
        FrameDecoder(strict=True).feed(b"GET / HTTP/1.1\r\n" + bytes(64))
    flipped = _with_field(pack_header(1, 2, 64, 48, 1), "<Q", 8, 99, fix_crc=False)
    with pytest.raises(FrameProtocolError, match="checksum"):
        parse_header(flipped)


def test_resynchronises_after_garbage_and_corrupt_headers():
    rng = np.random.default_rng(2)
    good = [pack_frame(i, i, _image(rng)) for i in range(3)]
    corrupt = bytearray(good[1])
    corrupt[20] ^= 0xFF  # inside the header: the CRC catches it
    # A fake magic inside garbage must not fool the decoder either.
    stream = rng.bytes(333) + MAGIC + rng.bytes(60) + good[0] + bytes(corrupt) + good[2]
    dec = FrameDecoder()
    frames = []
    for k in range(0, len(stream), 4096):
        frames += dec.feed(stream[k:k + 4096])
    assert [f.seq for f in frames] == [0, 2]
    assert dec.errors >= 2 and dec.last_error
    assert np.array_equal(frames[1].image, np.frombuffer(good[2][44:], np.uint8).reshape(48, 64, 3))


def test_pack_rejects_unframeable_images():
    with pytest.raises(FrameProtocolError, match="uint8"):
        pack_frame(0, 0, np.zeros((4, 4, 3), np.float32))
    with pytest.raises(FrameProtocolError, match="BGR"):
        pack_frame(0, 0, np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(FrameProtocolError, match="u64"):
        pack_header(-1, 0, 4, 4, 1)


def test_tick_records_roundtrip_and_are_validated():
    rng = np.random.default_rng(3)
    stream = pack_frame(0, 10, _image(rng)) + pack_tick(0, 20_000, FLAG_LOCKSTEP)
    frames = FrameDecoder(strict=True).feed(stream)
    assert [f.is_tick for f in frames] == [False, True]
    assert frames[1].exposure_us == 20_000 and frames[1].image.size == 0
    bad = _with_field(pack_tick(0, 1), "<I", 24, 64)  # a tick that claims pixels
    with pytest.raises(FrameProtocolError, match="tick record must have no pixels"):
        parse_header(bad)


@settings(max_examples=60, deadline=None)
@given(
    garbage=st.lists(st.binary(max_size=300), min_size=4, max_size=4),
    chunk=st.integers(1, 5000),
)
def test_any_garbage_between_frames_is_skipped(garbage, chunk):
    rng = np.random.default_rng(0)
    frames = [pack_frame(i, i, _image(rng, (8, 8, 3))) for i in range(3)]
    stream = garbage[0] + frames[0] + garbage[1] + frames[1] + garbage[2] + frames[2] + garbage[3]
    dec = FrameDecoder()
    out = []
    for k in range(0, len(stream), chunk):
        out += dec.feed(stream[k:k + chunk])
    assert [f.seq for f in out] == [0, 1, 2]


@settings(max_examples=40, deadline=None)
@given(chunks=st.lists(st.integers(1, 5000), min_size=1, max_size=40))
def test_receiving_into_the_payload_space_gives_the_same_frames(chunks):
    """A reader that `recv_into`s the decoder's payload space (the camera thread) and one
    that feeds every byte get the same frames, tick records and all, in any chunking."""
    rng = np.random.default_rng(2)
    imgs = [_image(rng), _image(rng, (30, 20)), _image(rng, (40, 50, 3))]
    stream = (pack_frame(0, 5, imgs[0]) + pack_tick(0, 10) + pack_frame(1, 15, imgs[1])
              + pack_frame(2, 25, imgs[2]) + pack_tick(2, 30))
    dec, frames, pos, k = FrameDecoder(strict=True), [], 0, 0
    while pos < len(stream):
        want = chunks[k % len(chunks)]
        k += 1
        space = dec.payload_space()
        if space is None:
            data = stream[pos:pos + want]
            frames += dec.feed(data)
        else:
            data = stream[pos:pos + min(want, len(space))]
            space[:len(data)] = data  # what recv_into does
            frames += dec.payload_received(len(data))
        pos += len(data)
        assert dec.buffered == 0 or pos < len(stream)
    assert [(f.seq, f.exposure_us, f.is_tick) for f in frames] == [
        (0, 5, False), (0, 10, True), (1, 15, False), (2, 25, False), (2, 30, True)]
    for f, img in zip([f for f in frames if not f.is_tick], imgs, strict=True):
        assert np.array_equal(f.image, img) and f.image.flags.writeable
    with pytest.raises(ValueError, match="payload_received"):
        dec.payload_received(1)  # nothing is being received
