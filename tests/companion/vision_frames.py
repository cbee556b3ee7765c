"""Synthetic test scenes for the vision tests (drawn with OpenCV, seeded).

The painting itself (exact-coverage discs and ellipses on a textured grey floor, lighting
gradient, gaussian noise) is `companion.vision.synthetic`, shared with the benchmark; this
module builds the scenes the tests need: the default pattern at a depth, moving sequences,
occlusions, distractor blobs of a target colour but the wrong size or shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import TargetsConfig, read_toml, validate
from companion.vision.synthetic import SyntheticBlob, pattern_blobs, render_frame, textured_floor

DEFAULT_TARGETS_FILE = "configs/targets_default.toml"
RED = (220, 40, 40)
FX_PX = 250.0  # the default camera's focal length (configs/camera_default.toml)


def default_targets() -> TargetsConfig:
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / DEFAULT_TARGETS_FILE
    return validate(TargetsConfig, read_toml(path)["targets"], str(path))


def truth(blobs: list[SyntheticBlob]) -> np.ndarray:
    """(n, 2) true area centroids (the ellipse centres) of the painted blobs."""
    return np.array([[b.x_px, b.y_px] for b in blobs])


@dataclass
class Scene:
    """A default-pattern scene at 640x480; `frame(k)` renders frame k of a sequence."""

    targets: TargetsConfig
    width: int = 640
    height: int = 480
    depth_m: float = 3.0
    noise_sigma: float = 3.0
    gradient: float = 0.0
    seed: int = 0
    hidden: set[str] = field(default_factory=set)  # targets not painted (occluded)
    extras: list[SyntheticBlob] = field(default_factory=list)  # distractors

    def __post_init__(self) -> None:
        self.floor = textured_floor(self.width, self.height, seed=self.seed + 101)

    def blobs(self, centre: tuple[float, float], yaw_deg: float = 0.0) -> list[SyntheticBlob]:
        return pattern_blobs(self.targets, centre, FX_PX / self.depth_m, yaw_deg)

    def render(self, centre: tuple[float, float], yaw_deg: float = 0.0, k: int = 0,
               hidden: set[str] | None = None) -> tuple[np.ndarray, list[SyntheticBlob]]:
        """(frame, all pattern blobs in target order, hidden ones included for reference)."""
        blobs = self.blobs(centre, yaw_deg)
        hide = self.hidden if hidden is None else hidden
        shown = [b for b, t in zip(blobs, self.targets.blobs, strict=True) if t.name not in hide]
        frame = render_frame(self.width, self.height, shown + list(self.extras),
                             seed=self.seed * 1000 + k, noise_sigma=self.noise_sigma,
                             gradient=self.gradient, floor=self.floor)
        return frame, blobs


def circular_path(k: int, centre=(320.0, 240.0), radius=(90.0, 60.0), period=40.0):
    """A smooth loop: the pattern centre at frame k (speed ~ 14 px/frame at the defaults)."""
    a = 2 * math.pi * k / period
    return centre[0] + radius[0] * math.sin(a), centre[1] + radius[1] * math.sin(2 * a) / 2
