"""The companion's camera sources behind one interface: `open_source(...)` -> `FrameSource`.

Sources, by the string (or int) naming them:

- `sim://HOST:PORT`: the stand-in's raw-frame stream (companion.io.frame_protocol). Frames
  carry their exposure time on the autopilot clock already. A background thread reads the
  socket continuously and keeps only the newest frame, so a slow consumer drops stale frames
  instead of falling behind; it reconnects if the stand-in restarts.
- a device index (`0`, `"0"`) or a V4L2 path (`/dev/video0`), an `rtsp://` / `http(s)://` URL:
  `cv2.VideoCapture`, read by a background thread that keeps the newest frame.
- a video file (`flight.mp4`, `file:///...`): replay. By default every frame is delivered in
  order (read pulls the next one); `replay_realtime=True` paces it at the file's frame rate
  with the same newest-frame-wins thread as a live camera.

Time stamps: a cv2 source stamps each frame on arrival with the local monotonic clock
(`time.monotonic()`), maps it to the autopilot clock with the supplied `to_autopilot_s`
(e.g. `AutopilotClock.to_autopilot_s`, the TIMESYNC estimate) and subtracts the configured
latency. Mapping happens in `read()`, in the caller's thread, so the clock estimator is never
touched from the reader thread. Before the clock is known the frame is stamped on the local
clock and flagged FLAG_CLOCK_UNSYNCED.

Errors are `CameraSourceError` subclasses with messages that name the source: an unreadable
camera (CameraOpenError), a frame of the wrong size (FrameSizeError), a corrupt stream
(CorruptFrameError), the end of a replay (EndOfStream), no frame in time (SourceTimeout).
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import select
import socket
import sys
import termios
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from urllib.parse import urlparse

import cv2
import numpy as np

from companion.io.frame_protocol import Frame, FrameDecoder

# Set by the companion (never on the wire) on frames whose time is on the local clock only.
FLAG_CLOCK_UNSYNCED = 0x8000

ToAutopilot = Callable[[float], "float | None"]


class CameraSourceError(RuntimeError):
    """A camera source failed; the message names the source and says what went wrong."""


class CameraOpenError(CameraSourceError):
    """The camera, stream or file cannot be opened."""


class FrameSizeError(CameraSourceError):
    """The source delivers frames of another size than configured/calibrated."""


class CorruptFrameError(CameraSourceError):
    """The source delivered a frame (or stream bytes) that cannot be a valid image."""


class EndOfStream(CameraSourceError):
    """A replayed file has no more frames."""


class SourceTimeout(CameraSourceError):
    """No new frame arrived within the timeout."""


def _bytes_to_read(sock: socket.socket) -> int:
    """Bytes waiting in a socket's receive queue (FIONREAD); 0 if the platform cannot tell."""
    try:
        buf = fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0")
        return int.from_bytes(buf, "little", signed=True)
    except (OSError, ValueError):
        return 0


def local_now_s() -> float:
    """The local clock every source stamps arrivals with (and AutopilotClock maps from)."""
    return time.monotonic()


class FrameSource(ABC):
    """One camera: `read()` returns the next frame newer than the last one returned."""

    def __init__(self, name: str, expected_size: tuple[int, int] | None) -> None:
        self.name = name
        self.expected_size = expected_size
        self.received = 0
        self.dropped = 0  # frames overwritten before anyone read them
        self.errors = 0
        self.last_error: str | None = None

    @abstractmethod
    def read(self, timeout_s: float = 1.0) -> Frame:
        """Block up to timeout_s for a frame newer than the last returned one."""

    async def read_async(self, timeout_s: float = 1.0) -> Frame:
        """`read()` for asyncio code: the wait runs in a worker thread."""
        return await asyncio.get_running_loop().run_in_executor(None, self.read, timeout_s)

    @abstractmethod
    def close(self) -> None: ...

    def stats(self) -> dict:
        return {
            "source": self.name, "received": self.received, "dropped": self.dropped,
            "errors": self.errors, "last_error": self.last_error,
        }

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_size(self, image: np.ndarray) -> None:
        if image is None or not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise CorruptFrameError(f"{self.name}: the camera returned something that is not an image")
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise CorruptFrameError(f"{self.name}: frame has an unusable shape {image.shape}")
        if self.expected_size is not None:
            w, h = self.expected_size
            if (image.shape[1], image.shape[0]) != (w, h):
                raise FrameSizeError(
                    f"{self.name}: frames are {image.shape[1]}x{image.shape[0]} but the camera "
                    f"is configured as {w}x{h} (check camera.width_px/height_px or the calibration)"
                )


class _LatestSlot:
    """The newest frame (or error) from a reader thread; older unread frames are dropped.

    Each frame is filed under the stream time (the last tick record) at which it arrived. A
    lockstep stand-in sends a tick's frames before that tick's record, so a frame filed
    under s was published at the first tick after s. A pipelined lockstep stand-in
    (docs/LOCKSTEP.md) may already have sent the next tick's frames while the companion is
    still at tick k: `take_if_tick`/`wait_tick` hand out only frames published up to k and
    keep the later ones. Without tick records (real-time sources) every frame is filed
    under -1, and the newest one wins, as before.
    """

    MAX_PENDING = 4  # ticks' worth of frames kept; a pipelined peer is at most one behind

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: list[tuple[int, Frame]] = []  # (stream time at arrival, frame)
        self._error: CameraSourceError | None = None
        self.stream_time_us = -1
        self.newest_seq = -1
        self.dropped = 0

    def put(self, frame: Frame) -> None:
        with self._cond:
            stamp = self.stream_time_us
            if self._pending and self._pending[-1][0] == stamp:
                self._pending[-1] = (stamp, frame)  # same tick: the newer frame wins
                self.dropped += 1
            else:
                self._pending.append((stamp, frame))
                if len(self._pending) > self.MAX_PENDING:
                    del self._pending[0]
                    self.dropped += 1
            self.newest_seq = max(self.newest_seq, frame.seq)
            self._error = None
            self._cond.notify_all()

    def _take_newest(self) -> Frame | None:
        """The newest frame (dropping older unread ones); call with the lock held."""
        if not self._pending:
            return None
        self.dropped += len(self._pending) - 1
        frame = self._pending[-1][1]
        self._pending.clear()
        return frame

    def _take_up_to(self, time_us: int) -> Frame | None:
        """The newest frame published up to the tick at `time_us`; later ones stay."""
        due = [entry for entry in self._pending if entry[0] < time_us]
        if not due:
            return None
        self.dropped += len(due) - 1
        del self._pending[:len(due)]
        return due[-1][1]

    def advance(self, time_us: int) -> None:
        with self._cond:
            self.stream_time_us = max(self.stream_time_us, int(time_us))
            self._cond.notify_all()

    def wait_tick(self, time_us: int, timeout_s: float, name: str, closed,
                  take: bool = True) -> Frame | None:
        """Until the tick record for `time_us` (or later) is in; then the frames published up
        to it (`take` False: leave them)."""
        return self._wait_until(lambda: self.stream_time_us >= time_us, timeout_s, name, closed,
                                lambda: f"no tick record for t = {time_us} us within "
                                f"{timeout_s:.2f} s (stream time {self.stream_time_us} us): "
                                "is the stand-in in lockstep?",
                                take=(lambda: self._take_up_to(time_us)) if take
                                else (lambda: None))

    def take_if_tick(self, time_us: int) -> tuple[bool, Frame | None]:
        """Non-blocking `wait_tick`: (True, frame or None) if the tick record for `time_us`
        has arrived already, else (False, None) and nothing is taken."""
        with self._cond:
            if self._error is not None or self.stream_time_us < 0:
                return False, None  # the blocking path raises the error / drains
            if self.stream_time_us < time_us:
                return False, None
            return True, self._take_up_to(time_us)

    def wait_seq(self, seq: int, timeout_s: float, name: str, closed) -> Frame | None:
        return self._wait_until(lambda: self.newest_seq >= seq, timeout_s, name, closed,
                                lambda: f"frame {seq} did not arrive within {timeout_s:.2f} s "
                                f"(newest received: {self.newest_seq})")

    def _wait_until(self, ready, timeout_s, name, closed, why, take=None) -> Frame | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not ready():
                if self._error is not None:
                    raise self._error
                if closed():
                    raise CameraSourceError(f"{name}: source is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SourceTimeout(f"{name}: {why()}")
                self._cond.wait(left)
            return take() if take is not None else self._take_newest()

    def new_stream(self) -> None:
        """A new connection (the stand-in restarted): its clock and numbering start afresh."""
        with self._cond:
            self.stream_time_us = -1
            self.newest_seq = -1

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def wait_event(self, timeout_s: float) -> None:
        with self._cond:
            self._cond.wait(timeout_s)

    def take_nowait(self) -> Frame | None:
        with self._cond:
            return self._take_newest()

    def fail(self, error: CameraSourceError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def take(self, timeout_s: float, name: str, closed: Callable[[], bool]) -> Frame:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._pending:
                if self._error is not None:
                    raise self._error
                if closed():
                    raise CameraSourceError(f"{name}: source is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SourceTimeout(f"{name}: no new frame within {timeout_s:.2f} s")
                self._cond.wait(left)
            return self._take_newest()


# ---------------------------------------------------------------------------------- sim://


# How long a lockstep read waits for the stream's first tick record before it takes the
# stream for one without records (an older stand-in) and drains it instead.
FIRST_TICK_RECORD_WAIT_S = 1.0
HEADER_READ_BYTES = 4096  # a read outside a frame's pixels: headers, tick records, garbage


class SimSource(FrameSource):
    """The stand-in's raw-frame stream over TCP (sim://host:port)."""

    # After this many corrupt headers (or this much garbage) without a good frame in between,
    # the connection is dropped and re-opened: a fresh stream starts on a frame boundary. A
    # connection that starts with 64 KiB of garbage is not a frame stream at all.
    MAX_ERRORS_BEFORE_RECONNECT = 8
    MAX_GARBAGE_BYTES = 4 << 20
    NOT_A_STREAM_BYTES = 64 << 10

    def __init__(
        self,
        host: str,
        port: int,
        *,
        expected_size: tuple[int, int] | None = None,
        connect_timeout_s: float = 5.0,
    ) -> None:
        super().__init__(f"sim://{host}:{port}", expected_size)
        self.host, self.port = host, port
        self._slot = _LatestSlot()
        self._without_tick_records = False  # learnt once: the stream carries no tick records
        self._closed = False
        self._sock: socket.socket | None = None
        self._io_lock = threading.Lock()
        self._decoder: FrameDecoder | None = None
        self._errors_seen = 0
        self.reconnects = 0
        self._sock = self._connect(connect_timeout_s)
        self._thread = threading.Thread(target=self._run, name=f"camera {self.name}", daemon=True)
        self._thread.start()

    def _connect(self, timeout_s: float) -> socket.socket:
        deadline = time.monotonic() + timeout_s
        last: OSError | None = None
        while not self._closed:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=1.0)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
                sock.settimeout(0.2)
                return sock
            except OSError as exc:
                last = exc
            if time.monotonic() >= deadline:
                break
            time.sleep(0.1)
        reason = last.strerror if last is not None and last.strerror else str(last)
        raise CameraOpenError(
            f"{self.name}: cannot connect to the stand-in's camera stream ({reason}); "
            "is `ibvs sim` running, and is this its camera port?"
        )

    def _run(self) -> None:
        buf = bytearray(1 << 20)
        view = memoryview(buf)
        while not self._closed:
            sock = self._sock
            if sock is None:
                try:
                    self._sock = sock = self._connect(1.0)
                    self.reconnects += 1
                except CameraOpenError:
                    continue
            decoder = FrameDecoder(max_size=self.expected_size)
            self._slot.new_stream()
            with self._io_lock:
                self._decoder = decoder
            bad_in_a_row = 0
            garbage_mark = 0
            while not self._closed:
                try:
                    readable, _, _ = select.select([sock], [], [], 0.2)
                except (OSError, ValueError):
                    break
                if not readable:
                    continue
                # Receive and decode under the I/O lock, so wait_drained() sees either bytes
                # still in the socket or frames already in the slot, never neither.
                with self._io_lock:
                    # A frame's pixels go straight from the socket into its array: headers
                    # (and tick records) are read in small gulps through `view`, so the
                    # pixels after them are not copied twice (0.9 MB per 640x480 frame).
                    space = decoder.payload_space()
                    try:
                        n = sock.recv_into(view[:HEADER_READ_BYTES] if space is None else space)
                    except (BlockingIOError, TimeoutError):
                        continue
                    except OSError:
                        n = 0
                    if n == 0:
                        break  # the stand-in went away; reconnect
                    if self._consume(decoder, view[:n] if space is None else None, n):
                        bad_in_a_row = 0
                        garbage_mark = decoder.skipped_bytes
                    else:
                        bad_in_a_row += decoder.errors - self._errors_seen
                    self._errors_seen = decoder.errors
                self._slot.notify()
                never_good = decoder.frames == 0 and (
                    decoder.skipped_bytes >= self.NOT_A_STREAM_BYTES
                    or decoder.errors >= self.MAX_ERRORS_BEFORE_RECONNECT
                )
                if (
                    never_good
                    or bad_in_a_row >= self.MAX_ERRORS_BEFORE_RECONNECT
                    or decoder.skipped_bytes - garbage_mark > self.MAX_GARBAGE_BYTES
                ):
                    what = "not a frame stream" if never_good else "corrupt frame stream"
                    self._slot.fail(
                        CorruptFrameError(f"{self.name}: {what} ({self.last_error}); reconnecting")
                    )
                    break
            with self._io_lock:
                self._decoder = None
                self._errors_seen = 0
            with contextlib.suppress(OSError):
                sock.close()
            self._sock = None
            if not self._closed:
                time.sleep(0.1)

    def _consume(self, decoder: FrameDecoder, data: memoryview | None, n: int = 0) -> bool:
        """Decode received bytes into the slot (`data` None: `n` bytes were received into
        the decoder's payload space). True if a good record came out."""
        errors_before = decoder.errors
        records = decoder.feed(data) if data is not None else decoder.payload_received(n)
        now = local_now_s()
        if decoder.errors > errors_before:
            self.errors += decoder.errors - errors_before
            self.last_error = decoder.last_error
        for record in records:
            if record.is_tick:
                self._slot.advance(record.exposure_us)
                continue
            frame = replace(record, arrival_us=int(now * 1e6))
            try:
                self._check_size(frame.image)
            except CameraSourceError as exc:
                self.errors += 1
                self.last_error = str(exc)
                self._slot.fail(exc)
                continue
            self.received += 1
            self._slot.put(frame)
        return bool(records)

    def _drained(self) -> bool:
        """Every byte the kernel holds for us is decoded and no record is half-received."""
        with self._io_lock:
            sock, decoder = self._sock, self._decoder
            if sock is None or decoder is None:
                return False
            return _bytes_to_read(sock) == 0 and decoder.buffered == 0

    def read(self, timeout_s: float = 1.0) -> Frame:
        frame = self._slot.take(timeout_s, self.name, lambda: self._closed)
        self.dropped = self._slot.dropped
        return frame

    def wait_drained(self, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep without markers: wait until everything already sent to us is decoded,
        then return the newest frame not yet returned, or None.

        Deterministic when the stand-in called FrameServer.flush() (which waits until our
        TCP has acknowledged every byte, i.e. it is in our receive queue) before telling us
        the tick: then "drained" means "holds every frame published up to that tick".
        """
        deadline = time.monotonic() + timeout_s
        while not self._drained():
            if self._closed:
                raise CameraSourceError(f"{self.name}: source is closed")
            if time.monotonic() >= deadline:
                raise SourceTimeout(f"{self.name}: frame stream not drained within {timeout_s} s")
            self._slot.wait_event(0.001)
        frame = self._slot.take_nowait()
        self.dropped = self._slot.dropped
        return frame

    @property
    def stream_time_us(self) -> int:
        """The newest tick record's time: every frame published up to it has arrived."""
        return self._slot.stream_time_us

    def wait_stream_time(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep: wait until the stand-in's tick record for `time_us` (or later) arrived,
        then return the newest frame not yet returned, or None if no new frame was due.

        Deterministic: a lockstep stand-in sends tick T's frames and its tick record before
        tick T's telemetry, so this returns the same frame however threads are scheduled.
        Before the stream's first tick record it waits up to FIRST_TICK_RECORD_WAIT_S for
        one (a lockstep stand-in no longer waits until we hold a tick's bytes before it
        announces the tick); a stream that carries none is then drained, `wait_drained()`
        (deterministic behind a stand-in that flush()es before announcing the tick).
        """
        if self._slot.stream_time_us < 0 and not self._without_tick_records:
            # A lockstep stand-in sends a record every tick, but no longer waits until we
            # hold it before it announces the tick: give the first one a moment to arrive.
            with contextlib.suppress(SourceTimeout):
                self._slot.wait_tick(0, min(timeout_s, FIRST_TICK_RECORD_WAIT_S), self.name,
                                     lambda: self._closed, take=False)
            if self._slot.stream_time_us < 0:
                self._without_tick_records = True  # an older stand-in: drain instead
        if self._slot.stream_time_us < 0:
            return self.wait_drained(timeout_s)
        frame = self._slot.wait_tick(time_us, timeout_s, self.name, lambda: self._closed)
        self.dropped = self._slot.dropped
        return frame

    def stream_time_ready(self, time_us: int) -> tuple[bool, Frame | None]:
        """`wait_stream_time` without waiting: (True, its result) when the tick record for
        `time_us` is already in (the usual case in lockstep: the stand-in sends frames and
        tick record before the tick's telemetry), else (False, None) and nothing is taken."""
        if self._closed:
            return False, None
        ready, frame = self._slot.take_if_tick(time_us)
        if ready:
            self.dropped = self._slot.dropped
        return ready, frame

    def wait_for_seq(self, seq: int, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep (docs/LOCKSTEP.md): the stand-in's TICK marker names the last frame it
        published; wait until that frame (or a newer one) has arrived, then return the newest
        frame not yet returned, or None if it was returned already. seq < 0: no frame yet.
        """
        if seq < 0:
            return None
        frame = self._slot.wait_seq(seq, timeout_s, self.name, lambda: self._closed)
        self.dropped = self._slot.dropped
        return frame

    async def wait_for_seq_async(self, seq: int, timeout_s: float = 5.0) -> Frame | None:
        return await asyncio.get_running_loop().run_in_executor(
            None, self.wait_for_seq, seq, timeout_s
        )

    async def wait_stream_time_async(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        return await asyncio.get_running_loop().run_in_executor(
            None, self.wait_stream_time, time_us, timeout_s
        )

    def close(self) -> None:
        self._closed = True
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self._thread.join(timeout=2.0)
        self._slot.fail(CameraSourceError(f"{self.name}: source is closed"))


# ----------------------------------------------------------------------- cv2.VideoCapture


class CaptureSource(FrameSource):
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
    ) -> None:
        super().__init__(f"camera {target}", expected_size)
        if latency_ms < 0:
            raise ValueError(f"latency_ms must be >= 0, got {latency_ms}")
        self.is_file = is_file
        self.to_autopilot_s = to_autopilot_s
        self.latency_s = latency_ms / 1000.0
        self._closed = False
        self._seq = 0
        self._cap = _open_capture(target, self.name, open_timeout_s)
        self._threaded = not is_file or replay_realtime
        self._fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._lock = threading.Lock()
        self._slot = _LatestSlot()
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


# ------------------------------------------------------------------------------ open_source


def open_source(
    source: int | str,
    *,
    expected_size: tuple[int, int] | None = None,
    to_autopilot_s: ToAutopilot | None = None,
    latency_ms: float = 0.0,
    connect_timeout_s: float = 5.0,
    replay_realtime: bool = False,
) -> FrameSource:
    """Open a camera by name: sim://host:port, a device index, /dev/videoN, a URL or a file.

    expected_size: (width, height) the config/calibration expects; other sizes are errors.
    to_autopilot_s: local monotonic seconds -> autopilot seconds (None result: not synced
        yet); cv2 sources only (sim:// frames are stamped by the stand-in).
    latency_ms: exposure-to-arrival latency of a cv2 camera, subtracted from its stamps.
    """
    if isinstance(source, bool) or not isinstance(source, (int, str)):
        raise CameraOpenError(f"camera source must be a URL, path or device index, got {source!r}")
    if isinstance(source, int) or source.strip().isdigit():
        index = int(source)
        if index < 0:
            raise CameraOpenError(f"camera index must be >= 0, got {index}")
        device = f"/dev/video{index}"
        if sys.platform.startswith("linux") and not os.path.exists(device):
            raise CameraOpenError(
                f"camera {index}: no such device ({device} does not exist; is it plugged in?)"
            )
        return CaptureSource(
            index, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s,
        )
    text = source.strip()
    if not text:
        raise CameraOpenError("camera source is empty")
    parsed = urlparse(text)
    if parsed.scheme == "sim":
        if not parsed.hostname or parsed.port is None:
            raise CameraOpenError(f"{text}: a sim source needs a host and a port, e.g. sim://127.0.0.1:5610")
        return SimSource(parsed.hostname, parsed.port, expected_size=expected_size,
                         connect_timeout_s=connect_timeout_s)
    if parsed.scheme in ("rtsp", "rtsps", "http", "https", "rtmp", "udp", "tcp"):
        return CaptureSource(
            text, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s,
        )
    path = parsed.path if parsed.scheme == "file" else text
    if parsed.scheme not in ("", "file"):
        raise CameraOpenError(f"{text}: unknown camera source scheme {parsed.scheme!r}")
    if path.startswith("/dev/"):
        if not os.path.exists(path):
            raise CameraOpenError(f"camera {path}: no such device (is the camera plugged in?)")
        if not os.access(path, os.R_OK):
            raise CameraOpenError(f"camera {path}: permission denied (add the user to 'video')")
        return CaptureSource(
            path, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s,
        )
    file = Path(path)
    if not file.is_file():
        raise CameraOpenError(f"camera {path}: no such video file")
    if not os.access(file, os.R_OK):
        raise CameraOpenError(f"camera {path}: not readable (permission denied)")
    return CaptureSource(
        str(file), is_file=True, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
        latency_ms=latency_ms, replay_realtime=replay_realtime, open_timeout_s=connect_timeout_s,
    )
