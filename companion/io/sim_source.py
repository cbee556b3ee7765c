"""The stand-in's frame stream (`sim://HOST:PORT`, docs/FRAME_PROTOCOL.md) as a
`FrameSource`.

Frames carry their exposure time on the autopilot clock already. A background thread reads
the socket continuously, decodes JPEG records (a USB camera's MJPEG, `[frames] encoding`)
to the same BGR arrays raw records carry, and keeps only the newest frame (`LatestSlot`), so
a slow consumer drops stale frames instead of falling behind, and the event loop never
decodes; it reconnects if the stand-in restarts. A JPEG that does not decode is counted and
dropped (`stats()`: decode_errors, last_error), the stream goes on. In
lockstep the stream's tick records file every frame under the tick that published it
(`frame_at_tick`).
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from dataclasses import replace

from companion.io.frame_protocol import Frame, FrameDecoder
from companion.io.frame_source import (
    CameraOpenError,
    CameraSourceError,
    CorruptFrameError,
    SourceBase,
    local_now_s,
)
from companion.io.latest_slot import LatestSlot

HEADER_READ_BYTES = 4096  # a read outside a frame's pixels: headers, tick records, garbage
READ_TIMEOUT_S = 0.2  # the longest a read blocks: how soon the reader notices a close
_RECEIVE_TIMEOUT = struct.pack("ll", 0, int(READ_TIMEOUT_S * 1e6))  # struct timeval


class SimSource(SourceBase):
    """The stand-in's frame stream over TCP (sim://host:port), raw or JPEG records, paced by
    its tick records in lockstep."""

    tick_paced = True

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
        self._slot = LatestSlot()
        self._closed = False
        self._sock: socket.socket | None = None
        self._errors_seen = 0
        self.reconnects = 0
        # JPEG records over every connection: decoded, undecodable (dropped), decode time.
        self.decoded = 0
        self.decode_errors = 0
        self.decode_s = 0.0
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
                # Blocking reads bounded by the kernel's receive timeout (a read that waited
                # READ_TIMEOUT_S returns what it has, or raises BlockingIOError): no poll
                # before every read, and a frame's pixels arrive in one MSG_WAITALL read.
                sock.settimeout(None)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _RECEIVE_TIMEOUT)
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
            bad_in_a_row = 0
            garbage_mark = 0
            while not self._closed:
                # A frame's pixels go straight from the socket into its array, in one read
                # that waits for all of them: headers (and tick records) are read in small
                # gulps through `view`, so the pixels after them are not copied twice (0.9 MB
                # per 640x480 frame), and the reader wakes about once per record.
                space = decoder.payload_space()
                try:
                    n = (sock.recv_into(view[:HEADER_READ_BYTES]) if space is None
                         else sock.recv_into(space, 0, socket.MSG_WAITALL))
                except (BlockingIOError, InterruptedError, TimeoutError):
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
        decode_before = (decoder.decoded, decoder.decode_errors, decoder.decode_s)
        records = decoder.feed(data) if data is not None else decoder.payload_received(n)
        now = local_now_s()
        if decoder.errors > errors_before:
            self.errors += decoder.errors - errors_before
            self.last_error = decoder.last_error
        self._count_decoding(decoder, *decode_before)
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

    def _count_decoding(self, decoder: FrameDecoder, decoded: int, failed: int,
                        decode_s: float) -> None:
        """Add what the decoder's last call decoded (and failed to) to the source's counts."""
        self.decoded += decoder.decoded - decoded
        self.decode_s += decoder.decode_s - decode_s
        if decoder.decode_errors > failed:
            self.decode_errors += decoder.decode_errors - failed
            self.errors += decoder.decode_errors - failed
            self.last_error = f"{self.name}: {decoder.last_decode_error}"

    def stats(self) -> dict:
        """The shared counters, the reconnects and the JPEG decoding (count, failures, mean
        milliseconds per decoded frame)."""
        mean_ms = 1e3 * self.decode_s / self.decoded if self.decoded else 0.0
        return {**super().stats(), "reconnects": self.reconnects, "decoded": self.decoded,
                "decode_errors": self.decode_errors, "decode_mean_ms": round(mean_ms, 3)}

    def read(self, timeout_s: float = 1.0) -> Frame:
        frame = self._slot.take(timeout_s, self.name, lambda: self._closed)
        self.dropped = self._slot.dropped
        return frame

    @property
    def stream_time_us(self) -> int:
        """The newest tick record's time: every frame published up to it has arrived."""
        return self._slot.stream_time_us

    def frame_at_tick(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep: wait until the stand-in's tick record for `time_us` (or later) arrived,
        then return the newest frame published up to it not yet returned, or None if no new
        frame was due.

        Deterministic: a lockstep stand-in sends tick T's frames and its tick record before
        tick T's telemetry, so this returns the same frame however threads are scheduled.
        """
        frame = self._slot.wait_tick(time_us, timeout_s, self.name, lambda: self._closed)
        self.dropped = self._slot.dropped
        return frame

    def frame_at_tick_if_ready(self, time_us: int) -> tuple[bool, Frame | None]:
        """`frame_at_tick` without waiting: (True, its result) when the tick record for
        `time_us` is already in (the usual case in lockstep: the stand-in sends frames and
        tick record before the tick's telemetry), else (False, None) and nothing is taken."""
        if self._closed:
            return False, None
        ready, frame = self._slot.take_if_tick(time_us)
        if ready:
            self.dropped = self._slot.dropped
        return ready, frame

    def close(self) -> None:
        self._closed = True
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self._thread.join(timeout=2.0)
        self._slot.fail(CameraSourceError(f"{self.name}: source is closed"))
