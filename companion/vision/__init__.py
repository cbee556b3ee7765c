"""The companion's vision: coloured blob detection, tracking and the debug view.

Public API: `BlobTracker` (per-frame `update(frame, t_s) -> Detections`), `BlobDetector`,
`VisionConfig` (the `[vision]` table), `validate_frame` / `FrameError`; the debug view
(`draw_detections`, `DebugView`, `DebugRecorder`) is in `companion.vision.debug_view` and the
timing in `companion.vision.bench` (imported on demand: they are not on the control path).
"""

from companion.vision.config import VisionConfig
from companion.vision.detector import Blob, BlobDetector, FrameError, VisionError, validate_frame
from companion.vision.tracker import BlobTracker, Detections, TargetDetection

__all__ = [
    "Blob",
    "BlobDetector",
    "BlobTracker",
    "Detections",
    "FrameError",
    "TargetDetection",
    "VisionConfig",
    "VisionError",
    "validate_frame",
]
