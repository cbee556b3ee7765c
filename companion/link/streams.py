"""The autopilot's message streams: the last message of each type and its arrival rate, and
the rates the companion asks for (SET_MESSAGE_INTERVAL), asked again after a restart.

The streams' rates are left as the autopilot has them (other clients may share the link);
only the streams the companion needs are set. An autopilot forgets them when it reboots, so
every stream set is remembered and re-requested when the link sees a restart.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping
from typing import Any

from companion.link.protocol import (
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    LinkError,
    RawFrame,
    mavlink,
    message_id,
    message_name,
)
from companion.link.results import CommandResult, LinkCounters, StreamCheck
from companion.link.subscriptions import Subscriptions

log = logging.getLogger("companion.link")

CommandLong = Callable[..., Awaitable[CommandResult]]


class _RateTracker:
    """Arrival times of one message type, for a rate estimate over the last `window_s`."""

    __slots__ = ("times",)

    def __init__(self) -> None:
        self.times: deque[float] = deque(maxlen=512)

    def add(self, t: float) -> None:
        self.times.append(t)

    def rate_hz(self, now: float, window_s: float = 2.0) -> float:
        recent = [t for t in self.times if now - t <= window_s]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0


class MessageCache:
    """The latest message of each type from the autopilot (undecoded frames decoded when
    asked for), its local arrival time, and per-type rates."""

    def __init__(self, now: Callable[[], float]) -> None:
        self._now = now
        self._last: dict[str, tuple[Any, float]] = {}
        self._rates: dict[str, _RateTracker] = {}
        self._lazy_decoder = mavlink.MAVLink(None)  # decodes RawFrames on demand (`last`)

    def note(self, mtype: str, msg: Any, now: float) -> None:
        self._last[mtype] = (msg, now)
        tracker = self._rates.get(mtype)
        if tracker is None:
            tracker = self._rates[mtype] = _RateTracker()
        tracker.add(now)

    def last(self, msg_type: str) -> tuple[Any, float] | None:
        """(latest message of that type from the autopilot, its local arrival time) or None."""
        key = msg_type.upper()
        entry = self._last.get(key)
        if entry is not None and type(entry[0]) is RawFrame:
            # Decoded now that someone asks (it was valid: its CRC was checked on arrival).
            entry = (self._lazy_decoder.decode(bytearray(entry[0].data)), entry[1])
            self._last[key] = entry
        return entry

    def age_s(self, msg_type: str) -> float:
        entry = self._last.get(msg_type.upper())
        return math.inf if entry is None else self._now() - entry[1]

    def rate_hz(self, msg_type: str, window_s: float = 2.0) -> float:
        """Recent arrival rate of `msg_type` from the autopilot (0 when stale)."""
        tracker = self._rates.get(msg_type.upper())
        return 0.0 if tracker is None else tracker.rate_hz(self._now(), window_s)

    def message_types(self) -> list[str]:
        return sorted(self._last)


class StreamRequests:
    """SET_MESSAGE_INTERVAL / REQUEST_MESSAGE, measured rates, and restores."""

    def __init__(self, command_long: CommandLong, subscriptions: Subscriptions,
                 counters: LinkCounters) -> None:
        self._command_long = command_long
        self._subs = subscriptions
        self._counters = counters
        self.requested: dict[int, float] = {}  # msg id -> rate asked for (Hz), for restores
        self._restore_task: asyncio.Task | None = None

    async def set_message_interval(self, msg: str | int, rate_hz: float,
                                   **command_kwargs: Any) -> CommandResult:
        """SET_MESSAGE_INTERVAL: `rate_hz` > 0 sets the rate, 0 stops the stream."""
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / float(rate_hz)
        msg_id = message_id(msg)
        # Remembered whatever the answer, so a reboot or a reopen asks for it again.
        if rate_hz > 0:
            self.requested[msg_id] = float(rate_hz)
        else:
            self.requested.pop(msg_id, None)
        return await self._command_long(
            CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us], **command_kwargs)

    async def measure_rates(self, names: Iterable[str], duration_s: float = 1.0
                            ) -> dict[str, float]:
        """Messages per second of each type over the next `duration_s`."""
        names = [n.upper() for n in names]
        counts = dict.fromkeys(names, 0)

        def count(msg: Any) -> None:
            t = msg.get_type()
            if t in counts:
                counts[t] += 1
        unsubscribe = self._subs.subscribe("*", count)
        try:
            await asyncio.sleep(duration_s)
        finally:
            unsubscribe()
        return {n: c / duration_s for n, c in counts.items()}

    async def configure_streams(self, rates_hz: Mapping[str, float], *,
                                measure_s: float = 1.0, min_fraction: float = 0.8
                                ) -> list[StreamCheck]:
        """Request each stream's rate, then measure what arrives (docs/WIRE.md §4.1 step 6)."""
        results: dict[str, int | None] = {}
        for name, hz in rates_hz.items():
            res = await self.set_message_interval(name, hz, retries=2)
            results[name.upper()] = res.result
        await asyncio.sleep(min(0.3, measure_s))  # let the new rates settle
        measured = await self.measure_rates(results, measure_s)
        return [StreamCheck(n, float(rates_hz[k]), results[n], measured[n], min_fraction)
                for k in rates_hz for n in [k.upper()]]

    async def request_message(self, msg: str | int, timeout_s: float = 1.5) -> Any | None:
        """REQUEST_MESSAGE (512) and wait for the message itself; None if it did not come."""
        name = message_name(message_id(msg))
        waiting = asyncio.ensure_future(self._subs.wait_message(name, timeout_s))
        await asyncio.sleep(0)
        res = await self._command_long(CMD_REQUEST_MESSAGE, [float(message_id(msg))],
                                       ack_timeout_s=min(1.0, timeout_s), retries=1)
        got = await waiting
        if got is None and not res.accepted:
            return None
        return got

    # ---------------------------------------------------------------- restores
    def restore(self, reason: str, loop: asyncio.AbstractEventLoop | None) -> None:
        """Ask again for every stream set before, in the background (one restore at a time)."""
        if not self.requested or loop is None:
            return
        if self._restore_task is not None and not self._restore_task.done():
            return  # a restore is already under way
        self._restore_task = loop.create_task(self._restore_streams(reason),
                                              name="mavlink-restore-streams")

    async def _restore_streams(self, reason: str) -> None:
        log.warning("%s: re-requesting %d stream(s)", reason, len(self.requested))
        self._counters.stream_restores += 1
        for msg_id, rate_hz in list(self.requested.items()):
            try:
                res = await self.set_message_interval(msg_id, rate_hz, retries=2)
            except LinkError as exc:
                log.warning("stream %s not restored: %s", message_name(msg_id), exc)
                return
            if not res.accepted:
                log.warning("stream %s at %g Hz: %s", message_name(msg_id), rate_hz,
                            res.result_name)

    def tasks(self) -> list[asyncio.Task]:
        return [self._restore_task] if self._restore_task is not None else []

    def forget_tasks(self) -> None:
        self._restore_task = None
