"""Feeding the autopilot clock estimate (`companion.link.clock`): TIMESYNC round trips we
start and answer, and the one-way time stamps of SYSTEM_TIME and ATTITUDE."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from companion.link.clock import AutopilotClock

REBOOT_TIME_STEP_MS = 1000  # time_boot_ms going back by more than this is a reboot

Send = Callable[[Callable[[Any], None]], None]


class TimeSync:
    def __init__(self, clock: AutopilotClock, send: Send) -> None:
        self.clock = clock
        self._send = send
        self._sent: deque[int] = deque(maxlen=16)
        self._last_boot_ms: int | None = None

    def request(self, now: float) -> None:
        """Start a TIMESYNC round trip stamped `now`."""
        ts1 = int(now * 1e9)
        self._sent.append(ts1)
        self._send(lambda mav, t=ts1: mav.timesync_send(0, t))

    def on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our time (docs/WIRE.md §2.4 TIMESYNC)
            self._send(lambda mav: mav.timesync_send(int(now * 1e9), msg.ts1))
        elif msg.ts1 in self._sent:
            self._sent.remove(msg.ts1)
            self.clock.add_timesync(msg.ts1 / 1e9, msg.tc1 / 1e9, now)

    def on_time_boot(self, msg: Any, now: float) -> None:
        """SYSTEM_TIME / ATTITUDE: the autopilot's time_boot_ms at about `now`."""
        boot_ms = int(msg.time_boot_ms)
        if self._last_boot_ms is not None and boot_ms + REBOOT_TIME_STEP_MS < self._last_boot_ms:
            self.clock.reset()  # normally done by the router's reboot check already
        self._last_boot_ms = boot_ms
        self.clock.add_one_way(boot_ms / 1000.0, now)

    def forget(self) -> None:
        """The autopilot rebooted: its old clock is void."""
        self.clock.reset()
        self._last_boot_ms = None
