"""The service's view of a camera, on asyncio: `await source.read()`, `await source.close()`,
and in lockstep `await source.frame_at_tick(t_us)`.

Wraps the camera engineer's `companion.io.camera_sources.open_source` (the stand-in's
sim://HOST:PORT stream, cv2 devices, URLs and replay files): opening and reading block, so
they run in worker threads; a source that has no new frame in time gives None (the state
machine's targets-lost timer handles a camera that stays silent); every failure is a
`CameraError` naming the source.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from companion.io import camera_sources as cs


class CameraError(RuntimeError):
    """The camera cannot be opened or read; the message says why in words."""


class ServiceCamera:
    """An opened `camera_sources.FrameSource` behind an async interface."""

    def __init__(self, source: cs.FrameSource) -> None:
        self.source = source

    @property
    def supports_lockstep(self) -> bool:
        return hasattr(self.source, "wait_stream_time")

    async def read(self, timeout_s: float = 0.5) -> Any | None:
        """The next new frame, or None when none arrived within the timeout."""
        try:
            return await asyncio.get_running_loop().run_in_executor(
                None, self.source.read, timeout_s)
        except cs.SourceTimeout:
            return None
        except cs.CameraSourceError as exc:
            raise CameraError(str(exc)) from None

    async def frame_at_tick(self, time_us: int, timeout_s: float = 5.0) -> Any | None:
        """Lockstep: the newest frame the stand-in published up to tick `time_us` (or None)."""
        ready_now = getattr(self.source, "stream_time_ready", None)
        if ready_now is not None:
            # Usually the tick record is in already: no worker-thread round trip (~50 per
            # simulated second) for an answer the blocking call would give at once.
            ready, frame = ready_now(int(time_us))
            if ready:
                return frame
        try:
            return await asyncio.get_running_loop().run_in_executor(
                None, self.source.wait_stream_time, int(time_us), timeout_s)
        except cs.SourceTimeout:
            return None
        except cs.CameraSourceError as exc:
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
    cam = cfg.camera

    def _open() -> cs.FrameSource:
        return cs.open_source(
            url, expected_size=(cam.width_px, cam.height_px), to_autopilot_s=to_autopilot_s,
            latency_ms=cam.latency_ms, connect_timeout_s=timeout_s)

    try:
        source = await asyncio.get_running_loop().run_in_executor(None, _open)
    except cs.CameraSourceError as exc:
        raise CameraError(str(exc)) from None
    except Exception as exc:  # OpenCV and sockets raise their own types
        raise CameraError(f"{url}: {type(exc).__name__}: {exc}") from None
    return ServiceCamera(source)
