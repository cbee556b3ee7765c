"""The service's view of a camera, on asyncio: `await camera.read()`, `await camera.close()`,
and in lockstep `await camera.frame_at_tick(t_us)`.

Wraps a `companion.io.frame_source.FrameSource` (opened by `open_camera` from the configured
name: the stand-in's sim://HOST:PORT stream, cv2 devices, URLs and replay files; or given by
the caller): reading blocks, so it runs in worker threads; a source that has no new frame in
time gives None (the state machine's targets-lost timer handles a camera that stays silent);
every failure is a `CameraError` naming the source.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from companion.io.frame_protocol import Frame
from companion.io.frame_source import CameraSourceError, FrameSource, SourceTimeout


class CameraError(RuntimeError):
    """The camera cannot be opened or read; the message says why in words."""


class ServiceCamera:
    """An opened `FrameSource` behind an async interface."""

    def __init__(self, source: FrameSource) -> None:
        self.source = source

    @property
    def tick_paced(self) -> bool:
        """Frames can be taken per lockstep tick (`frame_at_tick`)."""
        return self.source.tick_paced

    async def read(self, timeout_s: float = 0.5) -> Frame | None:
        """The next new frame, or None when none arrived within the timeout."""
        return await asyncio.get_running_loop().run_in_executor(None, self.read_blocking,
                                                                timeout_s)

    def read_blocking(self, timeout_s: float = 0.5) -> Frame | None:
        """`read` in the calling thread (a worker thread: it blocks up to `timeout_s`)."""
        try:
            return self.source.read(timeout_s)
        except SourceTimeout:
            return None
        except CameraSourceError as exc:
            raise CameraError(str(exc)) from None

    async def frame_at_tick(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep: the newest frame the stand-in published up to tick `time_us` (or None)."""
        # Usually the tick record is in already: no worker-thread round trip (~50 per
        # simulated second) for an answer the blocking call would give at once.
        ready, frame = self.source.frame_at_tick_if_ready(int(time_us))
        if ready:
            return frame
        try:
            return await asyncio.get_running_loop().run_in_executor(
                None, self.source.frame_at_tick, int(time_us), timeout_s)
        except SourceTimeout:
            return None
        except CameraSourceError as exc:
            raise CameraError(str(exc)) from None

    async def close(self) -> None:
        await asyncio.get_running_loop().run_in_executor(None, self.source.close)


async def open_camera(
    url: str,
    cfg: Any,
    to_autopilot_s: Callable[[float], float | None] | None = None,
    timeout_s: float = 5.0,
) -> ServiceCamera:
    """Open the configured camera; raises CameraError saying what is wrong."""
    from companion.io.camera_sources import open_source  # OpenCV: only when a camera opens

    cam = cfg.camera

    def _open() -> FrameSource:
        return open_source(
            url, expected_size=(cam.width_px, cam.height_px), to_autopilot_s=to_autopilot_s,
            latency_ms=cam.latency_ms, connect_timeout_s=timeout_s)

    try:
        source = await asyncio.get_running_loop().run_in_executor(None, _open)
    except CameraSourceError as exc:
        raise CameraError(str(exc)) from None
    except Exception as exc:  # OpenCV and sockets raise their own types
        raise CameraError(f"{url}: {type(exc).__name__}: {exc}") from None
    return ServiceCamera(source)
