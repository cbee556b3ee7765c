"""What MJPEG transport costs the control path (printed by `ibvs bench`, never pass/fail).

Renders the stand-in's camera at poses of a descent from 3 m to 1 m over the default pattern
(tilted by up to 10 degrees, sensor noise on), sends each frame through the frame protocol's
JPEG codec at several qualities, and runs the companion's tracker (full-frame acquisition) on
the raw and on the decoded frame. Per quality: the RMS difference between the raw and the
decoded centroids, the decoded centroids' RMS error against the renderer's true area
centroids (the raw frames' own error alongside), the JPEG's size and the encode and decode
times at 640x480 on one OpenCV thread.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from companion.io.jpeg_codec import decode_jpeg
from companion.vision.config import VisionConfig
from companion.vision.tracker import BlobTracker

QUALITIES = (70, 80, 85, 95)


def _descent(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses from above the start offset to 1 m above the pattern, tilting as in flight."""
    start, goal = np.array([0.4, 0.3, -3.0]), np.array([0.0, 0.0, -1.0])
    poses = []
    for i in range(n):
        s = i / max(n - 1, 1)
        tilt = np.radians(10.0) * np.array([math.sin(7.0 * s), math.cos(5.0 * s), 0.0])
        poses.append((start + (goal - start) * s,
                      np.roll(Rotation.from_rotvec(tilt).as_quat(), 1)))
    return poses


def _centroids(tracker: BlobTracker, image: np.ndarray) -> np.ndarray:
    tracker.reset()  # each frame measured from scratch: no tracking state shared
    return tracker.update(image, 0.0).centroids_px()


def _rms(d: np.ndarray) -> float:
    d = d[np.all(np.isfinite(d), axis=1)]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1)))) if len(d) else math.nan


def bench_jpeg_transport(n_poses: int = 24, seed: int = 0) -> dict:
    """{"q70": {...}, ...}: centroid_rms_vs_raw_px, centroid_rms_vs_truth_px, raw frames'
    raw_rms_vs_truth_px, kbytes_median, encode_median_ms, decode_median_ms, found (targets
    found in the decoded frames / in the raw ones)."""
    # the stand-in's camera and encoder make the frames, as in a flight
    from sim.camera.frame_encoder import encode_jpeg
    from sim.camera.renderer import CameraRenderer
    from sim.config import load_sim_config

    cfg = load_sim_config()
    cam, targets = cfg.camera, cfg.targets
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        renderer = CameraRenderer(cam, targets, np.random.default_rng(seed),
                                  cfg.frames.noise_std)
        tracker = BlobTracker(targets, VisionConfig(), cam.width_px, cam.height_px)
        frames, truth, raw = [], [], []
        for position, quat in _descent(n_poses):
            image = renderer.render(position, quat)
            frames.append(image)
            truth.append([v.centroid_px if v.centroid_px is not None else (math.nan,) * 2
                          for v in renderer.last_projections])
            raw.append(_centroids(tracker, image))
        truth_a, raw_a = np.asarray(truth, float), np.asarray(raw, float)
        out: dict = {}
        for quality in QUALITIES:
            sizes, enc, dec, got = [], [], [], []
            for image in frames:
                t0 = time.perf_counter()
                jpeg = encode_jpeg(image, quality)
                assert jpeg is not None, "OpenCV encodes every rendered frame"
                t1 = time.perf_counter()
                decoded = decode_jpeg(jpeg, cam.width_px, cam.height_px)
                t2 = time.perf_counter()
                sizes.append(len(jpeg))
                enc.append(t1 - t0)
                dec.append(t2 - t1)
                got.append(_centroids(tracker, decoded))
            got_a = np.asarray(got, float)
            out[f"q{quality}"] = {
                "centroid_rms_vs_raw_px": round(_rms((got_a - raw_a).reshape(-1, 2)), 4),
                "centroid_rms_vs_truth_px": round(_rms((got_a - truth_a).reshape(-1, 2)), 4),
                "raw_rms_vs_truth_px": round(_rms((raw_a - truth_a).reshape(-1, 2)), 4),
                "kbytes_median": round(float(np.median(sizes)) / 1024, 1),
                "encode_median_ms": round(float(np.median(enc)) * 1e3, 3),
                "decode_median_ms": round(float(np.median(dec)) * 1e3, 3),
                "found": f"{int(np.isfinite(got_a[..., 0]).sum())}/"
                         f"{int(np.isfinite(raw_a[..., 0]).sum())}",
            }
        return out
    finally:
        cv2.setNumThreads(threads)


if __name__ == "__main__":  # pragma: no cover - a manual run
    for name, figures in bench_jpeg_transport().items():
        print(name, figures)
