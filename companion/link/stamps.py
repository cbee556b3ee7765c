"""Whether a message's time stamp fits the autopilot's clock, and when a reboot is believed
(pure: it is told the times).

The mapping is one-way, as in `companion.link.clock`: a message stamped `t_ap` that arrives
at local time `t` gives the sample `t_ap - t`, never above the true offset (latency only
lowers it); the reference is the largest accepted sample of the last `window_s`.

- A sample above the reference by more than `forward_tolerance_s` is a stamp from the
  future: rejected (it would move the clock mapping forward).
- A sample below it by more than `reboot_step_s` is a stamp from another clock: an old
  message, or a rebooted autopilot. It is rejected, and kept as evidence of a reboot. The
  reboot is believed only when `evidence` such stamps agree on one new clock (within
  `forward_tolerance_s`) and a HEARTBEAT arrived among them, all within `window_s`: one
  replayed or delayed message never passes for a reboot.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum

MAX_SAMPLES = 512  # accepted offsets kept at most (the newest), whatever their age


class Stamp(Enum):
    ACCEPT = "accept"
    FUTURE = "future"  # rejected: ahead of the autopilot's clock
    OTHER_CLOCK = "other-clock"  # rejected: behind it; evidence of a reboot
    REBOOT = "reboot"  # the evidence is complete: the autopilot rebooted, this is its clock


@dataclass
class _NewClock:
    offset_s: float
    first_s: float
    stamps: int = 1
    heartbeat: bool = False


class StampCheck:
    """The reference offset and the evidence of a reboot, for one autopilot."""

    def __init__(self, *, forward_tolerance_s: float = 0.5, reboot_step_s: float = 1.0,
                 evidence: int = 3, window_s: float = 3.0, reference_window_s: float = 10.0
                 ) -> None:
        self.forward_tolerance_s = forward_tolerance_s
        self.reboot_step_s = reboot_step_s
        self.evidence = evidence
        self.window_s = window_s
        self.reference_window_s = reference_window_s
        self._samples: deque[tuple[float, float]] = deque(maxlen=MAX_SAMPLES)  # (local, offset)
        # The samples' running maximum: (sample number, offset), offsets decreasing, so the
        # reference is its first entry still among the samples (no scan per message).
        self._maxima: deque[tuple[int, float]] = deque()
        self._appended = 0  # samples ever appended: the next one's number
        self._new: _NewClock | None = None

    def reference_s(self, local_s: float) -> float | None:
        """The largest accepted offset of the recent past (None before any)."""
        samples = self._samples
        while len(samples) > 1 and local_s - samples[0][0] > self.reference_window_s:
            samples.popleft()
        if not samples:
            return None
        maxima = self._maxima
        oldest = self._appended - len(samples)  # the number of the oldest sample kept
        while maxima[0][0] < oldest:
            maxima.popleft()
        return maxima[0][1]

    def _append(self, local_s: float, offset_s: float) -> None:
        self._samples.append((local_s, offset_s))
        maxima = self._maxima
        while maxima and maxima[-1][1] <= offset_s:
            maxima.pop()  # never the maximum again while this newer sample is kept
        maxima.append((self._appended, offset_s))
        self._appended += 1

    def stamped(self, autopilot_s: float, local_s: float) -> Stamp:
        """The verdict on a message stamped `autopilot_s` that arrived at `local_s`."""
        offset = autopilot_s - local_s
        ref = self.reference_s(local_s)
        if ref is None or -self.reboot_step_s <= offset - ref <= self.forward_tolerance_s:
            self._append(local_s, offset)
            self._expire(local_s)
            return Stamp.ACCEPT
        if offset > ref:
            return Stamp.FUTURE
        new = self._new
        if new is None or local_s - new.first_s > self.window_s or abs(
                offset - new.offset_s) > self.forward_tolerance_s:
            self._new = _NewClock(offset, local_s)
        else:
            new.stamps += 1
            new.offset_s = max(new.offset_s, offset)
        return self._reboot_if_proven(local_s, offset) or Stamp.OTHER_CLOCK

    def heartbeat(self, local_s: float) -> bool:
        """A HEARTBEAT from the autopilot arrived; True when it completes a reboot's evidence
        (the autopilot's clock is then the new one)."""
        new = self._new
        if new is None:
            return False
        if local_s - new.first_s > self.window_s:
            self._new = None
            return False
        new.heartbeat = True
        return self._reboot_if_proven(local_s, new.offset_s) is Stamp.REBOOT

    def _reboot_if_proven(self, local_s: float, offset_s: float) -> Stamp | None:
        new = self._new
        if new is None or not new.heartbeat or new.stamps < self.evidence:
            return None
        self._new = None
        self._clear()
        self._append(local_s, max(offset_s, new.offset_s))
        return Stamp.REBOOT

    def _expire(self, local_s: float) -> None:
        if self._new is not None and local_s - self._new.first_s > self.window_s:
            self._new = None

    def _clear(self) -> None:
        self._samples.clear()
        self._maxima.clear()

    def forget(self) -> None:
        """The link reopened or the autopilot restarted: no reference any more."""
        self._clear()
        self._new = None
