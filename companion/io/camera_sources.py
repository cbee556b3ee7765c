"""Opening a camera by name: `open_source(...)` -> a `FrameSource`
(companion.io.frame_source, the one interface every source implements).

Sources, by the string (or int) naming them:

- `sim://HOST:PORT`: the stand-in's raw-frame stream (`companion.io.sim_source.SimSource`),
  frames stamped on the autopilot clock by the stand-in, filed by its tick records.
- a device index (`0`, `"0"`) or a V4L2 path (`/dev/video0`), an `rtsp://` / `http(s)://` URL,
  or a video file (`flight.mp4`, `file:///...`, replayed):
  `companion.io.capture_source.CaptureSource` (cv2.VideoCapture), stamped on arrival and
  mapped to the autopilot clock with the supplied `to_autopilot_s`. A camera (index or
  /dev path) takes `?fourcc=MJPG` to ask for a pixel format: `/dev/video0?fourcc=MJPG`.

Errors are `CameraSourceError` subclasses with messages that name the source: an unreadable
camera (CameraOpenError), a frame of the wrong size (FrameSizeError), a corrupt stream
(CorruptFrameError), the end of a replay (EndOfStream), no frame in time (SourceTimeout).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlparse

from companion.io.capture_source import CaptureSource, ToAutopilot, check_fourcc
from companion.io.frame_source import (
    FLAG_CLOCK_UNSYNCED,
    CameraOpenError,
    CameraSourceError,
    CorruptFrameError,
    EndOfStream,
    FrameSizeError,
    FrameSource,
    SourceTimeout,
)
from companion.io.sim_source import SimSource

__all__ = [
    "FLAG_CLOCK_UNSYNCED", "CameraOpenError", "CameraSourceError", "CaptureSource",
    "CorruptFrameError", "EndOfStream", "FrameSizeError", "FrameSource", "SimSource",
    "SourceTimeout", "open_source",
]


def open_source(
    source: int | str,
    *,
    expected_size: tuple[int, int] | None = None,
    to_autopilot_s: ToAutopilot | None = None,
    latency_ms: float = 0.0,
    connect_timeout_s: float = 5.0,
    replay_realtime: bool = False,
) -> FrameSource:
    """Open a camera by name: sim://host:port, a device index, /dev/videoN, a URL or a file.

    expected_size: (width, height) the config/calibration expects; other sizes are errors.
    to_autopilot_s: local monotonic seconds -> autopilot seconds (None result: not synced
        yet); cv2 sources only (sim:// frames are stamped by the stand-in).
    latency_ms: exposure-to-arrival latency of a cv2 camera, subtracted from its stamps.
    """
    if isinstance(source, bool) or not isinstance(source, (int, str)):
        raise CameraOpenError(f"camera source must be a URL, path or device index, got {source!r}")
    fourcc = None
    if isinstance(source, str) and _is_device(source.strip().partition("?")[0]):
        source, fourcc = _device_options(source.strip())
    if isinstance(source, int) or source.strip().isdigit():
        index = int(source)
        if index < 0:
            raise CameraOpenError(f"camera index must be >= 0, got {index}")
        device = f"/dev/video{index}"
        if sys.platform.startswith("linux") and not os.path.exists(device):
            raise CameraOpenError(
                f"camera {index}: no such device ({device} does not exist; is it plugged in?)"
            )
        return CaptureSource(
            index, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s, fourcc=fourcc,
        )
    text = source.strip()
    if not text:
        raise CameraOpenError("camera source is empty")
    parsed = urlparse(text)
    if parsed.scheme == "sim":
        if not parsed.hostname or parsed.port is None:
            raise CameraOpenError(f"{text}: a sim source needs a host and a port, e.g. sim://127.0.0.1:5610")
        return SimSource(parsed.hostname, parsed.port, expected_size=expected_size,
                         connect_timeout_s=connect_timeout_s)
    if parsed.scheme in ("rtsp", "rtsps", "http", "https", "rtmp", "udp", "tcp"):
        return CaptureSource(
            text, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s,
        )
    path = parsed.path if parsed.scheme == "file" else text
    if parsed.scheme not in ("", "file"):
        raise CameraOpenError(f"{text}: unknown camera source scheme {parsed.scheme!r}")
    if path.startswith("/dev/"):
        if not os.path.exists(path):
            raise CameraOpenError(f"camera {path}: no such device (is the camera plugged in?)")
        if not os.access(path, os.R_OK):
            raise CameraOpenError(f"camera {path}: permission denied (add the user to 'video')")
        return CaptureSource(
            path, is_file=False, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
            latency_ms=latency_ms, open_timeout_s=connect_timeout_s, fourcc=fourcc,
        )
    file = Path(path)
    if not file.is_file():
        raise CameraOpenError(f"camera {path}: no such video file")
    if not os.access(file, os.R_OK):
        raise CameraOpenError(f"camera {path}: not readable (permission denied)")
    return CaptureSource(
        str(file), is_file=True, expected_size=expected_size, to_autopilot_s=to_autopilot_s,
        latency_ms=latency_ms, replay_realtime=replay_realtime, open_timeout_s=connect_timeout_s,
    )


def _is_device(text: str) -> bool:
    return text.isdigit() or text.startswith("/dev/")


def _device_options(text: str) -> tuple[str, str | None]:
    """A camera name and its options: "/dev/video0?fourcc=MJPG" -> ("/dev/video0", "MJPG");
    CameraOpenError naming an unknown option or a bad value."""
    base, _, query = text.partition("?")
    options = parse_qs(query, keep_blank_values=True)
    unknown = sorted(set(options) - {"fourcc"})
    if unknown or (query and not options):
        raise CameraOpenError(f"{text}: unknown camera option {unknown or query!r} (known: "
                              "fourcc, e.g. /dev/video0?fourcc=MJPG)")
    if "fourcc" not in options:
        return base, None
    try:
        return base, check_fourcc(options["fourcc"][-1])
    except ValueError as exc:
        raise CameraOpenError(f"{text}: {exc}") from None
