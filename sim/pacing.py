"""Real-time pacing of the stand-in's loop: wait (in select, so messages are served as they
arrive) until the wall clock reaches each physics step's time, X times real time.
(Lockstep pacing, with no wall clock at all, is sim.lockstep.)"""

from __future__ import annotations

import select
import time
from collections import Counter
from typing import Protocol


class PacedLinks(Protocol):
    """What pacing needs of the links (sim.link_pump.LinkPump)."""

    def poll_links(self) -> None: ...
    def udp_sockets(self) -> list: ...
    def has_tcp(self) -> bool: ...


class RealTimePacer:
    """Holds each step back until its wall-clock time; re-anchors when far behind."""

    def __init__(self, dt_s: float, speed: float, links: PacedLinks,
                 counters: Counter[str]) -> None:
        self.dt_s = dt_s
        self.speed = speed
        self.links = links
        self.counters = counters
        self._wall0 = 0.0
        self._step0 = 0
        self._fds: list = []
        self._has_tcp = False

    def start(self, step_index: int) -> None:
        """Anchor the wall clock to `step_index` (at the start of a run)."""
        self._wall0, self._step0 = time.monotonic(), step_index
        self._fds = self.links.udp_sockets()
        self._has_tcp = self.links.has_tcp()

    def wait(self, step_index: int) -> None:
        """Serve the links until the wall clock reaches step `step_index`'s time."""
        fds = self._fds
        target = self._wall0 + (step_index - self._step0) * self.dt_s / self.speed
        while True:
            left = target - time.monotonic()
            if left <= 0:
                break
            if fds:
                ready, _, _ = select.select(fds, [], [], left)
                if ready:
                    self.links.poll_links()
            else:
                time.sleep(left)
        if -left > 0.5:  # far behind (host overloaded): re-anchor, do not sprint
            self.counters["pacing_resets"] += 1
            self._wall0, self._step0 = time.monotonic(), step_index
        if self._has_tcp or not fds or step_index % 4 == 0:
            self.links.poll_links()  # TCP has no select() here; UDP is also polled
