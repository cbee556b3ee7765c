"""The lockstep tick gate of a pipelined peer (docs/LOCKSTEP.md "Pipelined peers").

The stand-in may already send tick k+1 while the service steps tick k. With the gate on,
messages are handled up to and including the autopilot's tick marker; what follows is held
until the service has answered that tick (`release`), so each step sees exactly what came
before its marker.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

from companion.link.protocol import RawFrame
from companion.link.results import LinkCounters
from companion.wire import lockstep as wire

log = logging.getLogger("companion.link")

GATE_LIMIT = 20_000  # messages held behind a closed tick gate before it fails open


def is_tick_marker(msg: Any) -> bool:
    """A lockstep stand-in's tick marker (docs/LOCKSTEP.md)."""
    if type(msg) is RawFrame or msg.get_type() != "NAMED_VALUE_INT":
        return False
    return wire.is_tick(msg.name)


class TickGate:
    """Holds the next tick's messages until the current one is stepped."""

    def __init__(self, handle: Callable[[Any], None], from_autopilot: Callable[[Any], bool],
                 counters: LinkCounters) -> None:
        self._handle = handle
        self._from_autopilot = from_autopilot
        self._counters = counters
        self.enabled = False
        self.limit = GATE_LIMIT
        self._closed = False
        self._held: deque[Any] = deque()

    def feed(self, msgs: Iterable[Any]) -> None:
        """Handle messages up to and including a TICK marker, then hold the rest."""
        for msg in msgs:
            if self._closed:
                self._held.append(msg)
                if len(self._held) > self.limit:
                    log.warning("tick gate: %d messages held and no release; opening it",
                                len(self._held))
                    self._counters.gate_overflows += 1
                    self.release(everything=True)
                continue
            self._handle(msg)
            if is_tick_marker(msg) and self._from_autopilot(msg):
                self._closed = True

    def release(self, everything: bool = False) -> None:
        """The service stepped the last tick: handle what was held, up to the next marker
        (`everything`: all of it, and leave the gate open)."""
        self._closed = False
        held, self._held = self._held, deque()
        if everything:
            for msg in held:
                self._handle(msg)
            return
        self.feed(held)
