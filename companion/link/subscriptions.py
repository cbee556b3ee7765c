"""Who wants the autopilot's messages: callbacks, asyncio queues, the raw-frame feed.

Keys are message type names, "*" (every type from the autopilot) and "@any" (messages from
other systems/components). Callbacks run on the event loop and must not block; one that
raises is counted and logged, never fatal. A type is decoded only while someone here (or
the link itself) reads it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Iterable
from typing import Any

from companion.link.results import LinkCounters
from companion.link.timeouts import wait_within

log = logging.getLogger("companion.link")

Callback = Callable[[Any], None]


def _remover(items: list, item: Any) -> Callable[[], None]:
    def unsubscribe() -> None:
        with contextlib.suppress(ValueError):
            items.remove(item)
    return unsubscribe


class Subscriptions:
    """The subscribers of one link."""

    def __init__(self, counters: LinkCounters) -> None:
        self._counters = counters
        self._callbacks: dict[str, list[Callback]] = {}
        self._queues: dict[str, list[asyncio.Queue]] = {}
        self._raw: list[Callable[[bytes], None]] = []

    def notify(self, callbacks: Iterable[Callable[[Any], None]], arg: Any, what: str) -> None:
        """Call each subscriber with arg; one that raises is counted and logged, not fatal.
        Iterates over a copy: a callback may unsubscribe itself."""
        for cb in tuple(callbacks):
            try:
                cb(arg)
            except Exception:
                self._counters.callback_errors += 1
                log.exception("%s subscriber raised", what)

    def wants(self, name: str) -> bool:
        """Someone reads messages of this type (or every type)."""
        return bool(self._callbacks.get(name) or self._queues.get(name)
                    or self._callbacks.get("*") or self._queues.get("*"))

    # ---------------------------------------------------------------- subscribing
    def subscribe(self, msg_type: str, callback: Callback) -> Callable[[], None]:
        """Call `callback(msg)` for each `msg_type` from the autopilot ("*" = every type;
        "@any" = messages from other systems/components). Returns an unsubscribe function."""
        key = msg_type if msg_type in ("*", "@any") else msg_type.upper()
        callbacks = self._callbacks.setdefault(key, [])
        callbacks.append(callback)
        return _remover(callbacks, callback)

    def subscribe_raw(self, callback: Callable[[bytes], None]) -> Callable[[], None]:
        """Call `callback(frame_bytes)` with every valid frame a "*" or "@any" subscriber
        would see, decoded or not, in arrival order (the .tlog): unlike "*", it does not
        make the link decode every message. Returns an unsubscribe function."""
        self._raw.append(callback)
        return _remover(self._raw, callback)

    def queue(self, msg_type: str, maxsize: int = 64) -> asyncio.Queue:
        """An asyncio.Queue fed with each `msg_type` from the autopilot (oldest dropped when
        full). Stop it with `unqueue`."""
        q: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        key = msg_type if msg_type == "*" else msg_type.upper()
        self._queues.setdefault(key, []).append(q)
        return q

    def unqueue(self, q: asyncio.Queue) -> None:
        for lst in self._queues.values():
            if q in lst:
                lst.remove(q)

    async def wait_message(self, msg_type: str, timeout_s: float,
                           condition: Callable[[Any], bool] | None = None) -> Any | None:
        """The next `msg_type` from the autopilot satisfying `condition`, or None on timeout."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()

        def on_msg(msg: Any) -> None:
            if not fut.done() and (condition is None or condition(msg)):
                fut.set_result(msg)
        unsubscribe = self.subscribe(msg_type, on_msg)
        try:
            return await wait_within(fut, timeout_s)
        except asyncio.TimeoutError:
            return None
        finally:
            unsubscribe()

    # ---------------------------------------------------------------- dispatching
    def dispatch(self, mtype: str, msg: Any) -> None:
        """A decoded message from the autopilot."""
        for key in (mtype, "*"):
            callbacks = self._callbacks.get(key)
            if callbacks:
                self.notify(callbacks, msg, mtype)
            for q in tuple(self._queues.get(key, ())):
                if q.full():
                    with contextlib.suppress(asyncio.QueueEmpty):
                        q.get_nowait()  # keep the newest: an old sample is worth less
                q.put_nowait(msg)
        if self._raw:
            self.dispatch_raw(msg.get_msgbuf())

    def dispatch_any_source(self, msg: Any) -> None:
        """A decoded message from another system or component."""
        callbacks = self._callbacks.get("@any")
        if callbacks:
            self.notify(callbacks, msg, "any-source")
        if self._raw:
            self.dispatch_raw(msg.get_msgbuf())

    def dispatch_raw(self, data: bytes) -> None:
        self.notify(self._raw, data, "raw-frame")
