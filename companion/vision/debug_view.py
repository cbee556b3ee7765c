"""The debug view: a frame with the vision's detections drawn on it, for people to watch.

`draw_detections` is pure (it draws on a copy); `DebugRecorder` writes annotated frames to a
video file with cv2.VideoWriter; `DebugView` combines the live view (the same MJPEG-over-HTTP
server as the stand-in's camera view, `companion.io.mjpeg`, on 127.0.0.1:8091 by default) and
an optional recording, and draws a frame only when someone watches, a recording runs, or the
snapshot is due (about once a second), so an unwatched view costs nothing per frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from companion.vision.detector import FrameError, validate_frame
from companion.vision.tracker import Detections

_FOUND = (60, 230, 60)  # BGR
_MISSING = (40, 40, 255)
_WINDOW = (200, 200, 0)
_TEXT = (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _colour(bgr: tuple[int, int, int], channel_order: str) -> tuple[int, int, int]:
    return bgr if channel_order == "bgr" else (bgr[2], bgr[1], bgr[0])


def _label(img: np.ndarray, text: str, org: tuple[int, int], colour, scale: float = 0.4) -> None:
    # A dark outline keeps the text readable on any background.
    cv2.putText(img, text, org, _FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, colour, 1, cv2.LINE_AA)


def draw_detections(frame: np.ndarray, detections: Detections, *, status: str = "",
                    channel_order: str = "bgr", show_windows: bool = True) -> np.ndarray:
    """A copy of `frame` with markers, names, search windows, missing targets and a status
    line (frame index, targets found, and `status`, e.g. timing or the service state)."""
    img = validate_frame(frame).copy()
    h, w = img.shape[:2]
    found_c, missing_c = _colour(_FOUND, channel_order), _colour(_MISSING, channel_order)
    window_c, text_c = _colour(_WINDOW, channel_order), _colour(_TEXT, channel_order)
    for t in detections.targets:
        if show_windows and t.window is not None:
            x0, y0, x1, y1 = t.window
            cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), window_c if t.found else missing_c, 1)
            if not t.found:
                _label(img, f"{t.name}?", (x0, max(y0 - 3, 26)), missing_c)
        if t.found:
            # Sub-pixel marker: 4 fractional bits of position.
            cx, cy = int(round(t.x_px * 16)), int(round(t.y_px * 16))
            r = max(3.0, math.sqrt(t.area_px2 / math.pi) + 2.0)
            cv2.circle(img, (cx, cy), int(r * 16), found_c, 1, cv2.LINE_AA, 4)
            cv2.drawMarker(img, (int(round(t.x_px)), int(round(t.y_px))), found_c,
                           cv2.MARKER_CROSS, 7, 1)
            _label(img, f"{t.name} {t.confidence:.2f}", (int(t.x_px + r + 2), int(t.y_px - r)),
                   text_c)
    missing = [t for t in detections.targets if not t.found]
    line = f"#{detections.frame_index} {detections.n_found}/{len(detections.targets)} found"
    if detections.full_frame_search:
        line += " (full-frame search)"
    if not detections.usable:
        line += " NOT USABLE"
    if status:
        line += f" | {status}"
    cv2.rectangle(img, (0, 0), (w - 1, 16), (0, 0, 0), -1)
    _label(img, line, (4, 12), text_c if detections.usable else missing_c)
    for i, t in enumerate(missing):
        _label(img, f"MISSING {t.name}: {t.reason}", (4, 30 + 14 * i), missing_c)
    return img


class DebugRecorder:
    """Writes annotated frames to a video file (MJPG in .avi by default: no codec surprises)."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int],
                 fourcc: str = "MJPG") -> None:
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"recording frame rate must be positive, got {fps!r}")
        self.path = Path(path)
        self.size = (int(size[0]), int(size[1]))
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc),
                                       float(fps), self.size)
        if not self._writer.isOpened():
            raise OSError(f"cannot open {self.path} for recording with codec {fourcc!r}")
        self.frames_written = 0

    def write(self, annotated: np.ndarray) -> None:
        img = validate_frame(annotated)
        if (img.shape[1], img.shape[0]) != self.size:
            raise FrameError(f"frame is {img.shape[1]}x{img.shape[0]}, the recording is "
                             f"{self.size[0]}x{self.size[1]}")
        self._writer.write(img)
        self.frames_written += 1

    def close(self) -> None:
        self._writer.release()

    def __enter__(self) -> DebugRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DebugView:
    """The companion's debug view: live MJPEG (loopback) and/or a recording.

    live_port: None disables the live view; 0 picks a free port (see `url`).
    record_path: a video file to record every frame to (None: no recording).
    """

    def __init__(self, *, live_port: int | None = None, record_path: str | Path | None = None,
                 fps: float = 25.0, size: tuple[int, int] | None = None,
                 channel_order: str = "bgr", snapshot_every: int = 25) -> None:
        from companion.io.mjpeg import MjpegServer

        self.channel_order = channel_order
        self.snapshot_every = max(1, int(snapshot_every))
        self._server = (MjpegServer(port=live_port, title="companion debug view")
                        if live_port is not None else None)
        self._record_path, self._fps, self._size = record_path, fps, size
        self._recorder: DebugRecorder | None = None
        self._count = 0
        self.drawn = 0  # frames annotated so far

    def start(self) -> DebugView:
        if self._server is not None:
            self._server.start()
        return self

    @property
    def url(self) -> str | None:
        return self._server.url if self._server is not None else None

    def update(self, frame: np.ndarray, detections: Detections, status: str = "") -> bool:
        """Offer one frame and its detections; returns whether it was drawn."""
        self._count += 1
        watched = self._server is not None and self._server.viewers > 0
        recording = self._record_path is not None
        snapshot = self._server is not None and self._count % self.snapshot_every == 1
        if not (watched or recording or snapshot):
            return False
        shown = draw_detections(frame, detections, status=status,
                                channel_order=self.channel_order)
        self.drawn += 1
        if self._server is not None:
            self._server.publish(shown)
        if recording:
            if self._recorder is None:
                size = self._size or (shown.shape[1], shown.shape[0])
                self._recorder = DebugRecorder(self._record_path, self._fps, size)
            self._recorder.write(shown)
        return True

    def close(self) -> None:
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None
        if self._server is not None:
            self._server.close()

    def __enter__(self) -> DebugView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
