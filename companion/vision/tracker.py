"""Tracking the targets' blobs across frames.

Each target is searched in a window around its predicted position (constant velocity in
pixels), of its own colour only (association by colour = by name). A blob is accepted when it
passes the detector's gates, lies within the jump gate of the prediction and its area is
consistent with the previous frame's. A target not found in its window, or not yet tracked, is
searched in the whole frame, where a candidate must also agree in size and position with the
other targets found (so a stray blob of the right colour elsewhere is not taken for a lost
target). Every frame yields a `Detections`: each target found (sub-pixel centroid, area,
confidence) or missing (with the reason), and whether the frame shows the targets required.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import CameraConfig, ConfigError, TargetsConfig
from companion.vision.config import VisionConfig
from companion.vision.detector import (
    Blob,
    BlobDetector,
    FrameError,
    Rect,
    VisionError,
    validate_frame,
    window_around,
)
from companion.vision.pattern_fit import MAX_CANDIDATES, Assignment, Candidate, best_assignment


@dataclass(frozen=True)
class TargetDetection:
    """One target in one frame: found with a centroid, or missing with the reason."""

    name: str
    found: bool
    x_px: float = math.nan
    y_px: float = math.nan
    area_px2: float = 0.0
    confidence: float = 0.0
    source: str = "none"  # "window" (tracked), "full" (full-frame search) or "none"
    reason: str = ""  # why it is missing (empty when found)
    window: Rect | None = None  # the search window used this frame, if any
    aspect: float | None = None  # the blob's axis ratio (None: too small to measure)

    @property
    def centroid_px(self) -> tuple[float, float] | None:
        return (self.x_px, self.y_px) if self.found else None


@dataclass(frozen=True)
class Detections:
    """The vision output for one frame, targets in configuration order."""

    targets: tuple[TargetDetection, ...]
    required: int  # how many targets a usable frame must show
    frame_index: int
    t_s: float | None = None
    full_frame_search: bool = False  # whether this frame needed a full-frame search

    @property
    def n_found(self) -> int:
        return sum(t.found for t in self.targets)

    @property
    def all_found(self) -> bool:
        """Every configured target was found."""
        return self.n_found == len(self.targets)

    @property
    def usable(self) -> bool:
        """At least `required` targets were found (vision.required_targets; default all)."""
        return self.n_found >= self.required

    @property
    def missing(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.targets if not t.found)

    def by_name(self, name: str) -> TargetDetection:
        for t in self.targets:
            if t.name == name:
                return t
        raise KeyError(f"no target named {name!r}")

    def centroids_px(self) -> np.ndarray:
        """(n, 2) array of (x, y) pixel centroids in configuration order; NaN rows if missing."""
        return np.array([[t.x_px, t.y_px] for t in self.targets], dtype=np.float64)

    def summary(self) -> str:
        head = f"{self.n_found}/{len(self.targets)} targets"
        if self.all_found:
            return head + " found"
        gone = "; ".join(f"{t.name}: {t.reason}" for t in self.targets if not t.found)
        return f"{head} found, missing {gone}"


# Targets a full-frame acquisition must see together (fewer when fewer are configured).
PICKS_TO_CONFIRM = 3


@dataclass
class _Track:
    x: float = math.nan
    y: float = math.nan
    vx: float = 0.0  # px per time unit (seconds when frames carry times, else frames)
    vy: float = 0.0
    area: float = 0.0
    t: float = 0.0
    misses: int = 0
    alive: bool = False

    @property
    def radius(self) -> float:
        return math.sqrt(max(self.area, 0.0) / math.pi)


@dataclass
class BlobTracker:
    """Stateful tracker: call `update(frame, t_s)` once per frame."""

    targets: TargetsConfig
    vision: VisionConfig = field(default_factory=VisionConfig)
    width_px: int | None = None
    height_px: int | None = None

    def __post_init__(self) -> None:
        self.detector = BlobDetector(self.targets, self.vision)
        self.names = [b.name for b in self.targets.blobs]
        n = len(self.names)
        req = self.vision.required_targets
        if req is not None and req > n:
            raise ConfigError(
                f"vision.required_targets is {req} but only {n} targets are configured")
        self.required = req if req is not None else n
        self._radius_m = {b.name: b.radius_m for b in self.targets.blobs}
        pts = self.targets.points_inertial()[:, :2]
        self._layout = {n: tuple(p) for n, p in zip(self.names, pts, strict=True)}
        spread = float(np.max(np.linalg.norm(pts[:, None] - pts[None, :], axis=2)))
        # Largest target-to-target distance in units of the smallest radius: bounds how far a
        # reacquired blob may be from the others (times vision.acquire_spread_factor).
        self._spread_radii = max(spread / min(self._radius_m.values()), 2.0)
        self.reset()

    @classmethod
    def from_configs(cls, targets: TargetsConfig, camera: CameraConfig,
                     vision: VisionConfig | None = None) -> BlobTracker:
        """A tracker for frames of the configured camera (only its image size is used)."""
        return cls(targets, vision or VisionConfig(), camera.width_px, camera.height_px)

    def reset(self) -> None:
        self._tracks = {n: _Track() for n in self.names}
        self._frame_index = -1

    # ------------------------------------------------------------------ per frame

    def update(self, frame: np.ndarray, t_s: float | None = None,
               predicted_px: np.ndarray | None = None) -> Detections:
        """Detect and track the targets in one frame (raises FrameError on a bad frame).

        t_s: the frame's exposure time (any clock, seconds); without it frames count as time
        units. predicted_px: optional (n, 2) predicted centroids in target order (e.g. the
        last centroids moved by the gyro's rotation since the last frame); rows of NaN, or
        None, fall back to the constant-velocity prediction.
        """
        frame = validate_frame(frame, self.width_px, self.height_px)
        H, W = frame.shape[:2]
        self._frame_index += 1
        t = float(t_s) if t_s is not None else float(self._frame_index)
        if not math.isfinite(t):
            raise FrameError(f"frame time is not finite: {t_s!r}")
        external = self._check_prediction(predicted_px)
        results: dict[str, TargetDetection] = {}
        windows: dict[str, Rect] = {}
        reasons: dict[str, str] = {}
        for i, name in enumerate(self.names):
            tr = self._tracks[name]
            if not tr.alive:
                reasons[name] = "not tracked yet"
                continue
            dt = max(t - tr.t, 0.0)  # a repeated or out-of-order time stamp predicts no motion
            px, py = tr.x + tr.vx * dt, tr.y + tr.vy * dt
            if external is not None and np.all(np.isfinite(external[i])):
                px, py = float(external[i, 0]), float(external[i, 1])
            if not (-tr.radius <= px < W + tr.radius and -tr.radius <= py < H + tr.radius):
                reasons[name] = "left the image"
                continue
            half = self._window_half(tr, dt)
            rect = window_around(px, py, half, W, H)
            windows[name] = rect
            blob, why = self._search_window(frame, name, rect, tr, (px, py))
            if blob is not None:
                results[name] = self._accept(name, blob, t, "window", rect)
            else:
                reasons[name] = why
        for name in self._misfits(results):
            del results[name]
            reasons[name] = "does not fit the pattern with the other targets"
        lost = [n for n in self.names if n not in results]
        full = bool(lost)
        if lost:
            found_blobs = {n: d for n, d in results.items()}
            picked, why_full = self._acquire(frame, lost, found_blobs)
            for name in lost:
                if name in picked:
                    results[name] = self._accept(name, picked[name], t, "full", windows.get(name))
                else:
                    reason = _missing_reason(reasons.get(name, ""), why_full.get(name, ""))
                    results[name] = TargetDetection(name, False, reason=reason,
                                                    window=windows.get(name))
                    self._miss(name)
        return Detections(tuple(results[n] for n in self.names), self.required,
                          self._frame_index, t_s, full)

    # ------------------------------------------------------------------ helpers

    def _check_prediction(self, predicted_px: np.ndarray | None) -> np.ndarray | None:
        if predicted_px is None:
            return None
        pred = np.asarray(predicted_px, dtype=np.float64)
        if pred.shape != (len(self.names), 2):
            raise VisionError(f"predicted_px must have shape ({len(self.names)}, 2), "
                              f"got {pred.shape}")
        return pred

    def _window_half(self, tr: _Track, dt: float) -> float:
        cfg = self.vision
        motion = math.hypot(tr.vx, tr.vy) * abs(dt)
        half = cfg.search_radius_factor * max(tr.radius, 1.0) + cfg.search_motion_factor * motion
        half *= 1.0 + tr.misses  # a coasting track's prediction is less certain
        return min(max(half, cfg.search_min_half_px), cfg.search_max_half_px)

    def _search_window(self, frame: np.ndarray, name: str, rect: Rect, tr: _Track,
                       pred: tuple[float, float]) -> tuple[Blob | None, str]:
        cfg = self.vision
        blobs = self.detector.measure_window(frame, name, rect, expect_radius_px=tr.radius)
        if not blobs:
            return None, "no blob of its colour in the search window"
        blobs = [self._unclipped(frame, name, rect, b, tr) for b in blobs]
        best, best_d, why = None, math.inf, ""
        for b in blobs:
            if b.rejected is not None:
                why = why or f"rejected: {b.rejected}"
                continue
            d = math.hypot(b.x_px - pred[0], b.y_px - pred[1])
            if d > cfg.max_jump_px + 2.0 * max(tr.radius, 1.0):
                why = why or f"jumped {d:.0f} px from its prediction"
                continue
            if not self._area_consistent(b.area_px2, tr.area, cfg.max_area_ratio):
                why = why or f"area changed from {tr.area:.0f} to {b.area_px2:.0f} px2"
                continue
            if d < best_d:
                best, best_d = b, d
        if best is None:
            return None, why or "no acceptable blob in the search window"
        return best, ""

    def _unclipped(self, frame: np.ndarray, name: str, rect: Rect, blob: Blob, tr: _Track
                   ) -> Blob:
        """A blob cut by the window's edge (not the image's) has a biased centroid and a
        short area: re-measure it in a window grown around it."""
        H, W = frame.shape[:2]
        x0, y0, x1, y1 = rect
        bx0, by0, bx1, by1 = blob.bbox
        m = self.vision.support_margin_px
        if not ((bx0 - m < x0 and x0 > 0) or (by0 - m < y0 and y0 > 0)
                or (bx1 + m > x1 and x1 < W) or (by1 + m > y1 and y1 < H)):
            return blob
        cx, cy = (bx0 + bx1) / 2.0, (by0 + by1) / 2.0
        half = max(bx1 - bx0, by1 - by0) + m + 4
        again = self.detector.measure_window(frame, name, window_around(cx, cy, half, W, H),
                                             tr.radius)
        # The re-measured blob is the one that contains the clipped one's box.
        same = [b for b in again if b.bbox[0] <= bx0 and b.bbox[1] <= by0
                and b.bbox[2] >= bx1 and b.bbox[3] >= by1]
        return max(same, key=lambda b: b.pixel_count) if same else blob

    @staticmethod
    def _area_consistent(area: float, ref: float, ratio: float, slack_px2: float = 6.0) -> bool:
        if ref <= 0 or abs(area - ref) <= slack_px2:
            return True
        return 1.0 / ratio <= area / ref <= ratio

    def _candidate(self, name: str, x: float, y: float, area: float, aspect: float | None,
                   size_cost: float = 0.0) -> Candidate:
        return Candidate.of_blob(x, y, math.sqrt(max(area, 0.0) / math.pi), aspect,
                                 self._radius_m[name], size_cost)

    def _misfits(self, found: dict[str, TargetDetection]) -> list[str]:
        """Tracked targets that do not fit the layout with the others (a track that slid
        onto a look-alike while the pattern was out of view): the largest subset that fits
        stays. One fit per frame when all is well."""
        if len(found) < 2:
            return []
        cands = {n: self._candidate(n, d.x_px, d.y_px, d.area_px2, d.aspect)
                 for n, d in found.items()}
        if best_assignment(self._layout, {}, cands).residual <= 1.0:
            return []
        fit = best_assignment(self._layout, {n: [c] for n, c in cands.items()})
        return [n for n in found if n not in fit.picks]

    def _acquire(self, frame: np.ndarray, lost: list[str], found: dict[str, TargetDetection]
                 ) -> tuple[dict[str, Blob], dict[str, str]]:
        """Full-frame search for the lost targets, consistent with those already found."""
        cfg = self.vision
        cands = self.detector.search_full_frame(frame, lost)
        why: dict[str, str] = {}
        # Reference scale: area per squared target radius of the targets found, or, if none,
        # the median over the lost targets' largest acceptable candidates.
        def norm_area(name: str, area: float) -> float:
            return area / self._radius_m[name] ** 2

        ok = {n: [b for b in cands[n] if b.rejected is None] for n in lost}
        for n in lost:
            if not cands[n]:
                why[n] = "no blob of its colour in the frame"
            elif not ok[n]:
                why[n] = f"rejected: {cands[n][0].rejected}"
        ref_pts = [(d.x_px, d.y_px) for d in found.values()]
        ref_norm = [norm_area(n, d.area_px2) for n, d in found.items()]
        if not ref_norm:
            largest = [norm_area(n, max(ok[n], key=lambda b: b.area_px2).area_px2)
                       for n in lost if ok[n]]
            ref_norm = largest
        picked: dict[str, Blob] = {}
        if not ref_norm:
            return picked, why
        ref = float(np.median(ref_norm))
        sized: dict[str, list[tuple[float, Blob]]] = {}
        for n in lost:
            scored = []
            tr = self._tracks[n]
            for b in ok[n]:
                r = norm_area(n, b.area_px2) / ref
                if not 1.0 / cfg.acquire_area_ratio <= r <= cfg.acquire_area_ratio:
                    continue
                # A target tracked until moments ago keeps its size (e.g. not merged with a
                # look-alike), wherever it jumped to.
                if tr.alive and not self._area_consistent(
                        b.area_px2, tr.area, cfg.max_area_ratio * (1 + tr.misses)):
                    continue
                scored.append((abs(math.log(r)), b))
            if not scored:
                if ok[n]:
                    why[n] = "no blob of its colour with the size of the other targets"
                continue
            scored.sort(key=lambda sb: sb[0])
            sized[n] = scored[:MAX_CANDIDATES]
        # Of the blobs of the right colour and size, those the layout explains: a look-alike
        # away from the pattern leaves a residual no plane map of the floor takes up.
        fit = best_assignment(
            self._layout,
            {n: [self._candidate(n, b.x_px, b.y_px, b.area_px2, b.aspect, cost)
                 for cost, b in sized[n]]
             for n in sized},
            {n: self._candidate(n, d.x_px, d.y_px, d.area_px2, d.aspect)
             for n, d in found.items()})
        # Blobs of the targets' colours may be anything: a target is taken from a full frame
        # only with enough others (three, or all of a smaller layout) for their places to
        # confirm the pattern. Two look-alikes can pass for a pair (a blob and a strip of
        # tape seen from 10 m, the discs too small to see); two points fit any similarity.
        confirm = min(PICKS_TO_CONFIRM, len(self.names))
        too_few = len(fit.picks) + len(found) < confirm
        if too_few:
            fit = Assignment({}, fit.residual)
        for n in sized:
            if n in fit.picks:
                picked[n] = sized[n][fit.picks[n]][1]
            elif too_few:
                why[n] = (f"too few targets in view to confirm the pattern (fewer than "
                          f"{confirm})")
            else:
                why[n] = "no blob of its colour where the pattern puts it"
        # Position consistency: every pick must lie within the pattern's extent (in radii) of
        # the other targets; drop the worst offender until the set agrees.
        while picked:
            pts = ref_pts + [(b.x_px, b.y_px) for b in picked.values()]
            if len(pts) < 2:
                break
            radius = math.sqrt(ref * min(self._radius_m.values()) ** 2 / math.pi)
            reach = cfg.acquire_spread_factor * self._spread_radii * max(radius, 2.0)
            centre = np.median(np.asarray(pts), axis=0)
            worst, worst_d = None, reach
            for n, b in picked.items():
                d = math.hypot(b.x_px - centre[0], b.y_px - centre[1])
                if d > worst_d:
                    worst, worst_d = n, d
            if worst is None:
                break
            why[worst] = "the only blob of its colour is far from the other targets"
            del picked[worst]
        return picked, why

    def _accept(self, name: str, blob: Blob, t: float, source: str, window: Rect | None
                ) -> TargetDetection:
        tr = self._tracks[name]
        if tr.alive and tr.misses == 0 and t > tr.t:
            dt = t - tr.t
            tr.vx, tr.vy = (blob.x_px - tr.x) / dt, (blob.y_px - tr.y) / dt
        else:
            tr.vx = tr.vy = 0.0
        tr.x, tr.y, tr.area, tr.t = blob.x_px, blob.y_px, blob.area_px2, t
        tr.misses, tr.alive = 0, True
        return TargetDetection(name, True, blob.x_px, blob.y_px, blob.area_px2, blob.confidence,
                               source, "", window, blob.aspect)

    def _miss(self, name: str) -> None:
        tr = self._tracks[name]
        if tr.alive:
            tr.misses += 1
            if tr.misses > self.vision.coast_frames:
                tr.alive = False
                tr.vx = tr.vy = 0.0


def _missing_reason(window_reason: str, full_frame_reason: str) -> str:
    """Why a target is missing: what the search window saw where it was expected, and why
    nothing elsewhere in the frame qualified, when that adds something."""
    if window_reason in ("", "not tracked yet"):
        return full_frame_reason or "not found"
    if full_frame_reason and full_frame_reason != window_reason:
        return f"{window_reason}; elsewhere: {full_frame_reason}"
    return window_reason
