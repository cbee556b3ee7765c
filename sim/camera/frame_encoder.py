"""The frame server's JPEG encoder: one thread that turns each published frame into its JPEG
record (header + one baseline JPEG, docs/FRAME_PROTOCOL.md), once for all clients, off the
stand-in's simulation loop.

A 640x480 frame costs ~1 ms to encode, and OpenCV releases the GIL meanwhile, so the
simulation steps on while the frame is encoded. The record is a pure function of the frame and
the quality (libjpeg's integer DCT), so a lockstep run sends the same bytes every time; the
server sends a client's frame, and the tick records after it, only once it is encoded, so
the stream's order (and the companion's lockstep filing) is the same as for raw frames.
A frame every client has superseded before its turn is skipped, not encoded.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from companion.io.frame_protocol import PIXEL_JPEG, jpeg_payload_limit, pack_header

ENCODINGS = ("raw", "mjpeg")


def encode_jpeg(image: np.ndarray, quality: int) -> bytes | None:
    """A BGR (H, W, 3) or grey (H, W) uint8 image as one baseline JPEG at `quality` (1-100),
    as a camera's MJPEG encoder makes it; None if OpenCV cannot encode it.

    Deterministic: the same pixels and quality give the same bytes (libjpeg's integer DCT).
    """
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be 1..100, got {quality}")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else None


@dataclass(eq=False)
class EncodeJob:
    """One published frame waiting for its record; `parts` (header, payload) once encoded.
    raw_header: its header as a raw frame (checked by `publish()`), should it be sent raw."""

    seq: int
    exposure_us: int
    image: np.ndarray = field(repr=False)
    flags: int
    raw_header: bytes = field(repr=False)
    parts: list[memoryview] | None = None


def jpeg_record(job: EncodeJob, quality: int) -> tuple[list[memoryview], bool]:
    """The frame's record as (header, payload) and whether it is a JPEG: a frame whose JPEG
    would exceed the protocol's limit for its size (noise at a quality near 100) is sent raw,
    which every reader accepts too."""
    image = job.image
    height, width = image.shape[:2]
    jpeg = encode_jpeg(image, quality)
    if jpeg is not None and len(jpeg) <= jpeg_payload_limit(width, height):
        header = pack_header(job.seq, job.exposure_us, width, height, PIXEL_JPEG, job.flags,
                             len(jpeg))
        return [memoryview(header), memoryview(jpeg)], True
    return [memoryview(job.raw_header), memoryview(image).cast("B")], False


class FrameEncoder:
    """Encodes submitted frames in order on its own thread.

    wanted(job): whether any client still waits for it (else it is skipped); done(job):
    called, on the encoder's thread, once `job.parts` is set.
    """

    def __init__(self, quality: int, *, wanted: Callable[[EncodeJob], bool],
                 done: Callable[[EncodeJob], None]) -> None:
        self.quality = int(quality)
        self._wanted, self._done = wanted, done
        self._jobs: queue.SimpleQueue[EncodeJob | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.encoded = 0
        self.skipped = 0
        self.sent_raw = 0
        self.encode_s = 0.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="frame-encoder", daemon=True)
        self._thread.start()

    def submit(self, job: EncodeJob) -> None:
        self._jobs.put(job)

    def close(self) -> None:
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join(timeout=2.0)
            self._thread = None

    def stats(self) -> dict:
        mean_ms = 1e3 * self.encode_s / self.encoded if self.encoded else 0.0
        return {"jpeg_quality": self.quality, "encoded": self.encoded,
                "encode_skipped": self.skipped, "sent_raw": self.sent_raw,
                "encode_mean_ms": round(mean_ms, 3)}

    def encode_now(self, job: EncodeJob) -> list[memoryview]:
        """Encode `job` on the caller's thread (the encoder thread, or a lockstep stand-in's
        publish(): the frame's record is then ready when it is published, so what a client
        receives by a tick never depends on how the threads were scheduled); its parts."""
        t0 = time.perf_counter()
        parts, is_jpeg = jpeg_record(job, self.quality)
        self.encode_s += time.perf_counter() - t0
        self.encoded += 1
        self.sent_raw += not is_jpeg
        job.parts = parts
        return parts

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if not self._wanted(job):
                self.skipped += 1
                continue
            self.encode_now(job)
            self._done(job)
