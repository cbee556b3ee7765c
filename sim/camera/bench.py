"""Rendering-cost benchmark of the stand-in's camera (printed by `ibvs bench`, never pass/fail).

Renders a flight-like sequence (from the paper's start pose towards the goal, tilting by up to
10 degrees) with noise and distortion on, and reports the median and 99th percentile per frame
for the default fisheye at 640x480, the same lens scaled to 1280x720, and a distorted wide
pinhole at 640x480: the ideal camera. Then the realistic camera (`[camera_realism]` defaults,
frames of 25 Hz along the same path, poses sampled every 2.5 ms as the physics does), and the
same with one defect off at a time: what each costs. Single-threaded OpenCV, as on one core
of the stand-in's machine.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate
from sim.camera.pose_track import PoseTrack
from sim.camera.renderer import CameraRenderer


def _default_camera() -> CameraConfig:
    return validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"])


def _default_targets() -> TargetsConfig:
    return validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])


def _scaled(cam: CameraConfig, width: int, height: int) -> CameraConfig:
    """The same lens on a larger sensor: focal lengths scale with the width."""
    k = width / cam.width_px
    return cam.model_copy(
        update={
            "width_px": width, "height_px": height, "fx_px": cam.fx_px * k,
            "fy_px": cam.fy_px * k, "cx_px": (width - 1) / 2, "cy_px": (height - 1) / 2,
        }
    )


def _wide_pinhole() -> CameraConfig:
    # About 120 degrees horizontal with barrel distortion: a typical wide board camera.
    return CameraConfig(
        model="pinhole", fx_px=190.0, fy_px=190.0, distortion=[-0.28, 0.07, 0.0, 0.0, -0.008]
    )


def _pose_at(s: float) -> tuple[np.ndarray, np.ndarray]:
    """The path's pose at s in [0, 1]: position NED and attitude [w, x, y, z]."""
    start, goal = np.array([2.0, 1.5, -3.0]), np.array([0.0, 0.0, -1.0])
    pos = start + (goal - start) * (1 - math.cos(math.pi * s)) / 2
    tilt = np.radians(10.0) * np.array([math.sin(7.0 * s), math.cos(5.0 * s), 0.0])
    return pos, np.roll(Rotation.from_rotvec(tilt).as_quat(), 1)


def _poses(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    return [_pose_at(i / max(n - 1, 1)) for i in range(n)]


# Realistic frames: the path flown in this long (about the demo's approach), 25 Hz frames.
_PATH_S = 4.0
_FRAME_S = 0.04
_PHYSICS_S = 0.0025


def _tracks(n: int) -> list[tuple[PoseTrack, float]]:
    """(track of the physics samples around the exposure, its middle time) per frame."""
    out = []
    for i in range(n):
        mid = i * _PATH_S / max(n - 1, 1)
        track = PoseTrack()
        for k in range(-8, 9):  # +-20 ms: the exposure and the rolling readout
            t = mid + k * _PHYSICS_S
            track.add(t, *_pose_at(min(max(t / _PATH_S, 0.0), 1.0)))
        out.append((track, mid))
    return out


# One defect off at a time: the `[camera_realism]` keys that switch it off.
DEFECTS_OFF = {
    "exposure": {"exposure_ms": 0.0},
    "rolling_shutter": {"line_time_us": 0.0},
    "floor_texture": {"floor": "plain", "distractors": []},
    "defocus": {"defocus_px": 0.0},
    "noise": {"read_noise_dn": 0.0, "shot_noise_dn": 0.0},
}


def bench_realistic(n_frames: int = 200, repeats: int = 2, seed: int = 0) -> dict:
    """Median / p99 ms per realistic frame (default fisheye 640x480), and the median with each
    defect off; also the median sub-exposure count."""
    from sim.camera.realistic_renderer import RealisticRenderer
    from sim.config import CameraRealismConfig

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cam, targets = _default_camera(), _default_targets()
        tracks = _tracks(n_frames)
        out: dict = {}
        cases = {"realistic": {}, **{f"realistic_no_{k}": v for k, v in DEFECTS_OFF.items()}}
        for name, off in cases.items():
            realism = CameraRealismConfig(**off)
            renderer = RealisticRenderer(cam, targets, realism, np.random.default_rng(seed))
            for track, mid in tracks[:10]:
                renderer.render(track, mid)
            times, subframes = [], []
            for _ in range(repeats):
                for track, mid in tracks:
                    t0 = time.perf_counter()
                    frame = renderer.render(track, mid)
                    times.append(time.perf_counter() - t0)
                    subframes.append(frame.subframes)
            ms = np.array(times) * 1e3
            out[f"render_{name}_640x480_median_ms"] = round(float(np.median(ms)), 3)
            if name == "realistic":
                out["render_realistic_640x480_p99_ms"] = round(float(np.percentile(ms, 99)), 3)
                out["realistic_subexposures_median"] = float(np.median(subframes))
        return out
    finally:
        cv2.setNumThreads(threads)


def _time_renderer(renderer: CameraRenderer, poses, repeats: int) -> tuple[float, float]:
    for pos, q in poses[:20]:  # warm caches and allocators
        renderer.render(pos, q)
    times = []
    for _ in range(repeats):
        for pos, q in poses:
            t0 = time.perf_counter()
            renderer.render(pos, q)
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 99))


def bench_render(n_poses: int = 200, repeats: int = 2, seed: int = 0) -> dict:
    """Median / p99 render time in ms per frame, noise and distortion on, one thread."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        targets = _default_targets()
        cam = _default_camera()
        poses = _poses(n_poses)
        cases = {
            "render_fisheye_640x480": cam,
            "render_fisheye_1280x720": _scaled(cam, 1280, 720),
            "render_pinhole_640x480": _wide_pinhole(),
        }
        out: dict = {}
        for name, cfg in cases.items():
            renderer = CameraRenderer(cfg, targets, np.random.default_rng(seed), noise_std=2.0)
            median, p99 = _time_renderer(renderer, poses, repeats)
            out[f"{name}_median_ms"] = round(median, 3)
            out[f"{name}_p99_ms"] = round(p99, 3)
        out["frames_per_case"] = n_poses * repeats
        return out
    finally:
        cv2.setNumThreads(threads)


def bench_frame_transport(n_frames: int = 100) -> dict:
    """Raw-frame delivery over loopback at 640x480: publish() cost in the stand-in's loop and
    publish-to-read latency in a companion SimSource (median / p99 ms)."""
    from companion.io.camera_sources import open_source
    from sim.camera.frame_server import FrameServer

    images = [np.full((480, 640, 3), i % 256, np.uint8) for i in range(8)]
    publish_ms, latency_ms = [], []
    with FrameServer(port=0) as server, open_source(server.url) as source:
        deadline = time.monotonic() + 5.0
        while server.clients < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(n_frames):
            t0 = time.perf_counter()
            server.publish(images[i % len(images)], exposure_us=i)
            t1 = time.perf_counter()
            source.read(timeout_s=5.0)
            t2 = time.perf_counter()
            publish_ms.append((t1 - t0) * 1e3)
            latency_ms.append((t2 - t0) * 1e3)
    return {
        "publish_640x480_median_ms": round(float(np.median(publish_ms)), 3),
        "publish_640x480_p99_ms": round(float(np.percentile(publish_ms, 99)), 3),
        "delivery_640x480_median_ms": round(float(np.median(latency_ms)), 3),
        "delivery_640x480_p99_ms": round(float(np.percentile(latency_ms, 99)), 3),
    }


if __name__ == "__main__":  # pragma: no cover - manual use
    for key, value in {**bench_render(), **bench_realistic(),
                       **bench_frame_transport()}.items():
        print(f"{key}: {value}")
