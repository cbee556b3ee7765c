"""cv2.VideoCapture cameras as a `FrameSource`: a device index or V4L2 path, an `rtsp://` /
`http(s)://` URL, or a video file (replay).

A live camera is read by a background thread that keeps the newest frame (`LatestSlot`). A
file delivers every frame in order (read pulls the next one), or with `replay_realtime` is
paced at its frame rate by the same newest-frame-wins thread. Each frame is stamped on
arrival with the local monotonic clock and mapped to the autopilot clock in `read()`, in the
caller's thread (the clock estimator is never touched from the reader thread), minus the
configured latency; before the clock is known it is stamped on the local clock and flagged
FLAG_CLOCK_UNSYNCED.

`fourcc` asks a live camera for a pixel format, e.g. "MJPG": a USB 2 camera sends 640x480 at
30 Hz and more only as MJPEG, which OpenCV decodes to BGR (docs/CAMERA.md "Transport: MJPEG").
A camera that does not switch to it is an error naming what it delivers instead.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np

from companion.io.frame_protocol import Frame
from companion.io.frame_source import (
    FLAG_CLOCK_UNSYNCED,
    CameraOpenError,
    CameraSourceError,
    CorruptFrameError,
    EndOfStream,
    FrameSizeError,
    SourceBase,
    local_now_s,
)
from companion.io.latest_slot import LatestSlot

ToAutopilot = Callable[[float], "float | None"]


class CaptureSource(SourceBase):
    """A cv2.VideoCapture camera, stream or file, stamped on arrival and mapped to the
    autopilot clock in read()."""

    # A live camera that fails this many reads in a row is reported as unreadable.
    MAX_FAILED_READS = 25

    def __init__(
        self,
        target: int | str,
        *,
        is_file: bool,
        expected_size: tuple[int, int] | None = None,
        to_autopilot_s: ToAutopilot | None = None,
        latency_ms: float = 0.0,
        replay_realtime: bool = False,
        open_timeout_s: float = 5.0,
        fourcc: str | None = None,
    ) -> None:
        super().__init__(f"camera {target}", expected_size)
        if latency_ms < 0:
            raise ValueError(f"latency_ms must be >= 0, got {latency_ms}")
        if fourcc is not None:
            check_fourcc(fourcc)
        self.is_file = is_file
        self.to_autopilot_s = to_autopilot_s
        self.latency_s = latency_ms / 1000.0
        self._closed = False
        self._seq = 0
        self._cap = _open_capture(target, self.name, open_timeout_s)
        if fourcc is not None:
            _request_fourcc(self._cap, fourcc, self.name)
        self._threaded = not is_file or replay_realtime
        self._fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._lock = threading.Lock()
        self._slot = LatestSlot()
        self._thread: threading.Thread | None = None
        if self._threaded:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()

    def _grab(self) -> tuple[np.ndarray, float]:
        """One frame from the capture and its local arrival time; raises on failure."""
        with self._lock:
            ok, image = self._cap.read()
        now = local_now_s()
        if not ok or image is None:
            if self.is_file:
                raise EndOfStream(f"{self.name}: end of the video after {self._seq} frames")
            raise CameraSourceError(f"{self.name}: read failed")
        self._check_size(image)
        return image, now

    def _stamp(self, image: np.ndarray, arrival_s: float, seq: int) -> Frame:
        return Frame(seq, 0, image, 0, int(arrival_s * 1e6))

    def _run(self) -> None:
        failures = 0
        period = 1.0 / self._fps if (self.is_file and self._fps > 0) else 0.0
        next_t = time.monotonic()
        while not self._closed:
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            try:
                image, now = self._grab()
            except (EndOfStream, FrameSizeError, CorruptFrameError) as exc:
                self.errors += 1
                self.last_error = str(exc)
                self._slot.fail(exc)
                if isinstance(exc, EndOfStream):
                    return
                continue
            except CameraSourceError as exc:
                failures += 1
                if failures >= self.MAX_FAILED_READS:
                    self._slot.fail(
                        CameraOpenError(f"{exc}: {failures} reads in a row; camera unreadable")
                    )
                    return
                time.sleep(0.01)
                continue
            failures = 0
            self.received += 1
            self._slot.put(self._stamp(image, now, self._seq))
            self._seq += 1

    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._threaded:
            frame = self._slot.take(timeout_s, self.name, lambda: self._closed)
            self.dropped = self._slot.dropped
        else:
            if self._closed:
                raise CameraSourceError(f"{self.name}: source is closed")
            image, now = self._grab()
            self.received += 1
            frame = self._stamp(image, now, self._seq)
            self._seq += 1
        return self._to_autopilot(frame)

    def _to_autopilot(self, frame: Frame) -> Frame:
        """Exposure = arrival mapped to the autopilot clock, minus the configured latency."""
        arrival_s = frame.arrival_us / 1e6  # type: ignore[operator]
        mapped = self.to_autopilot_s(arrival_s) if self.to_autopilot_s is not None else arrival_s
        flags = frame.flags
        if mapped is None:
            mapped, flags = arrival_s, flags | FLAG_CLOCK_UNSYNCED
        exposure_us = max(int(round((mapped - self.latency_s) * 1e6)), 0)
        return replace(frame, exposure_us=exposure_us, flags=flags)

    def close(self) -> None:
        self._closed = True
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            self._cap.release()
        self._slot.fail(CameraSourceError(f"{self.name}: source is closed"))


def _open_capture(target: int | str, name: str, timeout_s: float) -> cv2.VideoCapture:
    ms = int(timeout_s * 1000)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
    try:
        if isinstance(target, int):
            cap = cv2.VideoCapture(target, cv2.CAP_ANY, params)
        elif "://" in target:
            cap = cv2.VideoCapture(target, cv2.CAP_FFMPEG, params)
        else:
            cap = cv2.VideoCapture(target, cv2.CAP_ANY, params)
    except cv2.error as exc:
        raise CameraOpenError(f"{name}: OpenCV cannot open it: {exc}") from None
    if not cap.isOpened():
        cap.release()
        raise CameraOpenError(f"{name}: cannot be opened (no such device, no permission, "
                              "unsupported format, or the stream does not answer)")
    return cap


def check_fourcc(fourcc: str) -> str:
    """`fourcc` if it is a four-character code (letters, digits, spaces), else ValueError."""
    if len(fourcc) != 4 or not all(c.isascii() and (c.isalnum() or c == " ") for c in fourcc):
        raise ValueError(f"fourcc must be 4 letters or digits, e.g. MJPG or YUYV, got {fourcc!r}")
    return fourcc


def fourcc_text(code: int) -> str:
    """The four characters of an OpenCV FOURCC code (CAP_PROP_FOURCC), "" for none."""
    text = int(code).to_bytes(4, "little").decode("ascii", "replace")
    return "" if code == 0 else text


def _request_fourcc(cap: cv2.VideoCapture, fourcc: str, name: str) -> None:
    """Ask the capture for `fourcc` frames; CameraOpenError (capture released) if it
    delivers another format."""
    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
    got = fourcc_text(int(cap.get(cv2.CAP_PROP_FOURCC)))
    if got != fourcc:
        cap.release()
        raise CameraOpenError(
            f"{name}: asked for {fourcc} frames but it delivers {got or 'an unknown format'} "
            "(`v4l2-ctl --list-formats-ext` lists what a camera offers)")
