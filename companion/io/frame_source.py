"""The one interface every camera source implements (`FrameSource`), its errors, and the
counters and checks the real sources share (`SourceBase`).

Implemented by `companion.io.sim_source.SimSource` (the stand-in's raw-frame stream),
`companion.io.capture_source.CaptureSource` (cv2.VideoCapture cameras, URLs, files) and the
tests' fakes. A lockstep step takes its frames by the stand-in's tick records through
`frame_at_tick` (docs/FRAME_PROTOCOL.md "Lockstep"); a source that has no tick records says
so (`tick_paced` False) and is read free-running with `read`.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np

from companion.io.frame_protocol import Frame

# Set by the companion (never on the wire) on frames whose time is on the local clock only.
FLAG_CLOCK_UNSYNCED = 0x8000


class CameraSourceError(RuntimeError):
    """A camera source failed; the message names the source and says what went wrong."""


class CameraOpenError(CameraSourceError):
    """The camera, stream or file cannot be opened."""


class FrameSizeError(CameraSourceError):
    """The source delivers frames of another size than configured/calibrated."""


class CorruptFrameError(CameraSourceError):
    """The source delivered a frame (or stream bytes) that cannot be a valid image."""


class EndOfStream(CameraSourceError):
    """A replayed file has no more frames."""


class SourceTimeout(CameraSourceError):
    """No new frame arrived within the timeout."""


def local_now_s() -> float:
    """The local clock every source stamps arrivals with (and AutopilotClock maps from)."""
    return time.monotonic()


@runtime_checkable
class FrameSource(Protocol):
    """One camera. Every method may raise a `CameraSourceError` naming the source."""

    name: str

    @property
    def tick_paced(self) -> bool:
        """Frames are filed by the stand-in's tick records, so `frame_at_tick` works."""

    def read(self, timeout_s: float = 1.0) -> Frame:
        """Block up to timeout_s for a frame newer than the last returned one
        (`SourceTimeout` if none)."""

    def frame_at_tick(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        """Lockstep: wait until the tick record for `time_us` (or later) is in, then the
        newest frame published up to that tick not yet returned, or None if none was due;
        frames published later stay for their tick (`SourceTimeout` if no record came)."""

    def frame_at_tick_if_ready(self, time_us: int) -> tuple[bool, Frame | None]:
        """`frame_at_tick` without waiting: (True, its result) when the tick record is in
        already, else (False, None) and nothing is taken."""

    def stats(self) -> dict: ...

    def close(self) -> None: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...


class SourceBase(ABC):
    """What the real sources share: their name, counters, size check and context manager.
    Not paced by ticks unless a subclass says so."""

    tick_paced = False

    def __init__(self, name: str, expected_size: tuple[int, int] | None) -> None:
        self.name = name
        self.expected_size = expected_size
        self.received = 0
        self.dropped = 0  # frames overwritten before anyone read them
        self.errors = 0
        self.last_error: str | None = None

    def frame_at_tick(self, time_us: int, timeout_s: float = 5.0) -> Frame | None:
        raise CameraSourceError(f"{self.name}: this source has no lockstep ticks")

    def frame_at_tick_if_ready(self, time_us: int) -> tuple[bool, Frame | None]:
        return False, None

    def stats(self) -> dict:
        return {
            "source": self.name, "received": self.received, "dropped": self.dropped,
            "errors": self.errors, "last_error": self.last_error,
        }

    @abstractmethod
    def read(self, timeout_s: float = 1.0) -> Frame: ...

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> SourceBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_size(self, image: np.ndarray) -> None:
        if image is None or not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise CorruptFrameError(f"{self.name}: the camera returned something that is not an image")
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise CorruptFrameError(f"{self.name}: frame has an unusable shape {image.shape}")
        if self.expected_size is not None:
            w, h = self.expected_size
            if (image.shape[1], image.shape[0]) != (w, h):
                raise FrameSizeError(
                    f"{self.name}: frames are {image.shape[1]}x{image.shape[0]} but the camera "
                    f"is configured as {w}x{h} (check camera.width_px/height_px or the calibration)"
                )
