"""Where each target's pixels are in a frame, without trusting the configured colour ranges.

The calibration must find the discs precisely when the configured ranges miss them (a warm
light moving a hue out of its range), so it does not segment by those ranges. It looks for
what stands out from the floor instead:

1. The floor's colour is the frame's median chroma (a, b of CIE Lab; the floor covers most
   of the view). Lightness is left out, so shading and vignetting do not stand out.
2. Pixels whose chroma is far from it (a robust threshold: many median absolute deviations,
   at least `min_chroma`) form blobs (connected components, specks removed); blobs touching
   the image border (cut off) or far from disc-like (filling little of their box) are dropped.
3. Each blob's colour is the circular mean hue of its core (the blob eroded by a pixel, so
   the anti-aliased rim, a mix with the floor, does not count).
4. Targets are assigned to blobs: a blob may be target T's when its hue is within
   `search_tol_deg` of T's expected hue (the configured rgb's, or one the user gives), and
   of all assignments the one chosen agrees best with the configured layout (Procrustes
   disparity of the blob centres against the pattern's points; 3 or more targets) and then
   with the expected hues; blob sizes must agree with the discs' radii within
   `vision.acquire_area_ratio`.

Out: per target its core pixels (HSV, hue in degrees) and centre, the other blobs
(look-alike candidates) and the floor's pixels (everything else, blobs grown by a few pixels
left out). Pure: a frame in, arrays out.
"""

from __future__ import annotations

import colorsys
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import procrustes

from companion.config import TargetsConfig
from companion.vision.colour_calibration import (
    ColourFitError,
    ColourRange,
    FitMargins,
    TargetMargin,
    Thresholds,
    circular_mean_deg,
    fit_range,
    hue_difference_deg,
    separate,
    target_margin,
)

HUE_SCALE = 360.0 / 256.0  # OpenCV's HSV_FULL hue step in degrees
_MAX_CANDIDATES_PER_TARGET = 4  # bounds the assignment search (4^n combinations)


@dataclass(frozen=True)
class SurveyOptions:
    """search_tol_deg: 45 degrees, half the hue spacing of four evenly spread colours: a
    light that moves a hue further also moves it onto a neighbour's. min_chroma: 12 Lab
    units, well above sensor noise on a grey floor (about 2) and far below a coloured disc
    (over 50). min_area_px: a blob smaller than this has too few pixels to fit a colour."""

    search_tol_deg: float = 45.0
    min_chroma: float = 12.0
    chroma_mads: float = 8.0
    min_area_px: int = 6
    min_box_fill: float = 0.35  # a disc fills pi/4 of its box, a diagonal streak much less
    core_fraction: float = 0.75  # a core pixel is this much of the blob's colour (not rim)
    exclusion_px: int = 3  # blobs are grown by this much before the rest counts as floor


@dataclass(frozen=True)
class BlobPixels:
    """One blob: its centre (OpenCV pixel convention), area, hue and core pixels."""

    x_px: float
    y_px: float
    area_px: int
    hue_deg: float
    pixels: np.ndarray  # (N, 3) hue deg, sat, val of the blob's core


@dataclass(frozen=True)
class FrameSurvey:
    targets: dict[str, BlobPixels]  # found targets
    missing: dict[str, str]  # target -> why it was not found
    others: tuple[BlobPixels, ...]  # blobs that are no target
    floor: np.ndarray  # (M, 3) every pixel away from all blobs


def to_hsv_degrees(hsv_full: np.ndarray) -> np.ndarray:
    """(..., 3) OpenCV HSV_FULL uint8 -> float32 (hue degrees, sat, val)."""
    out = hsv_full.reshape(-1, 3).astype(np.float32)
    out[:, 0] *= HUE_SCALE
    return out


def expected_hues(targets: TargetsConfig, around: dict[str, float] | None = None
                  ) -> dict[str, float]:
    """Each target's expected hue in degrees: `around[name]` if given, else its rgb's."""
    around = around or {}
    return {b.name: float(around[b.name]) if b.name in around
            else colorsys.rgb_to_hsv(*(c / 255.0 for c in b.rgb))[0] * 360.0
            for b in targets.blobs}


def _chroma_distance(frame_bgr: np.ndarray, opts: SurveyOptions) -> tuple[np.ndarray, float]:
    """(per-pixel chroma distance from the floor's median chroma, the salience threshold)."""
    lab = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2Lab).reshape(-1, 3).astype(np.float32)
    a0, b0 = np.median(lab[:, 1]), np.median(lab[:, 2])
    chroma = np.hypot(lab[:, 1] - a0, lab[:, 2] - b0).reshape(frame_bgr.shape[:2])
    med = float(np.median(chroma))
    mad = float(np.median(np.abs(chroma - med)))
    return chroma, max(opts.min_chroma, med + opts.chroma_mads * 1.4826 * mad)


def _blobs(frame_bgr: np.ndarray, hsv: np.ndarray, opts: SurveyOptions
           ) -> tuple[list[BlobPixels], np.ndarray]:
    """The frame's salient blobs and the mask of everything near any of them."""
    H, W = frame_bgr.shape[:2]
    chroma, threshold = _chroma_distance(frame_bgr, opts)
    mask = cv2.morphologyEx((chroma > threshold).astype(np.uint8), cv2.MORPH_OPEN,
                            np.ones((2, 2), np.uint8))
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    near = cv2.dilate(mask, np.ones((2 * opts.exclusion_px + 1,) * 2, np.uint8))
    out = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < opts.min_area_px or x <= 0 or y <= 0 or x + w >= W or y + h >= H:
            continue
        if area < opts.min_box_fill * w * h:
            continue
        comp = labels[y:y + h, x:x + w] == i
        strength = chroma[y:y + h, x:x + w][comp]
        core = comp.copy()
        core[comp] = strength >= opts.core_fraction * np.percentile(strength, 90)
        px = to_hsv_degrees(hsv[y:y + h, x:x + w][core > 0])
        hue, _ = circular_mean_deg(px[:, 0])
        cx, cy = centroids[i]
        out.append(BlobPixels(float(cx), float(cy), area, hue, px))
    return out, near


def _layout_cost(points_px: np.ndarray, pattern_m: np.ndarray) -> float:
    """Procrustes disparity of the blob centres against the pattern (0 = same shape)."""
    if len(points_px) < 3:
        return 0.0
    try:
        return float(procrustes(pattern_m, points_px)[2])
    except ValueError:  # all points coincide
        return math.inf


def _assign(blobs: list[BlobPixels], targets: TargetsConfig, hues: dict[str, float],
            area_ratio: float, opts: SurveyOptions) -> dict[str, int]:
    names = [b.name for b in targets.blobs]
    radii = {b.name: b.radius_m for b in targets.blobs}
    eligible: dict[str, list[int]] = {}
    for name in names:
        near = [(abs(float(hue_difference_deg(b.hue_deg, hues[name]))), -b.area_px, i)
                for i, b in enumerate(blobs)]
        near = sorted(t for t in near if t[0] <= opts.search_tol_deg)
        if near:
            eligible[name] = [i for _, _, i in near[:_MAX_CANDIDATES_PER_TARGET]]
    found = [n for n in names if n in eligible]
    if not found:
        return {}
    pattern = targets.points_inertial()[[names.index(n) for n in found], :2]
    best, best_cost = {}, (math.inf, math.inf)
    for combo in itertools.product(*(eligible[n] for n in found)):
        if len(set(combo)) < len(combo):
            continue
        sizes = [blobs[i].area_px / radii[n] ** 2 for n, i in zip(found, combo, strict=True)]
        if max(sizes) > area_ratio * min(sizes):
            continue
        pts = np.array([[blobs[i].x_px, blobs[i].y_px] for i in combo])
        hue_cost = sum(abs(float(hue_difference_deg(blobs[i].hue_deg, hues[n])))
                       for n, i in zip(found, combo, strict=True))
        cost = (round(_layout_cost(pts, pattern), 3), hue_cost)
        if cost < best_cost:
            best, best_cost = dict(zip(found, combo, strict=True)), cost
    return best


def survey_frame(frame_bgr: np.ndarray, targets: TargetsConfig, hues: dict[str, float],
                 area_ratio: float = 4.0, opts: SurveyOptions | None = None) -> FrameSurvey:
    """Find every target's pixels in a BGR frame (module doc); `hues` from expected_hues."""
    opts = opts or SurveyOptions()
    hsv = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2HSV_FULL)
    blobs, near = _blobs(frame_bgr, hsv, opts)
    chosen = _assign(blobs, targets, hues, area_ratio, opts)
    missing = {}
    for b in targets.blobs:
        if b.name in chosen:
            continue
        if not any(abs(float(hue_difference_deg(x.hue_deg, hues[b.name]))) <= opts.search_tol_deg
                   for x in blobs):
            missing[b.name] = (f"no blob within {opts.search_tol_deg:g} deg of its hue "
                               f"{hues[b.name]:.0f} deg stands out from the floor")
        else:
            missing[b.name] = ("no blob of its hue fits the pattern's layout and disc sizes "
                               "with the other targets")
    taken = set(chosen.values())
    floor = to_hsv_degrees(hsv[near == 0])
    return FrameSurvey({n: blobs[i] for n, i in chosen.items()}, missing,
                       tuple(b for i, b in enumerate(blobs) if i not in taken), floor)


# ------------------------------------------------------------------------------ frames


@dataclass(frozen=True)
class PooledSurvey:
    """Several frames' surveys together: each target's pixels from every frame it was found
    in, the other blobs merged by position, the floor pixels of all frames."""

    frames: int
    found_in: dict[str, int]  # target -> frames it was found in
    missing: dict[str, str]  # target -> why, from the last frame that missed it
    targets: dict[str, np.ndarray]
    others: tuple[BlobPixels, ...]
    floor: np.ndarray


def pool(surveys: list[FrameSurvey], names: list[str]) -> PooledSurvey:
    """Pool frame surveys (a blob seen in several frames at about the same place is one)."""
    found_in = {n: sum(n in s.targets for s in surveys) for n in names}
    missing = {n: why for s in surveys for n, why in s.missing.items()}
    targets = {n: np.concatenate([s.targets[n].pixels for s in surveys if n in s.targets])
               for n in names if found_in[n]}
    groups: list[list[BlobPixels]] = []
    for blob in (b for s in surveys for b in s.others):
        reach = 2.0 * math.sqrt(blob.area_px / math.pi) + 3.0
        for g in groups:
            if math.hypot(g[0].x_px - blob.x_px, g[0].y_px - blob.y_px) <= reach:
                g.append(blob)
                break
        else:
            groups.append([blob])
    others = tuple(
        BlobPixels(float(np.mean([b.x_px for b in g])), float(np.mean([b.y_px for b in g])),
                   round(float(np.mean([b.area_px for b in g]))),
                   circular_mean_deg(np.concatenate([b.pixels[:, 0] for b in g]))[0],
                   np.concatenate([b.pixels for b in g]))
        for g in groups)
    floor = (np.concatenate([s.floor for s in surveys]) if surveys
             else np.zeros((0, 3), np.float32))
    return PooledSurvey(len(surveys), found_in, missing, targets, others, floor)


def measure(pooled: PooledSurvey, ranges: dict[str, ColourRange],
            thresholds: Thresholds | None = None) -> list[TargetMargin]:
    """Each found target's range against its own pixels, the floor and the other blobs."""
    blobs = [(b.x_px, b.y_px, b.pixels) for b in pooled.others]
    return [target_margin(n, ranges[n], pooled.targets[n], pooled.floor, blobs, thresholds)
            for n in ranges if n in pooled.targets]


def fit_ranges(pooled: PooledSurvey, coverage: float = 0.99,
               margins: FitMargins | None = None) -> dict[str, ColourRange]:
    """Every found target's fitted range, neighbours kept apart (`separate`), rounded out to
    what a config holds; raises ColourFitError naming the target that cannot be fitted."""
    fits = {}
    for name, px in pooled.targets.items():
        try:
            fits[name] = fit_range(px, coverage, margins)
        except ColourFitError as exc:
            raise ColourFitError(f"target {name!r}: {exc}") from None
    return {n: r.rounded_out() for n, r in separate(fits).items()}
