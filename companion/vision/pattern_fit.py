"""Which blobs are the pattern: the assignment of candidate blobs to targets that fits the
configured layout best, by a plane transform from the floor to the image.

A look-alike (a larger blob, a strip of tape of a target's colour) can have the right colour
and the right size; what it cannot have is the right place among the other targets. Over a
pattern a few tens of centimetres across, the floor-to-image map of a downward camera is
close to affine (a perspective view of a small plane patch; a fisheye's distortion bends it
only slowly across the pattern), so the assignment whose points an affine map of the layout
explains (a similarity when only three points are known) is the pattern, and a candidate
that leaves a residual of a sizeable fraction of the pattern's extent is not part of it.

Pure: layout and candidate positions in, the chosen assignment out.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# Largest residual of an accepted assignment, as a fraction of the pattern's extent in the
# image. An affine map (four points or more) explains the true centroids of the default
# pattern to 0.013 from every view the sweep flies (the default fisheye, 0.8-4.5 m high, up
# to 3.5 m off the pattern, tilted 20 degrees; tests/companion/test_pattern_fit.py), and a
# few tenths of a pixel of centroid noise add ~0.01 at 4 m; a look-alike half a disc spacing
# from where its target belongs leaves ~0.06 (a square layout's one non-affine mode takes a
# quarter of a point's displacement). A similarity (three points) leaves up to 0.15 on the
# true centroids (it cannot take the foreshortening of an oblique view), so its tolerance is
# wider.
AFFINE_TOLERANCE = 0.06
SIMILARITY_TOLERANCE = 0.3
# Two points fit any similarity: they are judged by scale instead. The image distance over
# the floor distance must lie within the range of scales the blobs' shapes give (a disc's
# image is an ellipse whose axes are the local scales of the floor-to-image map, each over
# the disc's radius on the floor), widened by this factor for the map's change between the
# two blobs; a blob too small to have a measured shape gets its size's scale widened by
# PAIR_SCALE_TOLERANCE instead. A look-alike a metre from a pair 0.35 m apart is off by
# about three.
PAIR_SHAPE_MARGIN = 1.3
PAIR_SCALE_TOLERANCE = 1.6
# ... and the two blobs' own scales (size over the target's radius) must agree within this
# ratio: neighbouring targets are seen at nearly one scale, while a look-alike of another
# size (a larger blob of a target's colour) is not.
PAIR_SIZE_RATIO = 1.35
# At most this many candidates per target are combined (the best by size): 4 targets x
# (3 candidates + none) is 256 assignments, a few milliseconds, only on reacquisition.
MAX_CANDIDATES = 3


@dataclass(frozen=True)
class Candidate:
    """A blob that may be one target: its centroid (px), how far its size is from the
    expected one (0 = as expected; |log| of the area ratio) and the range of image scales
    its shape implies (px per floor unit along its ellipse's minor and major axes; nan:
    unknown)."""

    x_px: float
    y_px: float
    size_cost: float = 0.0
    scale_lo: float = math.nan
    scale_hi: float = math.nan

    @classmethod
    def of_blob(cls, x_px: float, y_px: float, radius_px: float, aspect: float | None,
                radius_floor: float, size_cost: float = 0.0) -> Candidate:
        """From a blob's centroid, its equivalent radius and its axis ratio (None: too small
        to measure), for a target of `radius_floor` on the floor."""
        scale = radius_px / radius_floor
        if aspect is None or not aspect >= 1.0:
            spread = PAIR_SCALE_TOLERANCE
        else:
            spread = math.sqrt(aspect) * PAIR_SHAPE_MARGIN
        return cls(x_px, y_px, size_cost, scale / spread, scale * spread)


@dataclass(frozen=True)
class Assignment:
    picks: dict[str, int]  # target -> index into its candidate list (absent: none taken)
    residual: float  # the fit's largest residual in units of its tolerance (0: no fit made)


def _fit_residuals(floor_xy: np.ndarray, image_xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Residuals (px) of the least-squares map floor -> image (affine from 4 points on, a
    similarity for 3), and its scale (px per floor unit)."""
    n = len(floor_xy)
    if n >= 4:
        A = np.column_stack([floor_xy, np.ones(n)])
        coef, *_ = np.linalg.lstsq(A, image_xy, rcond=None)
        linear = coef[:2]
        predicted = A @ coef
        scale = math.sqrt(abs(float(np.linalg.det(linear))))
    else:  # similarity: image = s R floor + t, as complex numbers z' = a z + b
        z = floor_xy[:, 0] + 1j * floor_xy[:, 1]
        w = image_xy[:, 0] + 1j * image_xy[:, 1]
        A = np.column_stack([z, np.ones(n)])
        (a, b), *_ = np.linalg.lstsq(A, w, rcond=None)
        fitted = a * z + b
        predicted = np.column_stack([fitted.real, fitted.imag])
        scale = abs(a)
    return np.linalg.norm(predicted - image_xy, axis=1), scale


def assignment_residual(floor_xy: np.ndarray, image_xy: np.ndarray, extent: float,
                        scales: np.ndarray | None = None) -> float:
    """How far the points are from fitting the layout, in units of the tolerance (accepted
    up to 1): three points or more, the fit's largest residual over the layout's extent in
    the image; two, how far their distance's scale is outside the range their shapes give
    (`scales`: (2, 2) lo, hi per point in px per floor unit; not judged without them), as a
    log over the log of PAIR_SCALE_TOLERANCE, inf when their sizes disagree; one, 0. inf for
    a degenerate (collapsed) fit."""
    n = len(floor_xy)
    if n == 2:
        floor_d = float(np.linalg.norm(floor_xy[1] - floor_xy[0]))
        if scales is None or not np.all(np.isfinite(scales)) or floor_d <= 0:
            return 0.0
        sizes = np.sqrt(scales[:, 0] * scales[:, 1])
        if not np.all(sizes > 0) or float(sizes.max() / sizes.min()) > PAIR_SIZE_RATIO:
            return math.inf
        lo, hi = float(np.min(scales[:, 0])), float(np.max(scales[:, 1]))
        image_scale = float(np.linalg.norm(image_xy[1] - image_xy[0])) / floor_d
        if not (lo > 0 and image_scale > 0):
            return math.inf
        outside = max(math.log(lo / image_scale), math.log(image_scale / hi), 0.0)
        return outside / math.log(PAIR_SCALE_TOLERANCE) + (0.0 if outside == 0.0 else 1.0)
    if n < 3:
        return 0.0
    residuals, scale = _fit_residuals(floor_xy, image_xy)
    if not scale > 1e-9:
        return math.inf
    tolerance = AFFINE_TOLERANCE if n >= 4 else SIMILARITY_TOLERANCE
    return float(residuals.max()) / (scale * extent * tolerance)


def layout_extent(layout: Mapping[str, Sequence[float]]) -> float:
    """The largest distance between two targets of the layout (1 for a single target)."""
    pts = np.asarray(list(layout.values()), dtype=np.float64).reshape(-1, 2)
    extent = float(np.max(np.linalg.norm(pts[:, None] - pts[None, :], axis=2)))
    return extent if extent > 0 else 1.0


def best_assignment(layout: Mapping[str, Sequence[float]],
                    candidates: Mapping[str, Sequence[Candidate]],
                    fixed: Mapping[str, Candidate] | None = None) -> Assignment:
    """The assignment of `candidates` (per target) that, with the `fixed` targets, takes the
    most targets while the points fit the layout within tolerance; among those, the smallest
    residual plus size cost. A `fixed` set that does not fit by itself admits nothing.

    layout: every target's floor position (the unit of the candidates' scales).
    """
    fixed = dict(fixed or {})
    extent = layout_extent(layout)
    names = list(candidates)
    choices = [range(-1, min(len(candidates[n]), MAX_CANDIDATES)) for n in names]
    best: tuple[tuple[int, float], Assignment] | None = None
    for combo in itertools.product(*choices):
        chosen = dict(fixed)
        picks: dict[str, int] = {}
        for n, i in zip(names, combo, strict=True):
            if i >= 0:
                picks[n] = i
                chosen[n] = candidates[n][i]
        residual = assignment_residual(
            np.asarray([layout[n] for n in chosen], np.float64).reshape(-1, 2),
            np.asarray([(c.x_px, c.y_px) for c in chosen.values()], np.float64).reshape(-1, 2),
            extent, np.asarray([(c.scale_lo, c.scale_hi) for c in chosen.values()],
                               np.float64).reshape(-1, 2))
        if residual > 1.0:
            continue
        cost = residual + sum(candidates[n][i].size_cost for n, i in picks.items())
        key = (-len(picks), cost)
        if best is None or key < best[0]:
            best = (key, Assignment(picks, residual))
    return best[1] if best is not None else Assignment({}, math.inf)
