"""The free-running vision's thread (`companion.service.frames.VisionThread`): each read's
result reaches the event loop in order, reads that found nothing do not, failures do, and a
loop that does not take its results holds the thread back."""

from __future__ import annotations

import asyncio
import itertools

from companion.service.frames import FrameRejected, VisionThread


async def _take(results: asyncio.Queue, vision: VisionThread, n: int) -> list:
    out = []
    for _ in range(n):
        out.append(await asyncio.wait_for(results.get(), 5.0))
        vision.taken()
    return out


async def _first_results(read, n: int) -> list:
    """The first `n` results a vision thread reading with `read` hands to the loop."""
    results: asyncio.Queue = asyncio.Queue()
    vision = VisionThread(read, asyncio.get_running_loop(), results.put_nowait)
    try:
        return await _take(results, vision, n)
    finally:
        vision.stop()


async def test_results_reach_the_loop_in_order_and_empty_reads_do_not():
    counter = itertools.count()
    rejected = FrameRejected("frame 3 rejected: no blobs")

    def read():
        i = next(counter)
        if i % 2:
            return None  # no frame within the read's timeout
        if i == 6:
            raise rejected
        return ("frame", i)

    got = await _first_results(read, 5)
    assert got == [("frame", 0), ("frame", 2), ("frame", 4), rejected, ("frame", 8)]


async def test_a_loop_that_takes_nothing_holds_the_thread_back():
    reads = itertools.count()
    results: asyncio.Queue = asyncio.Queue()
    vision = VisionThread(lambda: next(reads), asyncio.get_running_loop(), results.put_nowait)
    try:
        await asyncio.wait_for(_wait_size(results, VisionThread.MAX_UNTAKEN), 5.0)
        await asyncio.sleep(0.2)  # ample time for instant reads to run ahead, if they could
        assert results.qsize() == VisionThread.MAX_UNTAKEN
        got = await _take(results, vision, VisionThread.MAX_UNTAKEN + 3)
    finally:
        vision.stop()
    assert got == list(range(VisionThread.MAX_UNTAKEN + 3))  # nothing lost while held


async def test_a_failed_camera_read_is_handed_on_and_retried():
    calls = itertools.count()
    failure = OSError("camera unplugged")

    def read():
        if next(calls) == 0:
            raise failure
        return "frame"

    assert await _first_results(read, 2) == [failure, "frame"]


async def _wait_size(q: asyncio.Queue, n: int) -> None:
    while q.qsize() < n:
        await asyncio.sleep(0.01)
