"""The newest frame (or error) a camera's reader thread hands to its consumer, filed by the
stand-in's tick records when the stream carries them (docs/FRAME_PROTOCOL.md "Lockstep")."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from companion.io.frame_protocol import Frame
from companion.io.frame_source import CameraSourceError, SourceTimeout


class LatestSlot:
    """The newest frame (or error) from a reader thread; older unread frames are dropped.

    Each frame is filed under the stream time (the last tick record) at which it arrived. A
    lockstep stand-in sends a tick's frames before that tick's record, so a frame filed
    under s was published at the first tick after s. A pipelined lockstep stand-in
    (docs/LOCKSTEP.md) may already have sent the next tick's frames while the companion is
    still at tick k: `take_if_tick`/`wait_tick` hand out only frames published up to k and
    keep the later ones. Without tick records (real-time sources) every frame is filed
    under -1, and the newest one wins.
    """

    MAX_PENDING = 4  # ticks' worth of frames kept; a pipelined peer is at most one behind

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: list[tuple[int, Frame]] = []  # (stream time at arrival, frame)
        self._error: CameraSourceError | None = None
        self.stream_time_us = -1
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
        """A tick record: every frame published up to `time_us` has arrived."""
        with self._cond:
            self.stream_time_us = max(self.stream_time_us, int(time_us))
            self._cond.notify_all()

    def wait_tick(self, time_us: int, timeout_s: float, name: str,
                  closed: Callable[[], bool]) -> Frame | None:
        """Until the tick record for `time_us` (or later) is in; then the frames published up
        to it."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.stream_time_us < time_us:
                self._raise_if_over(deadline, name, closed, lambda: (
                    f"no tick record for t = {time_us} us within {timeout_s:.2f} s (stream "
                    f"time {self.stream_time_us} us): is the stand-in in lockstep?"))
            return self._take_up_to(time_us)

    def take_if_tick(self, time_us: int) -> tuple[bool, Frame | None]:
        """Non-blocking `wait_tick`: (True, frame or None) if the tick record for `time_us`
        has arrived already, else (False, None) and nothing is taken."""
        with self._cond:
            if self._error is not None or self.stream_time_us < 0:
                return False, None  # the blocking path raises the error / waits
            if self.stream_time_us < time_us:
                return False, None
            return True, self._take_up_to(time_us)

    def take(self, timeout_s: float, name: str, closed: Callable[[], bool]) -> Frame:
        """The newest frame not yet taken, waiting up to `timeout_s` for one."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._pending:
                self._raise_if_over(deadline, name, closed, lambda: (
                    f"no new frame within {timeout_s:.2f} s"))
            frame = self._take_newest()
            assert frame is not None
            return frame

    def _raise_if_over(self, deadline: float, name: str, closed: Callable[[], bool],
                       why: Callable[[], str]) -> None:
        """One wait for a change: raises the reader's error, a closed source, or the
        timeout (`why`); call with the lock held."""
        if self._error is not None:
            raise self._error
        if closed():
            raise CameraSourceError(f"{name}: source is closed")
        left = deadline - time.monotonic()
        if left <= 0:
            raise SourceTimeout(f"{name}: {why()}")
        self._cond.wait(left)

    def new_stream(self) -> None:
        """A new connection (the stand-in restarted): its clock starts afresh."""
        with self._cond:
            self.stream_time_us = -1

    def fail(self, error: CameraSourceError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()
