"""How long the autopilot has gone without a setpoint from us: the time between setpoints
actually sent (not only how long a step took), its worst, and how often it passed the
warning threshold (docs/SAFETY.md, "The watchdog"). PX4 leaves OFFBOARD after COM_OF_LOSS_T
without one, ArduPilot GUIDED_NOGPS holds the last one for a while: a gap is reported long
before either.

Times are on one clock per run: the wall clock in real time, the step clock (simulated time)
in lockstep, where wall-time pauses of the simulation are no gap."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SetpointGapWatchdog:
    warn_gap_s: float
    last_sent_s: float | None = None
    last_gap_s: float = 0.0
    worst_gap_s: float = 0.0
    gaps_over: int = 0  # gaps longer than warn_gap_s

    def sent(self, now_s: float) -> float | None:
        """A setpoint went out at `now_s`; the gap before it when that was over the threshold."""
        last, self.last_sent_s = self.last_sent_s, now_s
        if last is None:
            return None
        gap = max(0.0, now_s - last)
        self.last_gap_s = gap
        self.worst_gap_s = max(self.worst_gap_s, gap)
        if gap > self.warn_gap_s:
            self.gaps_over += 1
            return gap
        return None

    def pause(self) -> None:
        """Silent on purpose (no autopilot, ArduPilot outside GUIDED_NOGPS): no gap runs."""
        self.last_sent_s = None

    def age_s(self, now_s: float) -> float | None:
        """Since the last setpoint sent (None: none since the stream last paused)."""
        return None if self.last_sent_s is None else max(0.0, now_s - self.last_sent_s)

    def describe(self, gap_s: float) -> str:
        return (f"setpoint stream gap {gap_s * 1000:.0f} ms (over {self.warn_gap_s * 1000:.0f} "
                f"ms), {self.gaps_over} so far")
