"""Cancellation and shutdown: nothing outlives its cancel, no shutdown step waits forever.

The companion's intermittent hang against the lockstep stand-in: Python 3.11's
`asyncio.wait_for` returned a tick that arrived in the same loop iteration as the shutdown's
`cancel()` and dropped the cancellation, so the setpoint loop went on acknowledging ticks and
`shutdown()` awaited it forever. These tests replay that interleaving step by step with
`asyncio.sleep(0)` (one loop iteration each), so they are deterministic: no wall-clock waits.
"""

from __future__ import annotations

import asyncio

import pytest

from companion.link.timeouts import wait_within
from companion.service import service as service_module
from companion.service.clock import LockstepClock

pytestmark = pytest.mark.timeout(30)


async def _iterations(n: int) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


async def test_lockstep_loop_ends_when_cancelled_as_a_tick_arrives():
    clock = LockstepClock(stall_s=3.0)
    steps: list[float] = []

    async def setpoint_loop() -> None:  # the service's `_setpoints`, reduced to its wait
        while True:
            steps.append(await clock.wait_period(0.02))

    task = asyncio.create_task(setpoint_loop())
    await _iterations(2)  # the loop now waits for a tick
    clock.on_tick(20)
    await _iterations(1)  # the tick's get() has completed; the loop has not resumed yet
    task.cancel()
    for k in range(2, 10):  # the stand-in keeps ticking
        await _iterations(1)
        clock.on_tick(20 * k)
    await _iterations(3)
    assert task.done() and task.cancelled()
    assert len(steps) <= 1  # at most the tick in flight; never the ones after the cancel


async def test_lockstep_loop_ends_when_cancelled_with_ticks_queued():
    """Ticks queued while a step ran make every get() complete at once: still cancellable."""
    clock = LockstepClock(stall_s=3.0)

    async def setpoint_loop() -> None:
        while True:
            await clock.wait_period(0.02)
            await asyncio.sleep(0)

    task = asyncio.create_task(setpoint_loop())
    for k in range(1, 6):
        clock.on_tick(20 * k)
    await _iterations(1)
    task.cancel()
    for k in range(6, 12):
        clock.on_tick(20 * k)
        await _iterations(1)
    await _iterations(3)
    assert task.done() and task.cancelled()


async def test_wait_within_returns_times_out_and_propagates_a_cancel():
    loop = asyncio.get_running_loop()
    ready = loop.create_future()
    ready.set_result(7)
    assert await wait_within(ready, 1.0) == 7
    assert await wait_within(asyncio.sleep(0, result="no limit"), None) == "no limit"
    with pytest.raises(asyncio.TimeoutError):
        await wait_within(loop.create_future(), 0.0)

    inner = loop.create_future()
    outcome: list[str] = []

    async def waiter() -> None:
        try:
            outcome.append(await wait_within(inner, 5.0))
        except asyncio.CancelledError:
            outcome.append("cancelled")
            raise

    task = asyncio.create_task(waiter())
    await _iterations(1)
    inner.set_result("late result")  # completes in the same iteration as the cancel below
    task.cancel()
    await _iterations(2)
    assert task.cancelled() and outcome == ["cancelled"]


async def test_shutdown_is_bounded_when_a_task_ignores_its_cancel(tmp_path, monkeypatch):
    """A task that swallows every cancel is reported and left behind; shutdown returns."""
    from tests.companion.test_service import Harness

    monkeypatch.setattr(service_module, "SHUTDOWN_STEP_S", 0.2)
    release = asyncio.Event()

    async def stubborn() -> None:
        while not release.is_set():
            try:
                await release.wait()
            except asyncio.CancelledError:
                continue  # what the old wait_for did by accident

    async with Harness(tmp_path) as h:
        rogue = asyncio.create_task(stubborn(), name="stubborn")
        h.service.adopt_task(rogue)
        await _iterations(2)  # it runs and waits (a task cancelled before it starts just ends)
        await h.service.shutdown()  # returns although `rogue` ignored its cancel
        assert not rogue.done()
        assert h.service.stopping  # the service's own loops end on this flag
        release.set()
        await wait_within(rogue, 5.0)
