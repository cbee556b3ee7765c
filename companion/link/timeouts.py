"""An await with a time limit that never swallows a cancellation.

Python 3.10/3.11's `asyncio.wait_for` has a race (CPython gh-86296, fixed in 3.12): when the
awaiting task is cancelled in the same loop iteration as the inner awaitable completes,
`wait_for` returns the result and the cancellation is lost. A periodic loop built on it then
survives `task.cancel()`, and whoever awaits that task (a shutdown) waits forever. That was
the companion's intermittent hang against the lockstep stand-in: the setpoint loop's
`wait_for(ticks.get())` ate the shutdown's cancel whenever a tick arrived at that moment, so
it went on acknowledging ticks and `CompanionService.shutdown()` never returned.

`wait_within` is the replacement: the result, `TimeoutError` after `timeout_s`, and a
cancellation of the caller always propagates.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def wait_within(awaitable: Awaitable[T], timeout_s: float | None) -> T:
    """`await awaitable`, raising `asyncio.TimeoutError` after `timeout_s` (None: no limit).

    Unlike 3.10/3.11's `asyncio.wait_for`, a cancellation of the caller is never lost, even
    when the awaitable completes in the same loop iteration.
    """
    if timeout_s is None:
        return await awaitable
    if sys.version_info >= (3, 11):
        # asyncio.timeout counts the task's cancel requests: an outside cancel propagates.
        async with asyncio.timeout(max(0.0, float(timeout_s))):
            return await awaitable
    return await _wait_within_310(awaitable, float(timeout_s))  # pragma: no cover


async def _wait_within_310(awaitable: Awaitable[T], timeout_s: float) -> T:  # pragma: no cover
    """3.10: `asyncio.wait` never swallows the caller's cancellation; the inner work is
    cancelled on the way out (timeout or cancellation) and not left running."""
    inner = asyncio.ensure_future(awaitable)
    try:
        done, _ = await asyncio.wait({inner}, timeout=max(0.0, timeout_s))
    except asyncio.CancelledError:
        inner.cancel()
        raise
    if not done:
        inner.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait({inner}, timeout=1.0)
        raise asyncio.TimeoutError
    return inner.result()
