"""Timing of the vision (detect + track) on realistic synthetic frames; prints nothing.

`bench_vision()` returns the figures `ibvs bench` prints: median and p99 milliseconds per frame
of `BlobTracker.update` at 640x480 and 1280x720, on one OpenCV thread, for a flight that
descends from 3 m to 1 m over the default pattern while drifting sideways (blobs grow from
~5 to ~15 px radius at 640x480, the large end being the costly one), with sensor noise, a
textured floor and a lighting gradient; and the cost of a full-frame (re)acquisition.
Timing only: never pass/fail.
"""

from __future__ import annotations

import math
import time
from typing import Any

import cv2
import numpy as np

from companion.config import TargetsConfig
from companion.vision.config import VisionConfig
from companion.vision.detector import colour_specs
from companion.vision.synthetic import pattern_blobs, render_frame, textured_floor
from companion.vision.tracker import BlobTracker

_DEFAULT_TARGETS = {
    "blobs": [
        {"name": "red", "x_m": 0.25, "y_m": 0.0, "radius_m": 0.06, "rgb": [220, 40, 40]},
        {"name": "green", "x_m": 0.0, "y_m": 0.25, "radius_m": 0.06, "rgb": [40, 190, 60]},
        {"name": "blue", "x_m": -0.25, "y_m": 0.0, "radius_m": 0.06, "rgb": [40, 70, 220]},
        {"name": "yellow", "x_m": 0.0, "y_m": -0.25, "radius_m": 0.06, "rgb": [230, 210, 40]},
    ]
}


def _frames(targets: TargetsConfig, width: int, height: int, n: int, seed: int):
    """A descending, drifting flight at 25 Hz. Sensor noise (3 grey levels) comes from one
    seeded bank read at random offsets, added with saturating uint8 arithmetic (fast)."""
    fx = 250.0 * width / 640.0  # the default camera's field of view at this resolution
    floor = textured_floor(width, height, seed=seed)
    rng = np.random.default_rng(seed)
    size = width * height * 3
    bank = np.rint(rng.normal(0.0, 3.0, size + 65536))
    positive = np.clip(bank, 0, 255).astype(np.uint8)
    negative = np.clip(-bank, 0, 255).astype(np.uint8)
    out = []
    for k in range(n):
        s = k / max(n - 1, 1)
        depth = 3.0 - 2.0 * s
        centre = (width / 2 + 0.12 * width * math.sin(4 * s), height / 2 + 0.1 * height * s)
        blobs = pattern_blobs(targets, centre, fx / depth, yaw_deg=20.0 * s)
        frame = render_frame(width, height, blobs, noise_sigma=0.0, gradient=0.15, floor=floor)
        offset = int(rng.integers(0, 65536))
        cv2.add(frame, positive[offset:offset + size].reshape(frame.shape), dst=frame)
        cv2.subtract(frame, negative[offset:offset + size].reshape(frame.shape), dst=frame)
        out.append(frame)
    return out


def _stats(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def bench_vision(n_frames: int = 120, repeats: int = 2, seed: int = 1,
                 targets: TargetsConfig | None = None, vision: VisionConfig | None = None
                 ) -> dict[str, dict[str, float]]:
    """{"640x480": {...}, "1280x720": {...}}, each with track_median_ms, track_p99_ms (steady
    tracking, per frame), acquire_median_ms, acquire_p99_ms (full-frame search from scratch),
    and frames (how many were timed)."""
    targets = targets or TargetsConfig.model_validate(_DEFAULT_TARGETS)
    vision = vision or VisionConfig()
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the budget is for one core
    results: dict[str, dict[str, float]] = {}
    try:
        for width, height in ((640, 480), (1280, 720)):
            frames = _frames(targets, width, height, n_frames, seed)
            tracker = BlobTracker(targets, vision, width, height)
            track, acquire = [], []
            for r in range(repeats):
                tracker.reset()
                tracker.update(frames[0], 0.0)
                for k, frame in enumerate(frames[1:], start=1):
                    t0 = time.perf_counter()
                    tracker.update(frame, (r * n_frames + k) * 0.04)
                    track.append(time.perf_counter() - t0)
            for frame in frames[:: max(1, n_frames // 40)]:
                tracker.reset()
                t0 = time.perf_counter()
                tracker.update(frame, 0.0)
                acquire.append(time.perf_counter() - t0)
            t, a = _stats(track), _stats(acquire)
            results[f"{width}x{height}"] = {
                "track_median_ms": t["median_ms"], "track_p99_ms": t["p99_ms"],
                "acquire_median_ms": a["median_ms"], "acquire_p99_ms": a["p99_ms"],
                "frames": len(track),
            }
    finally:
        cv2.setNumThreads(threads)
    return results


class TextbookPipeline:
    """The full-frame pipeline as a textbook writes it, on the same colour ranges as the
    tracker: the frame to HSV, per target inRange (twice for a hue range that wraps),
    a morphological opening, connected components with their statistics, the largest
    component's centroid."""

    def __init__(self, targets: TargetsConfig, vision: VisionConfig) -> None:
        self.specs = colour_specs(targets, vision)
        self.to_hsv = (cv2.COLOR_BGR2HSV_FULL if vision.channel_order == "bgr"
                       else cv2.COLOR_RGB2HSV_FULL)
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

    def centroids(self, frame: np.ndarray) -> dict[str, tuple[float, float] | None]:
        hsv = cv2.cvtColor(frame, self.to_hsv)
        out: dict[str, tuple[float, float] | None] = {}
        for spec in self.specs:
            mask = None
            for lo, hi in spec.hue_ranges():
                part = cv2.inRange(hsv, (lo, spec.sat_min, spec.val_min), (hi, 255, 255))
                mask = part if mask is None else cv2.bitwise_or(mask, part)
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self.kernel)
            n, _labels, stats, centres = cv2.connectedComponentsWithStats(mask)
            if n < 2:
                out[spec.name] = None
                continue
            best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            out[spec.name] = (float(centres[best, 0]), float(centres[best, 1]))
        return out


def bench_tracking_vs_full_frame(n_frames: int = 120, seed: int = 1) -> dict[str, Any]:
    """Steady tracking of the four discs against `TextbookPipeline` on the same frames,
    timed interleaved per frame on one OpenCV thread: {"640x480": {...}, "1280x720": {...}},
    each with track_median_ms, textbook_median_ms, ratio (target <= 0.2) and the largest
    distance between the two centroids of a disc (px; the textbook's is the hard mask's
    centroid, the tracker's the coverage-weighted one: they differ by a fraction of a
    pixel)."""
    targets = TargetsConfig.model_validate(_DEFAULT_TARGETS)
    vision = VisionConfig()
    textbook = TextbookPipeline(targets, vision)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    results: dict[str, Any] = {}
    try:
        for width, height in ((640, 480), (1280, 720)):
            frames = _frames(targets, width, height, n_frames, seed)
            tracker = BlobTracker(targets, vision, width, height)
            tracker.update(frames[0], 0.0)
            ours, ref, worst = [], [], 0.0
            for k, frame in enumerate(frames[1:], start=1):
                t0 = time.perf_counter()
                det = tracker.update(frame, k * 0.04)
                t1 = time.perf_counter()
                found = textbook.centroids(frame)
                t2 = time.perf_counter()
                ours.append(t1 - t0)
                ref.append(t2 - t1)
                for d in det.targets:
                    c = found.get(d.name)
                    if d.found and c is not None:
                        worst = max(worst, math.hypot(d.x_px - c[0], d.y_px - c[1]))
            o, r = float(np.median(ours)) * 1e3, float(np.median(ref)) * 1e3
            results[f"{width}x{height}"] = {
                "track_median_ms": round(o, 3), "textbook_median_ms": round(r, 3),
                "ratio": round(o / r, 3) if r > 0 else math.nan,
                "max_centroid_difference_px": round(worst, 3), "frames": len(ours)}
    finally:
        cv2.setNumThreads(threads)
    return results


if __name__ == "__main__":  # pragma: no cover - a manual run
    for size, figures in bench_vision().items():
        print(size, figures)
    for size, figures in bench_tracking_vs_full_frame().items():
        print(size, figures)
