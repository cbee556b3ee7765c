"""The floor discs over one exposure: their coverage of the pixels, and the centroid truth.

An exposure is K sub-exposures at times t_j (given by the caller); in each, every disc's
outline comes from the stand-in's own outlines (`sim.camera.disc_outlines`), projected from the
true pose at t_j, and with a rolling shutter each outline vertex from the pose at its own row's
time (t_j + (row - middle row) * line time): the outline is projected exactly at the first,
middle and last rows' times and each vertex moves along the parabola through its three
positions (exact for a constant image acceleration; the remaining error is below 0.001 px
at flight rates), with two fixed-point passes since the row decides the time. The sub-exposures'
area coverages (`sim.camera.coverage`, supersampled) are averaged: light is additive, so that
is the blurred blob in linear light. Defocus then blurs the averaged coverage (a Gaussian).

The truth per disc is the area-weighted mean of the sub-exposures' visible area centroids,
which is exactly the centroid of the averaged coverage, i.e. the intensity centroid of the
blurred blob over a uniform floor (defocus, being symmetric, keeps it); its radius
sqrt(mean full area / pi) px and its visible fraction (mean visible area / mean full area).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.camera.coverage import (
    box_from_extent,
    fill_coverage,
    fixed_outline,
    supersample_factor,
)
from sim.camera.disc_outlines import (
    DiscOutlines,
    DiscView,
    FrameOutlines,
    stacked_area_centroids,
)
from sim.camera.pose_track import PoseTrack


@dataclass(frozen=True)
class DiscTruth:
    """What a perfect centroid detector measures of one disc in one frame."""

    name: str
    centroid_px: np.ndarray | None  # None: not seen in this frame
    radius_px: float
    visible_fraction: float


@dataclass(frozen=True)
class DiscCoverage:
    """A disc's exposure-averaged coverage 0..1 (float32) over the box [x0, x1) x [y0, y1)."""

    index: int
    x0: int
    y0: int
    coverage: np.ndarray


class DiscExposure:
    """Discs prepared for one lens: outlines per sub-exposure, coverage and truth."""

    def __init__(self, projector: DiscOutlines, supersample: int = 8) -> None:
        self.projector = projector
        self.lens = projector.lens
        self.supersample = int(supersample)

    def outlines_at(self, poses, line_time_s: float) -> FrameOutlines:
        """Every disc's outline for one sub-exposure: `poses` (positions (m, 3), attitudes
        (m, 3, 3)) at its middle row's time and, with a rolling shutter (line_time_s > 0),
        at its first and last rows' times."""
        pos, R = poses
        base = self.projector.outlines(pos[0], R[0])
        if line_time_s <= 0.0:
            return base
        lens = self.lens
        rolled = [i for i, (ok, o) in enumerate(zip(base.in_field, base.outlines, strict=True))
                  if ok and len(o)]
        sizes = {len(base.outlines[i]) for i in rolled}
        if not rolled or len(sizes) != 1:
            return base  # nothing wholly in the field (or mixed sampling): global shutter
        n = sizes.pop()
        rims = self.projector.rims_ned(n)[rolled]
        mid = np.stack([base.outlines[i] for i in rolled])
        # the outline at the first and last rows' times too: each vertex then moves along
        # the parabola through the three (exact at a constant image acceleration)
        half_s = (lens.height - 1) / 2.0 * line_time_s
        A = R[1:3] @ lens.mount  # the first and last rows' optical axes in NED
        centres = pos[1:3] + R[1:3] @ lens.offset_body
        cam = (rims[None] - centres[:, None, None]) @ A[:, None]  # (2, discs, n, 3)
        early, late = lens.project(cam)  # one lens call for both
        velocity = (late - early) / (2.0 * half_s)
        accel = (late - 2.0 * mid + early) / (half_s * half_s)
        middle_row = (lens.height - 1) / 2.0
        px = mid
        for _ in range(2):  # the row decides the time, the time the row
            tau = ((px[..., 1] - middle_row) * line_time_s)[..., None]
            px = mid + tau * (velocity + 0.5 * tau * accel)
        outlines = list(base.outlines)
        inside = list(base.inside)
        x0, y0, x1, y1 = lens.image_bounds
        lo, hi = px.min(axis=1).tolist(), px.max(axis=1).tolist()
        for k, i in enumerate(rolled):
            outlines[i] = px[k]
            inside[i] = lo[k][0] >= x0 and lo[k][1] >= y0 and hi[k][0] <= x1 and hi[k][1] <= y1
        if len(rolled) == len(outlines) and all(inside):
            return FrameOutlines(outlines, base.in_field, inside, px, lo, hi)
        return FrameOutlines(outlines, base.in_field, inside)

    def expose(self, track: PoseTrack, times_s, line_time_s: float,
               defocus_px: float) -> tuple[list[DiscCoverage], list[DiscTruth]]:
        """Coverage and truth of every disc over sub-exposures at `times_s` (middle rows)."""
        times = np.asarray(times_s, dtype=np.float64).reshape(-1)
        k = len(times)
        if line_time_s > 0:  # each sub-exposure's middle, first and last rows' times
            half_s = (self.lens.height - 1) / 2.0 * line_time_s
            times = np.concatenate([times, times - half_s, times + half_s])
        pos, R = track.at(times)
        rows = list(range(0, len(times), k))
        frames = [self.outlines_at((pos[[j + r for r in rows]], R[[j + r for r in rows]]),
                                   line_time_s) for j in range(k)]
        margin = int(math.ceil(3.0 * defocus_px)) + 1 if defocus_px > 0 else 0
        if all(f.stacked is not None for f in frames) and len(
                {f.stacked.shape for f in frames}) == 1:  # every disc in view, alike: stacked
            polys = np.stack([f.stacked for f in frames], axis=1)  # (discs, k, n, 2)
            areas, centroids = stacked_area_centroids(polys)
            # area-weighted over the sub-exposures, every disc at once (the same sums)
            means = ((areas[..., None] * centroids).sum(axis=1) / areas.sum(axis=1)[:, None])
            radii = np.sqrt(areas.mean(axis=1) / math.pi).tolist()
            truths = [DiscTruth(name, means[i], radii[i], 1.0)
                      for i, name in enumerate(self.projector.names)]
            return [self._coverage(i, list(polys[i]), k, margin, defocus_px)
                    for i in range(len(polys))], truths
        subs: list[list[DiscView]] = [self.projector.views(f) for f in frames]
        coverages: list[DiscCoverage] = []
        truths = []
        for i, name in enumerate(self.projector.names):
            views = [sub[i] for sub in subs]
            truths.append(_truth(name, views))
            seen = [v.visible_px for v in views if v.visible]
            if seen:
                cov = self._coverage(i, seen, k, margin, defocus_px)
                if cov is not None:
                    coverages.append(cov)
        return [c for c in coverages if c is not None], truths

    def _coverage(self, index: int, polygons: list[np.ndarray], k: int, margin: int,
                  defocus_px: float) -> DiscCoverage | None:
        """Disc `index`'s coverage averaged over the k sub-exposures' visible `polygons`
        (those it was seen in), in one box around them all, defocused."""
        width, height = self.lens.width, self.lens.height
        extents = [(p.min(axis=0).tolist(), p.max(axis=0).tolist()) for p in polygons]
        lox = min(e[0][0] for e in extents) - margin
        loy = min(e[0][1] for e in extents) - margin
        hix = max(e[1][0] for e in extents) + margin
        hiy = max(e[1][1] for e in extents) + margin
        box = box_from_extent(lox, loy, hix, hiy, 0.0, width, height)
        if box is None:
            return None
        bx0, by0, bx1, by1, _ = box
        acc = np.zeros((by1 - by0, bx1 - bx0), np.float32)
        first = True
        for polygon, (lo, hi) in zip(polygons, extents, strict=True):
            own = box_from_extent(lo[0], lo[1], hi[0], hi[1], hi[0] - lo[0] + hi[1] - lo[1],
                                  width, height)
            if own is None:
                continue
            x0, y0, x1, y1, _ = own
            s = supersample_factor(x1 - x0, y1 - y0, self.supersample)
            mask = fill_coverage(fixed_outline(polygon, own, s), x1 - x0, y1 - y0, s)
            part = acc[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0]
            if first:  # onto zeros: the same numbers as adding, one pass fewer
                part[...] = mask
                first = False
            else:
                part += mask
        acc *= 1.0 / (255.0 * k)
        if defocus_px > 0:
            cv2.GaussianBlur(acc, (0, 0), defocus_px, dst=acc, borderType=cv2.BORDER_CONSTANT)
        return DiscCoverage(index, bx0, by0, acc)


def _truth(name: str, views: list[DiscView]) -> DiscTruth:
    """Area-weighted mean centroid, radius and visible fraction over the sub-exposures."""
    area = sum(v.area_px for v in views if v.visible)
    full = sum(v.full_area_px for v in views) / len(views)
    radius = math.sqrt(full / math.pi) if full > 0 else 0.0
    if area <= 0:
        return DiscTruth(name, None, radius, 0.0)
    moment = sum(v.area_px * v.centroid_px for v in views if v.visible)
    fraction = min(area / len(views) / full, 1.0) if full > 0 else 0.0
    return DiscTruth(name, moment / area, radius, fraction)
