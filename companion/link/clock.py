"""Estimate of the autopilot's clock (time since its boot) from the local monotonic clock.

The model is `autopilot_s = local_s + offset_s`. Two kinds of evidence:

- TIMESYNC round trips (best): we send ts1 = our time; the autopilot answers tc1 = its time.
  With round-trip time rtt, the autopilot stamped tc1 at about local (ts1 + rtt/2), so
  offset = tc1 - (ts1 + now)/2 with an error bounded by rtt/2. Keep the sample with the
  smallest rtt among recent ones (it has the least queueing in it).
- One-way time stamps (SYSTEM_TIME, ATTITUDE.time_boot_ms): a message stamped `t_ap` arrives
  after some latency >= 0, so `t_ap - local_arrival <= offset`. The largest such value among
  recent samples is the tightest lower bound, hence the estimate.

Samples older than `window_s` are dropped so a slowly drifting clock is followed. Pure: it is
told the times, it reads no clock itself.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockEstimate:
    offset_s: float  # autopilot_s - local_s
    uncertainty_s: float  # half the best round trip (TIMESYNC) or the one-way spread
    source: str  # "timesync" or "one-way"
    samples: int


class AutopilotClock:
    """Offset between the local monotonic clock and the autopilot's time since boot."""

    def __init__(self, window_s: float = 10.0, max_samples: int = 200) -> None:
        self.window_s = window_s
        self._sync: deque[tuple[float, float, float]] = deque(maxlen=max_samples)
        self._oneway: deque[tuple[float, float]] = deque(maxlen=max_samples)
        # The estimate depends on the samples alone: kept until they change (the service
        # asks for it several times per message, the samples change once per stamp).
        self._estimate: ClockEstimate | None = None

    def add_timesync(self, local_sent_s: float, autopilot_s: float, local_recv_s: float) -> None:
        """One TIMESYNC round trip: our send time, the autopilot's reply time, our receive time."""
        rtt = local_recv_s - local_sent_s
        if rtt < 0 or rtt > 5.0:
            return  # not a reply to a recent request of ours
        offset = autopilot_s - 0.5 * (local_sent_s + local_recv_s)
        self._sync.append((local_recv_s, offset, rtt))
        self._trim(local_recv_s)
        self._estimate = None

    def add_one_way(self, autopilot_s: float, local_recv_s: float) -> None:
        """A message stamped `autopilot_s` (its time since boot) that arrived at `local_recv_s`."""
        self._oneway.append((local_recv_s, autopilot_s - local_recv_s))
        self._trim(local_recv_s)
        self._estimate = None

    def _trim(self, now_s: float) -> None:
        for dq in (self._sync, self._oneway):
            while len(dq) > 1 and now_s - dq[0][0] > self.window_s:
                dq.popleft()

    def estimate(self) -> ClockEstimate | None:
        """The current estimate, or None before any evidence."""
        if self._estimate is None:
            self._estimate = self._estimate_now()
        return self._estimate

    def _estimate_now(self) -> ClockEstimate | None:
        if self._sync:
            _, offset, rtt = min(self._sync, key=lambda s: s[2])
            return ClockEstimate(offset, 0.5 * rtt, "timesync", len(self._sync))
        if self._oneway:
            offsets = [o for _, o in self._oneway]
            best = max(offsets)
            return ClockEstimate(best, best - min(offsets), "one-way", len(offsets))
        return None

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted: its time went backwards)."""
        self._sync.clear()
        self._oneway.clear()
        self._estimate = None

    def to_autopilot_s(self, local_s: float) -> float | None:
        est = self.estimate()
        return None if est is None else local_s + est.offset_s

    def to_local_s(self, autopilot_s: float) -> float | None:
        est = self.estimate()
        return None if est is None else autopilot_s - est.offset_s
