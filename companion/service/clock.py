"""One clock for the service's periodic work: the autopilot's time since boot, in seconds.

Everything the dynamics depend on (W differencing, dhat/rhohat integration, attitude
interpolation) and every timeout and failsafe timer runs on this clock (docs/CONVENTIONS.md §4).

- `RealTimeClock` (hardware, a real-time stand-in): the autopilot's clock is estimated from
  the time stamps it sends (`companion.link.clock.AutopilotClock`), and periods elapse in
  wall time. Before any stamp arrives the local monotonic clock stands in (offset 0).
- `LockstepClock` (a lockstep stand-in, docs/LOCKSTEP.md): time is the last tick marker's
  `time_boot_ms`; it advances only when the stand-in says so, so results do not depend on
  the host's load, and `wait_period` returns once per tick.

Both offer `now()`, `observe(autopilot_s)` (a received stamp) and `wait_period(period_s)`
(sleep to the next step, return its time). The pacer that owns one
(`companion.service.pacing`) decides what else a step waits for and sends.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Protocol

from companion.link.clock import AutopilotClock
from companion.link.timeouts import wait_within


class ServiceClock(Protocol):
    lockstep: bool

    def now(self) -> float: ...

    def observe(self, autopilot_s: float) -> None: ...

    async def wait_period(self, period_s: float) -> float: ...


class RealTimeClock:
    """Autopilot time estimated from one-way stamps; periods in wall time, drift-free."""

    lockstep = False

    def __init__(self, monotonic=time.monotonic) -> None:
        self._monotonic = monotonic
        self._estimator = AutopilotClock()
        self._last_stamp: float | None = None
        self._next_deadline_local: float | None = None

    def now(self) -> float:
        local = self._monotonic()
        ap = self._estimator.to_autopilot_s(local)
        return local if ap is None else ap

    def observe(self, autopilot_s: float) -> None:
        if not math.isfinite(autopilot_s):
            return
        if self._last_stamp is not None and autopilot_s < self._last_stamp - 1.0:
            self._estimator.reset()  # the autopilot rebooted: its clock restarted
        self._last_stamp = autopilot_s
        self._estimator.add_one_way(autopilot_s, self._monotonic())

    async def wait_period(self, period_s: float) -> float:
        """Sleep to the next deadline of a fixed-rate schedule (skipping missed deadlines);
        the time then."""
        await self.sleep_period(period_s)
        return self.now()

    async def sleep_period(self, period_s: float) -> None:
        """Sleep to the next deadline of a fixed-rate schedule; skip missed deadlines."""
        local = self._monotonic()
        if self._next_deadline_local is None:
            self._next_deadline_local = local
        self._next_deadline_local += period_s
        if self._next_deadline_local < local:
            # Overran by more than a period: restart the schedule instead of bursting.
            self._next_deadline_local = local
        await asyncio.sleep(max(0.0, self._next_deadline_local - local))


class LockstepClock:
    """Simulated time from the stand-in's tick markers; one step per tick.

    If the stand-in falls silent (killed, hung) for `stall_s` of wall time, time advances in
    wall time instead, so the heartbeat timeout and the failsafes still fire: a dead
    stand-in is never a deadlock on this side either. `stall_s` stays below the stand-in's
    own 5 s wait for a silent peer but well above a loaded host's pauses: at 1 s, a stand-in
    briefly waiting on another lockstep peer made the attitude look stale and tripped a
    spurious failsafe (seen in the e2e packet-loss flight on a busy machine).
    """

    lockstep = True

    def __init__(self, stall_s: float = 3.0, monotonic=time.monotonic,
                 pipelined: bool = False) -> None:
        # pipelined (docs/LOCKSTEP.md): the stand-in runs one tick ahead, so the next marker
        # may arrive while a step runs; every tick is then stepped, in order
        self.pipelined = pipelined
        self._now = 0.0  # the stand-in's time: last tick (or telemetry stamp)
        self._stall_s = 0.0  # wall time run on since the stand-in fell silent
        self._ticks: asyncio.Queue[float] = asyncio.Queue()
        self.last_tick_ms: int | None = None
        self.stall_s = stall_s
        self.stalls = 0
        self.stalled = False  # the last wait_period ended without a tick
        self._monotonic = monotonic
        self._last_advance_wall = monotonic()

    def now(self) -> float:
        return self._now + self._stall_s

    def observe(self, autopilot_s: float) -> None:
        # Telemetry stamps never run ahead of the tick they belong to; they may move time
        # forward between ticks (before the first marker), never backwards.
        if math.isfinite(autopilot_s) and autopilot_s > self._now:
            self._now = autopilot_s
            self._last_advance_wall = self._monotonic()

    def on_tick(self, time_boot_ms: int) -> None:
        """A tick marker arrived: time is now t_k; wake the periodic loop."""
        self.last_tick_ms = int(time_boot_ms)
        self._now = max(self._now, time_boot_ms / 1000.0)
        self._stall_s = 0.0  # the stand-in's ticks are the truth again
        self._last_advance_wall = self._monotonic()
        self._ticks.put_nowait(time_boot_ms / 1000.0)

    async def wait_period(self, period_s: float) -> float:
        """Wait for the next tick (every tick is acknowledged, whatever the period)."""
        try:
            # Not asyncio.wait_for: on 3.10/3.11 it loses a cancel that lands as a tick
            # arrives, and the setpoint loop then outlives the service's shutdown.
            t = await wait_within(self._ticks.get(), self.stall_s)
        except asyncio.TimeoutError:
            # No tick: let time run in wall time so the timeouts notice the silence.
            self.stalls += 1
            self.stalled = True
            wall = self._monotonic()
            self._stall_s += max(0.0, wall - self._last_advance_wall)
            self._last_advance_wall = wall
            return self.now()
        self.stalled = False
        if self.pipelined:
            return t
        # Classic peer: ticks queued while a step ran (after a stall) are collapsed to the
        # newest: acknowledge the latest.
        while not self._ticks.empty():
            t = self._ticks.get_nowait()
        return t
