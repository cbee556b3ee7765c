"""Camera frames on a byte stream: a fixed, versioned little-endian header + the image.

The stand-in sends its rendered frames to the companion with this framing on a loopback TCP
stream (default 127.0.0.1:5610), either as raw pixels (exactly what was rendered) or, as a USB
camera delivers MJPEG, as one baseline JPEG per frame. docs/FRAME_PROTOCOL.md is the
reference; in short, every frame is a 44-byte header followed by `payload_len` bytes of image,
raw rows top to bottom with no padding, or a JPEG (`companion.io.jpeg_codec`):

    offset size type  field
    0      4    bytes magic          b"IBVF"
    4      2    u16   version        1
    6      2    u16   header_size    44 (bytes from the magic to the first pixel)
    8      8    u64   seq            frame sequence number, +1 per rendered frame
    16     8    u64   exposure_us    exposure time, microseconds on the autopilot boot clock
    24     4    u32   width          pixels
    28     4    u32   height         pixels
    32     2    u16   pixel_format   1 = BGR8 (3 bytes/pixel), 2 = GRAY8 (1 byte/pixel),
                                     3 = JPEG (one baseline JPEG of width x height),
                                     0 = NONE (tick records only)
    34     2    u16   flags          bit 0: sent by a lockstep stand-in; bit 1: tick record
    36     4    u32   payload_len    width * height * bytes per pixel; JPEG: its length,
                                     at most jpeg_payload_limit(width, height)
    40     4    u32   header_crc32   zlib.crc32 of bytes 0..39

A tick record (flag bit 1, pixel_format 0, width = height = payload_len = 0) carries no image:
it says "every frame published up to autopilot time `exposure_us` has been sent". A lockstep
stand-in sends one per tick so the companion can wait for it and know it has every frame due
(see docs/FRAME_PROTOCOL.md, "Lockstep").

The header CRC makes resynchronisation safe: after garbage the decoder scans for the next
magic and accepts a header only if its CRC, version and sizes check out. Pure: no sockets.
"""

from __future__ import annotations

import struct
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from companion.io.jpeg_codec import JpegError, decode_jpeg

MAGIC = b"IBVF"
VERSION = 1
_HEAD = struct.Struct("<4sHHQQIIHHI")  # everything the CRC covers: 40 bytes
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEAD.size + _CRC.size  # 44

PIXEL_NONE = 0  # tick records
PIXEL_BGR8 = 1
PIXEL_GRAY8 = 2
PIXEL_JPEG = 3  # compressed: payload_len is the JPEG's length, not implied by the size
BYTES_PER_PIXEL = {PIXEL_BGR8: 3, PIXEL_GRAY8: 1}
PIXEL_FORMAT_NAMES = {PIXEL_BGR8: "BGR8", PIXEL_GRAY8: "GRAY8", PIXEL_JPEG: "JPEG"}
# A JPEG may exceed the raw image by its markers and tables (a tiny frame's JPEG is larger
# than its pixels); one maximal marker segment (64 KiB) covers any metadata a camera adds.
JPEG_OVERHEAD_BYTES = 1 << 16
JPEG_MIN_BYTES = 4  # start-of-image + end-of-image markers

FLAG_LOCKSTEP = 0x0001
FLAG_TICK = 0x0002

MAX_DIMENSION = 8192
_MAX_HEADER_SIZE = 1024  # a future minor extension may lengthen the header up to this
_HEADER_CHUNK = 2 * _MAX_HEADER_SIZE  # stream bytes staged at a time while seeking a header


class FrameProtocolError(ValueError):
    """A frame or header violates the framing; the message says which field and how."""


@dataclass(frozen=True)
class Frame:
    """One camera frame: what every frame source returns.

    seq: the source's sequence number; exposure_us: exposure time on the autopilot clock
    (microseconds since its boot); image: (H, W, 3) BGR or (H, W) grey, uint8.
    arrival_us: when it reached the companion (local monotonic clock, microseconds), if known.
    """

    seq: int
    exposure_us: int
    image: np.ndarray = field(repr=False)
    flags: int = 0
    arrival_us: int | None = None

    @property
    def is_tick(self) -> bool:
        """A tick record: no image; exposure_us is the stream time it vouches for."""
        return bool(self.flags & FLAG_TICK)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


def pixel_format_of(image: np.ndarray) -> int:
    """The pixel format code of an image array, or FrameProtocolError if it has none."""
    if image.dtype != np.uint8:
        raise FrameProtocolError(f"frames must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return PIXEL_BGR8
    if image.ndim == 2:
        return PIXEL_GRAY8
    raise FrameProtocolError(f"frames must be (H, W, 3) BGR or (H, W) grey, got {image.shape}")


def jpeg_payload_limit(width: int, height: int) -> int:
    """The largest JPEG payload a width x height record may carry: its raw BGR8 size plus
    JPEG_OVERHEAD_BYTES (an encoder whose output is larger sends the frame raw)."""
    return width * height * BYTES_PER_PIXEL[PIXEL_BGR8] + JPEG_OVERHEAD_BYTES


def _payload_problem(fmt: int, width: int, height: int, payload_len: int) -> str | None:
    """Why `payload_len` is wrong for this format and size, or None if it is right."""
    if fmt == PIXEL_JPEG:
        limit = jpeg_payload_limit(width, height)
        if JPEG_MIN_BYTES <= payload_len <= limit:
            return None
        return (f"payload_len {payload_len} outside {JPEG_MIN_BYTES}..{limit} bytes for a "
                f"{width}x{height} JPEG")
    expected = width * height * BYTES_PER_PIXEL[fmt]
    if payload_len == expected:
        return None
    return (f"payload_len {payload_len} does not match {width}x{height} "
            f"{PIXEL_FORMAT_NAMES[fmt]} ({expected} bytes)")


def pack_header(
    seq: int, exposure_us: int, width: int, height: int, pixel_format: int, flags: int = 0,
    payload_len: int | None = None,
) -> bytes:
    """The 44-byte header of a frame (send the payload right after it). `payload_len` is
    implied by the size for raw formats and required for JPEG (the JPEG's length)."""
    if pixel_format not in PIXEL_FORMAT_NAMES:
        raise FrameProtocolError(f"unknown pixel format code {pixel_format}")
    if not (0 < width <= MAX_DIMENSION and 0 < height <= MAX_DIMENSION):
        raise FrameProtocolError(f"frame size {width}x{height} outside 1..{MAX_DIMENSION}")
    if not (0 <= seq < 1 << 64 and 0 <= exposure_us < 1 << 64):
        raise FrameProtocolError(f"seq and exposure_us must fit u64, got {seq}, {exposure_us}")
    if not 0 <= flags < 1 << 16:
        raise FrameProtocolError(f"flags must fit u16, got {flags}")
    if payload_len is None:
        if pixel_format == PIXEL_JPEG:
            raise FrameProtocolError("a JPEG header needs the JPEG's payload_len")
        payload_len = width * height * BYTES_PER_PIXEL[pixel_format]
    problem = _payload_problem(pixel_format, width, height, payload_len)
    if problem is not None:
        raise FrameProtocolError(problem)
    head = _HEAD.pack(
        MAGIC, VERSION, HEADER_SIZE, seq, exposure_us, width, height, pixel_format, flags,
        payload_len,
    )
    return head + _CRC.pack(zlib.crc32(head))


def pack_tick(seq: int, time_us: int, flags: int = 0) -> bytes:
    """A tick record: every frame up to autopilot time `time_us` has been sent before it."""
    if not (0 <= seq < 1 << 64 and 0 <= time_us < 1 << 64):
        raise FrameProtocolError(f"seq and time_us must fit u64, got {seq}, {time_us}")
    head = _HEAD.pack(MAGIC, VERSION, HEADER_SIZE, seq, time_us, 0, 0, PIXEL_NONE,
                      (flags | FLAG_TICK) & 0xFFFF, 0)
    return head + _CRC.pack(zlib.crc32(head))


def pack_frame(seq: int, exposure_us: int, image: np.ndarray, flags: int = 0) -> bytes:
    """Header + pixels as one bytes object (copies the pixels; servers send them separately)."""
    fmt = pixel_format_of(image)
    header = pack_header(int(seq), int(exposure_us), image.shape[1], image.shape[0], fmt, flags)
    return header + np.ascontiguousarray(image).tobytes()


def pack_jpeg_frame(seq: int, exposure_us: int, width: int, height: int, jpeg: bytes,
                    flags: int = 0) -> bytes:
    """Header + one JPEG of a width x height image as one bytes object."""
    return pack_header(int(seq), int(exposure_us), width, height, PIXEL_JPEG, flags,
                       len(jpeg)) + bytes(jpeg)


@dataclass(frozen=True)
class FrameHeader:
    seq: int
    exposure_us: int
    width: int
    height: int
    pixel_format: int
    flags: int
    payload_len: int
    header_size: int


def parse_header(data: bytes | bytearray | memoryview) -> FrameHeader:
    """Validate and decode a header (at least HEADER_SIZE bytes); FrameProtocolError if bad."""
    if len(data) < HEADER_SIZE:
        raise FrameProtocolError(f"header needs {HEADER_SIZE} bytes, got {len(data)}")
    head = bytes(data[: _HEAD.size])
    (magic, version, header_size, seq, exposure_us, width, height, fmt, flags, payload_len) = (
        _HEAD.unpack(head)
    )
    if magic != MAGIC:
        raise FrameProtocolError(f"bad magic {magic!r} (expected {MAGIC!r}): not a frame stream")
    (crc,) = _CRC.unpack_from(bytes(data[_HEAD.size:HEADER_SIZE]))
    if crc != zlib.crc32(head):
        raise FrameProtocolError("header checksum mismatch: corrupt header")
    if version != VERSION:
        raise FrameProtocolError(f"unsupported frame protocol version {version} (this reads 1)")
    if not HEADER_SIZE <= header_size <= _MAX_HEADER_SIZE:
        raise FrameProtocolError(f"bad header_size {header_size} (expected {HEADER_SIZE}..1024)")
    if flags & FLAG_TICK:
        if fmt != PIXEL_NONE or width or height or payload_len:
            raise FrameProtocolError("a tick record must have no pixels (format 0, size 0x0)")
        return FrameHeader(seq, exposure_us, 0, 0, PIXEL_NONE, flags, 0, header_size)
    if fmt not in PIXEL_FORMAT_NAMES:
        raise FrameProtocolError(f"unknown pixel format code {fmt}")
    if not (0 < width <= MAX_DIMENSION and 0 < height <= MAX_DIMENSION):
        raise FrameProtocolError(f"bad frame size {width}x{height} (1..{MAX_DIMENSION})")
    problem = _payload_problem(fmt, width, height, payload_len)
    if problem is not None:
        raise FrameProtocolError(problem)
    return FrameHeader(seq, exposure_us, width, height, fmt, flags, payload_len, header_size)


_NO_IMAGE = np.zeros((0, 0), dtype=np.uint8)
_NO_IMAGE.flags.writeable = False


class FrameDecoder:
    """Incremental decoder: feed it stream bytes, get complete frames back.

    Tick records come out as Frames with `is_tick` set and an empty image. On a corrupt
    header it either raises FrameProtocolError (strict=True: the caller drops the
    connection) or counts the error, skips to the next valid header and carries on
    (strict=False, the default). `errors` counts the corrupt headers seen, `last_error` says
    what the latest one was, `skipped_bytes` how much garbage was thrown away. A JPEG record
    whose payload does not decode to the announced image is dropped and counted apart
    (`decode_errors`, `last_decode_error`; strict: FrameProtocolError): its framing was
    right, so the stream stays in step.

    `max_size` (width, height): a header announcing a larger frame than this is refused like
    a corrupt one, before a byte of its payload is read or allocated (a camera source passes
    the configured camera's size, so a hostile or broken peer cannot make it allocate up to
    8192 x 8192 x 3 bytes per header).
    """

    def __init__(self, *, strict: bool = False,
                 max_size: tuple[int, int] | None = None) -> None:
        self.strict = strict
        if max_size is not None and not (0 < max_size[0] <= MAX_DIMENSION
                                         and 0 < max_size[1] <= MAX_DIMENSION):
            raise ValueError(f"max_size {max_size} outside 1..{MAX_DIMENSION}")
        self.max_size = max_size
        self._buf = bytearray()  # header bytes (and any garbage before them)
        self._header: FrameHeader | None = None
        # The pixels of the record being received: copied in once, straight from the
        # stream's chunks (a 640x480 frame is 0.9 MB: no staging buffer, no memmove), into
        # an uninitialised array (a bytearray would be zero-filled first: one more pass).
        self._payload: memoryview | None = None
        self._filled = 0
        self.errors = 0
        self.last_error: str | None = None
        self.skipped_bytes = 0
        self.frames = 0
        # JPEG records: how many decoded, how many would not (each dropped), the time spent.
        self.decoded = 0
        self.decode_errors = 0
        self.last_decode_error: str | None = None
        self.decode_s = 0.0

    @property
    def buffered(self) -> int:
        """Bytes held of records not yet complete (0: nothing is half-received)."""
        held = len(self._buf)
        if self._payload is not None and self._header is not None:
            held += self._header.header_size + self._filled
        return held

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        view = memoryview(data).cast("B")
        pos, size = 0, len(view)
        out: list[Frame] = []
        while True:
            if self._payload is not None:
                pos = self._fill_payload(view, pos)
                if self._filled < len(self._payload):
                    return out  # every byte taken: the rest of the pixels comes later
                out += self._finish_payload()
                continue
            if self._header is None:
                self._take_header()
            header = self._header
            if header is not None and len(self._buf) >= header.header_size:
                del self._buf[:header.header_size]
                if header.payload_len == 0:  # a tick record
                    self._header = None
                    out.append(Frame(header.seq, header.exposure_us, _NO_IMAGE, header.flags))
                else:
                    pixels = np.empty(header.payload_len, dtype=np.uint8)
                    self._payload, self._filled = memoryview(pixels), 0
                continue
            if pos >= size:
                return out
            # Header bytes are staged in small chunks, so the pixels after them are not.
            take = min(size - pos, _HEADER_CHUNK)
            self._buf += view[pos:pos + take]
            pos += take

    def payload_space(self) -> memoryview | None:
        """Where the rest of the pixels being received go, for a reader that receives into
        it directly (`sock.recv_into`, then `payload_received`): None when no frame is half
        received or bytes are still staged."""
        if self._payload is None or self._buf:
            return None
        return self._payload[self._filled:]

    def payload_received(self, n: int) -> list[Frame]:
        """`n` bytes were written at the start of `payload_space()`: the frame, if complete."""
        payload = self._payload
        if payload is None or not 0 <= n <= len(payload) - self._filled:
            raise ValueError(f"payload_received({n}) without that much payload_space()")
        self._filled += n
        return self._finish_payload() if self._filled == len(payload) else []

    def _fill_payload(self, view: memoryview, pos: int) -> int:
        """Copy what is staged, then what `view` holds from `pos`, into the pixels."""
        payload = self._payload
        assert payload is not None
        if self._buf:
            take = min(len(payload) - self._filled, len(self._buf))
            payload[self._filled:self._filled + take] = self._buf[:take]
            del self._buf[:take]
            self._filled += take
        take = min(len(payload) - self._filled, len(view) - pos)
        if take > 0:
            payload[self._filled:self._filled + take] = view[pos:pos + take]
            self._filled += take
            pos += take
        return pos

    def _finish_payload(self) -> list[Frame]:
        """The completed record as a frame ([] if its JPEG would not decode)."""
        header, payload = self._header, self._payload
        assert header is not None and payload is not None
        self._header, self._payload, self._filled = None, None, 0
        if header.pixel_format == PIXEL_JPEG:
            image = self._decode_jpeg(header, payload)
            if image is None:
                return []
        else:
            shape = (header.height, header.width, 3) if header.pixel_format == PIXEL_BGR8 \
                else (header.height, header.width)
            image = np.asarray(payload.obj).reshape(shape)  # the array received into: writable
        self.frames += 1
        return [Frame(header.seq, header.exposure_us, image, header.flags)]

    def _decode_jpeg(self, header: FrameHeader, payload: memoryview) -> np.ndarray | None:
        """The record's JPEG decoded, timed and counted; None (counted, named in
        `last_decode_error`) if it is not the announced image: the stream itself is intact,
        so decoding goes on with the next record."""
        t0 = time.perf_counter()
        try:
            image = decode_jpeg(payload, header.width, header.height)
        except JpegError as exc:
            self.decode_errors += 1
            self.last_decode_error = f"frame {header.seq}: undecodable JPEG: {exc}"
            if self.strict:
                raise FrameProtocolError(self.last_decode_error) from None
            return None
        finally:
            self.decode_s += time.perf_counter() - t0
        self.decoded += 1
        return image

    def _take_header(self) -> bool:
        """Parse a header at the buffer's start, resynchronising past garbage. True if found."""
        while True:
            if len(self._buf) < len(MAGIC):
                return False
            if self._buf[: len(MAGIC)] != MAGIC:
                self._fail(f"bad magic {bytes(self._buf[:4])!r} (expected {MAGIC!r})")
                self._skip_to_magic(1)
                continue
            if len(self._buf) < HEADER_SIZE:
                return False
            try:
                header = parse_header(self._buf)
                self._check_size(header)
                self._header = header
                return True
            except FrameProtocolError as exc:
                self._fail(str(exc))
                self._skip_to_magic(1)

    def _check_size(self, header: FrameHeader) -> None:
        if self.max_size is None or header.payload_len == 0:
            return
        max_w, max_h = self.max_size
        if header.width > max_w or header.height > max_h:
            raise FrameProtocolError(
                f"frame {header.seq} announces {header.width}x{header.height}, larger than "
                f"the camera's {max_w}x{max_h}: refused before its payload")

    def _fail(self, message: str) -> None:
        self.errors += 1
        self.last_error = message
        if self.strict:
            raise FrameProtocolError(message)

    def _skip_to_magic(self, start: int) -> None:
        idx = self._buf.find(MAGIC, start)
        if idx < 0:
            # Keep a tail that may be the start of a magic split across reads.
            idx = max(len(self._buf) - (len(MAGIC) - 1), start)
            idx = min(idx, len(self._buf))
        self.skipped_bytes += idx
        del self._buf[:idx]
