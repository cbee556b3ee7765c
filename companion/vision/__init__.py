"""The companion's vision: coloured blob detection, tracking and the debug view.

Public API: `BlobTracker` (per-frame `update(frame, t_s) -> Detections`), `BlobDetector`,
`VisionConfig` (the `[vision]` table), `validate_frame` / `FrameError`, `draw_detections`.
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
