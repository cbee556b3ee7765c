"""The service's view of a camera: `await source.read() -> Frame | None`, `await source.close()`.

`open_camera(url, cfg)` prefers the camera engineer's `companion.io.camera_sources.open_source`
(real cameras through cv2.VideoCapture, replay files, the stand-in), adapting a blocking
reader to asyncio. Until that module is present, `sim://HOST:PORT` (the stand-in's raw-frame
stream, companion.io.frame_protocol) is read directly here, newest frame first: a reader
that falls behind drops old frames instead of queueing them (DESIGN.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import time
from typing import Any

from companion.io.frame_protocol import Frame, FrameDecoder


class CameraError(RuntimeError):
    """The camera cannot be opened or read; the message says why in words."""


class SimFrameSource:
    """TCP client of the stand-in's frame server; keeps only the newest undelivered frame."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._decoder = FrameDecoder()
        self._latest: Frame | None = None
        self._event = asyncio.Event()
        self._task: asyncio.Task | None = None
        self.dropped = 0
        self.closed_reason: str | None = None

    async def open(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        last_exc: Exception | None = None
        while time.monotonic() < deadline:
            try:
                self._reader, self._writer = await asyncio.wait_for(
                    asyncio.open_connection(self.host, self.port), 1.0)
                break
            except (OSError, asyncio.TimeoutError) as exc:
                last_exc = exc
                await asyncio.sleep(0.2)
        if self._reader is None:
            raise CameraError(f"no frame server at sim://{self.host}:{self.port} "
                              f"(is `ibvs sim` running?): {last_exc}")
        self._task = asyncio.create_task(self._pump(), name="sim-frames")

    async def _pump(self) -> None:
        assert self._reader is not None
        while True:
            data = await self._reader.read(1 << 20)
            if not data:
                self.closed_reason = "the frame server closed the connection"
                self._event.set()
                return
            for frame in self._decoder.feed(data):
                if self._latest is not None:
                    self.dropped += 1
                self._latest = frame
                self._event.set()

    async def read(self) -> Frame | None:
        if self._latest is None:
            if self.closed_reason is not None:
                raise CameraError(self.closed_reason)
            self._event.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._event.wait(), 0.5)
        frame, self._latest = self._latest, None
        return frame

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()


class _BlockingAdapter:
    """An object with a blocking `read()` (and `close()`), read in a worker thread."""

    def __init__(self, source: Any) -> None:
        self._source = source

    async def read(self) -> Any:
        read = self._source.read
        if inspect.iscoroutinefunction(read):
            return await read()
        return await asyncio.get_running_loop().run_in_executor(None, read)

    async def close(self) -> None:
        close = getattr(self._source, "close", None)
        if close is None:
            return
        result = close()
        if inspect.isawaitable(result):
            await result


def _parse_sim(url: str) -> tuple[str, int]:
    rest = url[len("sim://"):]
    host, _, port = rest.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise CameraError(f"camera source {url!r}: expected sim://HOST:PORT") from None


async def open_camera(url: str, cfg: Any = None, timeout_s: float = 5.0) -> Any:
    """Open a camera source named by a URL; raises CameraError saying what is wrong."""
    try:
        from companion.io import camera_sources  # the camera engineer's module
    except ImportError:
        camera_sources = None
    if camera_sources is not None and hasattr(camera_sources, "open_source"):
        try:
            source = camera_sources.open_source(url)
            if inspect.isawaitable(source):
                source = await source
        except Exception as exc:
            raise CameraError(f"{url}: {exc}") from None
        if hasattr(source, "open") and inspect.iscoroutinefunction(source.open):
            try:
                await source.open()
            except Exception as exc:
                raise CameraError(f"{url}: {exc}") from None
        return _BlockingAdapter(source)
    if url.startswith("sim://"):
        host, port = _parse_sim(url)
        src = SimFrameSource(host, port)
        await src.open(timeout_s)
        return src
    raise CameraError(f"camera source {url!r} is not supported in this build "
                      "(companion.io.camera_sources is missing); use sim://HOST:PORT")
