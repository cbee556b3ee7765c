"""One frame as one baseline JPEG image: the decoder of the frame protocol's JPEG pixel format
(docs/FRAME_PROTOCOL.md, "JPEG records"), OpenCV's libjpeg. The stand-in, like a camera,
has its own encoder (`sim/camera/frame_encoder.py`).

`decode_jpeg` turns a received record back into the BGR (or grey) array a raw record would
have carried. Before decoding it reads the JPEG's own frame header (SOF) and refuses an image
whose size differs from the record header's, which is not baseline, or whose data is cut
short, so a hostile or broken payload can neither allocate more than the header announced
nor be passed off as some other image format that OpenCV would also read. Pure: bytes in,
arrays out.
"""

from __future__ import annotations

import cv2
import numpy as np

_SOI = b"\xff\xd8"
_EOI = b"\xff\xd9"
_SOF_BASELINE = 0xC0
# Start-of-frame markers of every JPEG process (C4 DHT, C8 JPG, CC DAC are not frames).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])  # TEM, RSTn: no length field
_SOS = 0xDA


class JpegError(ValueError):
    """A payload that is not the baseline JPEG image its record header announced."""


def jpeg_geometry(data: bytes | bytearray | memoryview) -> tuple[int, int, int, int]:
    """(width, height, components, SOF marker) from a JPEG's frame header, reading markers
    only (no pixel data); JpegError naming what is wrong."""
    view = memoryview(data).cast("B")
    if bytes(view[:2]) != _SOI:
        raise JpegError("not a JPEG image (no start-of-image marker FF D8)")
    pos, size = 2, len(view)
    while pos + 4 <= size:
        if view[pos] != 0xFF:
            raise JpegError(f"corrupt JPEG: no marker at byte {pos}")
        marker = view[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        if marker == _SOS or marker == 0xD9:
            break
        length = int.from_bytes(view[pos + 2:pos + 4], "big")
        if length < 2:
            raise JpegError(f"corrupt JPEG: marker FF {marker:02X} has length {length}")
        if marker in _SOF_MARKERS:
            if pos + 10 > size or length < 8:
                raise JpegError("corrupt JPEG: frame header cut short")
            height = int.from_bytes(view[pos + 5:pos + 7], "big")
            width = int.from_bytes(view[pos + 7:pos + 9], "big")
            return width, height, int(view[pos + 9]), int(marker)
        pos += 2 + length
    raise JpegError("corrupt JPEG: no frame header (SOF) before the image data")


def decode_jpeg(data: bytes | bytearray | memoryview, width: int, height: int) -> np.ndarray:
    """The (height, width, 3) BGR image (grey JPEGs: (height, width)) a record's baseline JPEG
    payload holds; JpegError naming what is wrong if it is not exactly that."""
    w, h, components, marker = jpeg_geometry(data)
    if marker != _SOF_BASELINE:
        raise JpegError(f"JPEG process FF {marker:02X} is not baseline (FF C0): "
                        "progressive, lossless and arithmetic-coded JPEGs are not accepted")
    if (w, h) != (width, height):
        raise JpegError(f"the JPEG is {w}x{h} but its record header says {width}x{height}")
    if components not in (1, 3):
        raise JpegError(f"the JPEG has {components} colour components (expected 3, or 1 grey)")
    if bytes(memoryview(data).cast("B")[-2:]) != _EOI:
        raise JpegError("JPEG cut short (no end-of-image marker FF D9)")
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise JpegError(f"OpenCV cannot decode the JPEG: {exc.msg.strip()}") from None
    want = (height, width, 3) if components == 3 else (height, width)
    if image is None or image.shape != want or image.dtype != np.uint8:
        got = "nothing" if image is None else f"{image.shape} {image.dtype}"
        raise JpegError(f"the JPEG decoded to {got}, not {want} uint8")
    return image
