"""How well the companion's vision measures the discs through a camera like a real one:
found, wrong associations and centroid error against the stand-in's truth (`ibvs bench`).

The stand-in's realistic camera (`[camera_realism]` of the stand-in's default config: motion
blur over the exposure, rolling shutter, defocus, vignetting, a lighting gradient, a warm
white balance, read and shot noise, a textured floor with look-alikes of the targets'
colours) renders short straight flights over the default pattern; each frame goes through
MJPEG at the stand-in's quality, is decoded as the companion decodes it and handed to the
companion's tracker. The truth is each disc's exposure-averaged area centroid from the
stand-in's own lens and outlines (what a perfect detector of a blurred disc measures).

Cases span the sweep's range: 0.9-4 m above the pattern, over it and 1.5 m off it, still and
at 1 and 2 m/s, with the attitude rocking as in flight. A frame is scored when every disc is
wholly in view and clear of the border (the detector refuses a disc touching it); a wrong
association counts in every frame. `per_defect` repeats a few cases on the ideal camera with
one defect at a time, and on the realistic one without it: which defect costs what.

Measurements, never pass/fail here; tests/companion/test_vision_realistic_camera.py holds the
requirement on a subset of the cases.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from companion.config import CameraConfig, TargetsConfig
from companion.vision.config import VisionConfig
from companion.vision.tracker import BlobTracker

# A detection farther than this from its disc's truth is another blob.
WRONG_ASSOCIATION_PX = 3.0
# Discs are scored apart below this radius (px): 0.4 px RMS is asked of them, 0.2 above.
SMALL_RADIUS_PX = 4.0
# A disc is "clear of the border" when its centroid is this many px beyond its radius from
# every edge (the detector's support margin, 2 px, plus defocus and blur).
BORDER_CLEARANCE_PX = 4.0
FRAME_RATE_HZ = 25.0
POSE_RATE_HZ = 400.0  # the stand-in's physics rate: the pose track's samples


@dataclass(frozen=True)
class Case:
    height_m: float
    offset_m: float  # horizontal distance of the flight's middle from the pattern centre
    speed_m_s: float
    frames: int = 25

    @property
    def label(self) -> str:
        return f"{self.height_m:g} m, {self.offset_m:g} m off, {self.speed_m_s:g} m/s"


SWEEP_CASES = tuple(Case(h, o, v) for h, o, v in itertools.product(
    (0.9, 1.5, 2.5, 4.0), (0.0, 1.5), (0.0, 1.0, 2.0)))
DEFECT_CASES = tuple(Case(h, 0.0, v) for h, v in itertools.product((1.0, 2.5, 4.0), (1.0, 2.0)))


@dataclass
class Tally:
    frames_scored: int = 0
    discs_shown: int = 0
    discs_found: int = 0
    wrong: int = 0
    large: list[float] | None = None
    small: list[float] | None = None

    def __post_init__(self) -> None:
        self.large = [] if self.large is None else self.large
        self.small = [] if self.small is None else self.small

    def add(self, other: Tally) -> None:
        self.frames_scored += other.frames_scored
        self.discs_shown += other.discs_shown
        self.discs_found += other.discs_found
        self.wrong += other.wrong
        self.large += other.large
        self.small += other.small

    def figures(self) -> dict:
        def rms(errors: list[float]) -> float | None:
            return round(float(np.sqrt(np.mean(np.square(errors)))), 3) if errors else None

        return {"frames": self.frames_scored,
                "found_pct": (round(100.0 * self.discs_found / self.discs_shown, 2)
                              if self.discs_shown else None),
                "wrong_associations": self.wrong,
                "rms_px_r_ge_4": rms(self.large), "n_r_ge_4": len(self.large),
                "rms_px_r_lt_4": rms(self.small), "n_r_lt_4": len(self.small),
                "max_px": round(max(self.large + self.small), 3)
                if self.large or self.small else None}


def _quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> NED quaternion [w, x, y, z] of Z-Y-X Euler angles (docs/CONVENTIONS.md)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _track(case: Case, rng: np.random.Generator):
    """The case's pose track: a straight line at constant height and speed in a random
    direction, through a point `offset_m` from the pattern, the attitude rocking by a few
    degrees at about 1 Hz and turning at 10 deg/s (rotation blur and rolling-shutter skew)."""
    from sim.camera.pose_track import PoseTrack

    duration = case.frames / FRAME_RATE_HZ
    heading = rng.uniform(-math.pi, math.pi)
    bearing = rng.uniform(-math.pi, math.pi)
    mid = case.offset_m * np.array([math.cos(bearing), math.sin(bearing)])
    direction = np.array([math.cos(heading), math.sin(heading)])
    phase = rng.uniform(0, 2 * math.pi, 2)
    track = PoseTrack(capacity=int((duration + 0.2) * POSE_RATE_HZ) + 2)
    for t in np.arange(-0.1, duration + 0.1, 1.0 / POSE_RATE_HZ):
        xy = mid + direction * case.speed_m_s * (t - duration / 2)
        roll = math.radians(4.0) * math.sin(2 * math.pi * 0.9 * t + phase[0])
        pitch = math.radians(4.0) * math.sin(2 * math.pi * 1.1 * t + phase[1])
        track.add(float(t), [xy[0], xy[1], -case.height_m],
                  _quat(roll, pitch, heading + math.radians(10.0) * t))
    return track


def _scored(truths, width: int, height: int) -> bool:
    for d in truths:
        if d.centroid_px is None or d.visible_fraction < 0.999:
            return False
        x, y = d.centroid_px
        clear = d.radius_px + BORDER_CLEARANCE_PX
        if not (clear <= x <= width - 1 - clear and clear <= y <= height - 1 - clear):
            return False
    return True


def fly_case(case: Case, camera: CameraConfig, targets: TargetsConfig, realism,
             jpeg_quality: int | None, seed: int = 0, vision: VisionConfig | None = None
             ) -> Tally:
    """One case through the stand-in's realistic camera, MJPEG and the companion's tracker."""
    import cv2

    from sim.camera.realistic_renderer import RealisticRenderer

    rng = np.random.default_rng(seed)
    renderer = RealisticRenderer(camera, targets, realism, np.random.default_rng(rng.integers(1 << 31)))
    track = _track(case, rng)
    tracker = BlobTracker(targets, vision or VisionConfig(), camera.width_px, camera.height_px)
    tally = Tally()
    for k in range(case.frames):
        mid = (k + 0.5) / FRAME_RATE_HZ
        frame = renderer.render(track, mid)
        image = frame.image
        if jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        found = tracker.update(image, mid).centroids_px()
        scored = _scored(frame.truths, camera.width_px, camera.height_px)
        tally.frames_scored += scored
        for i, truth in enumerate(frame.truths):
            seen = bool(np.all(np.isfinite(found[i])))
            if truth.centroid_px is None:
                tally.wrong += seen  # a target out of view cannot be found
                continue
            error = float(np.hypot(*(found[i] - truth.centroid_px))) if seen else math.nan
            if seen and error > WRONG_ASSOCIATION_PX:
                tally.wrong += 1
                continue
            if not scored:
                continue
            tally.discs_shown += 1
            if seen:
                tally.discs_found += 1
                (tally.large if truth.radius_px >= SMALL_RADIUS_PX else tally.small).append(error)
    return tally


def _world():
    from sim.config import load_sim_config

    cfg = load_sim_config()
    quality = cfg.frames.jpeg_quality if cfg.frames.encoding == "mjpeg" else None
    return cfg.camera, cfg.targets, cfg.camera_realism, quality


def measure_cases(cases: Iterable[Case], realism=None, jpeg_quality: int | None = -1,
                  seed: int = 0) -> tuple[Tally, dict[str, dict]]:
    """The cases flown through the stand-in's default camera (or `realism`, `jpeg_quality`;
    -1: the default's, None: raw frames): the total and each case's figures."""
    camera, targets, default_realism, default_quality = _world()
    realism = default_realism if realism is None else realism
    quality = default_quality if jpeg_quality == -1 else jpeg_quality
    total, by_case = Tally(), {}
    for i, case in enumerate(cases):
        tally = fly_case(case, camera, targets, realism, quality, seed=seed + i)
        by_case[case.label] = tally.figures()
        total.add(tally)
    return total, by_case


# Each defect, as the realism keys that switch it off (and the ideal camera's values).
DEFECTS: dict[str, dict] = {
    "motion blur": {"exposure_ms": 0.0},
    "rolling shutter": {"line_time_us": 0.0},
    "defocus": {"defocus_px": 0.0},
    "vignetting + gradient": {"vignette": 0.0, "gradient": 0.0},
    "white balance": {"white_balance_rgb": [1.0, 1.0, 1.0]},
    "sensor noise": {"read_noise_dn": 0.0, "shot_noise_dn": 0.0},
    "textured floor": {"floor": "plain"},
    "look-alikes": {"distractors": []},
}


def _ideal(realism):
    off: dict = {}
    for keys in DEFECTS.values():
        off.update(keys)
    return realism.model_copy(update=off)


def per_defect(cases: Sequence[Case] = DEFECT_CASES, seed: int = 0) -> dict[str, dict]:
    """{defect: {"alone": figures on the ideal camera with only it, "without": figures on the
    realistic camera without it}}, plus "MJPEG" (the same for compression)."""
    _, _, realism, quality = _world()
    ideal = _ideal(realism)
    out: dict[str, dict] = {}
    for name, keys in DEFECTS.items():
        alone = ideal.model_copy(update={k: getattr(realism, k) for k in keys})
        out[name] = {
            "alone": measure_cases(cases, alone, None, seed)[0].figures(),
            "without": measure_cases(cases, realism.model_copy(update=keys), quality,
                                     seed)[0].figures()}
    out["MJPEG"] = {"alone": measure_cases(cases, ideal, quality, seed)[0].figures(),
                    "without": measure_cases(cases, realism, None, seed)[0].figures()}
    out["ideal camera, raw"] = {"alone": measure_cases(cases, ideal, None, seed)[0].figures()}
    return out


def bench_vision_accuracy() -> dict:
    """The figures `ibvs bench` prints: the sweep's cases on the realistic camera (total and
    per case) and the per-defect table."""
    total, by_case = measure_cases(SWEEP_CASES)
    return {"realistic camera, sweep cases": total.figures(), "per case": by_case,
            "per defect": per_defect()}
