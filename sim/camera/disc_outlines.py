"""What the stand-in's camera sees of each floor disc: its outline in pixels, and on request
the visible part's area and area centroid (the truth a centroid detector is scored against).

Method: sample each disc's rim finely on the floor, move the samples into the optical frame
(`sim.camera.lens`), clip the 3-D ring to the lens's field cone (nothing behind the camera or
beyond the calibrated field is projected), project through the lens, then clip the pixel
polygon to the image. The vertex count adapts to the disc's size in pixels so the chord
error stays below `tol_px`. Pure: numbers in, numbers out; the prepared `DiscOutlines` keeps
only caches of what never changes (rim samples per vertex count).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.camera.lens import Lens, LensError

MIN_VERTICES = 24
MAX_VERTICES = 720
# A visible sliver smaller than this (px^2) counts as not seen.
MIN_VISIBLE_AREA_PX2 = 1e-3
_NO_PIXELS = np.zeros((0, 2))
_NO_PIXELS.flags.writeable = False  # shared by every empty view


@dataclass(frozen=True)
class DiscView:
    """One disc as the stand-in's camera sees it.

    outline_px: the projected outline (n, 2), possibly beyond the image; empty when the disc
        is wholly outside the lens's field. visible_px: its part inside the image (m, 2).
    centroid_px: area centroid of the visible part, None when nothing is visible.
    area_px / full_area_px: areas of the visible part / of the whole outline.
    fully_visible: the whole disc is inside the field and the image.
    """

    name: str
    outline_px: np.ndarray
    visible_px: np.ndarray
    centroid_px: np.ndarray | None
    area_px: float
    full_area_px: float
    fully_visible: bool

    @property
    def visible(self) -> bool:
        return self.centroid_px is not None


@dataclass(frozen=True)
class FrameOutlines:
    """Every disc's outline from one pose, as a renderer paints them.

    outlines[i]: disc i's projected outline (n_i, 2), empty when outside the field;
    in_field[i]: its whole rim is inside the field cone; inside[i]: ... and the outline is
    inside the image. stacked: (k, n, 2) all outlines when every disc is inside the image
    (one array for the painter), else None; lo, hi: then each outline's smallest and largest
    (x, y), else empty.
    """

    outlines: list[np.ndarray]
    in_field: list[bool]
    inside: list[bool]
    stacked: np.ndarray | None = None
    lo: list[list[float]] = field(default_factory=list)
    hi: list[list[float]] = field(default_factory=list)


def area_and_centroid(polygon: np.ndarray) -> tuple[float, np.ndarray | None]:
    """Unsigned area and area centroid of a simple polygon (n, 2) (Green's theorem: the
    shoelace sums, about the polygon's first vertex for conditioning)."""
    if len(polygon) < 3:
        return 0.0, None
    origin = polygon[0]
    p = polygon - origin
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    twice_area = float(cross.sum())
    if abs(twice_area) < 2e-12:
        return 0.0, None
    moment = (cross[:, None] * (p + q)).sum(axis=0)
    return 0.5 * abs(twice_area), origin + moment / (3.0 * twice_area)


def stacked_area_centroids(polys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`area_and_centroid` over stacked polygons (..., n, 2): areas (...) and
    area centroids (..., 2), the same shoelace sums about each first vertex."""
    origin = polys[..., :1, :]
    p = polys - origin
    q = np.roll(p, -1, axis=-2)
    cross = p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1]
    twice = cross.sum(axis=-1)
    moment = (cross[..., None] * (p + q)).sum(axis=-2)
    return 0.5 * np.abs(twice), origin[..., 0, :] + moment / (3.0 * twice[..., None])


def clip_to_half_space(ring: np.ndarray, signed: np.ndarray) -> np.ndarray:
    """The part of a closed ring (n, d) where `signed` (one value per vertex) is >= 0, by one
    Sutherland-Hodgman pass: each vertex kept if inside, each crossing edge adds its
    interpolated crossing point, in ring order."""
    keep = signed >= 0.0
    if keep.all() or not keep.any():
        return ring if keep.all() else ring[:0]
    nxt = np.roll(ring, -1, axis=0)
    s_next = np.roll(signed, -1)
    crosses = keep != np.roll(keep, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, signed / (signed - s_next), 0.0)
    crossing = ring + t[:, None] * (nxt - ring)
    candidates = np.stack([ring, crossing], axis=1)  # (n, 2, d): vertex, then its edge's crossing
    return candidates[np.column_stack([keep, crosses])]


def clip_to_image(polygon: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    """The part of a pixel polygon (n, 2) inside the image rectangle (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = bounds
    for signed in (lambda p: p[:, 0] - x0, lambda p: x1 - p[:, 0],
                   lambda p: p[:, 1] - y0, lambda p: y1 - p[:, 1]):
        if len(polygon) == 0:
            break
        polygon = clip_to_half_space(polygon, signed(polygon))
    return polygon


class DiscOutlines:
    """The floor discs (centres (k, 3) NED, radii (k,) m) prepared for one stand-in lens."""

    def __init__(self, lens: Lens, centers_ned, radii_m, names: list[str],
                 tol_px: float = 0.02) -> None:
        centers = np.asarray(centers_ned, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(radii_m, dtype=np.float64).ravel()
        if not np.all(np.isfinite(centers)):
            raise LensError("disc centres must be finite")
        if len(radii) != len(centers) or not np.all(np.isfinite(radii) & (radii > 0)):
            raise LensError(f"need one positive finite radius per disc, got {radii.tolist()}")
        if len(names) != len(centers):
            raise LensError(f"need one name per disc: {len(centers)} discs, {len(names)} names")
        if not tol_px > 0:
            raise LensError(f"tol_px must be positive, got {tol_px!r}")
        self.lens = lens
        self.centers_ned = centers
        self.radii_m = radii
        self.names = list(names)
        self.tol_px = float(tol_px)
        self._rims: dict[int, np.ndarray] = {}

    def rims_ned(self, n: int) -> np.ndarray:
        """(k, n, 3) rim samples of every disc on the floor, n per disc (cached)."""
        rims = self._rims.get(n)
        if rims is None:
            angle = np.arange(n) * (2.0 * math.pi / n)
            ring = np.column_stack([np.cos(angle), np.sin(angle)])
            rims = np.repeat(self.centers_ned[:, None, :], n, axis=1)
            rims[:, :, :2] += self.radii_m[:, None, None] * ring
            if len(self._rims) < 64:
                self._rims[n] = rims
        return rims

    def outlines(self, position_ned, R_ned_body: np.ndarray) -> FrameOutlines:
        """Every disc's outline seen from a pose (body origin NED, attitude body -> NED)."""
        position = np.asarray(position_ned, dtype=np.float64).ravel()
        R = np.asarray(R_ned_body, dtype=np.float64)
        if position.shape != (3,) or R.shape != (3, 3):
            raise LensError("the pose needs a 3-vector position (NED, m) and a 3x3 attitude")
        # a sum of finite numbers is finite (one call each instead of isfinite + all)
        if not math.isfinite(float(position.sum()) + float(R.sum())):
            raise LensError(f"the pose is not finite: position {position.tolist()}")
        lens = self.lens
        pose = lens.pose(position, R)
        count = len(self.names)
        if count == 0:
            return FrameOutlines([], [], [])
        n, surely_in_field = self._vertex_count(pose.to_cam(self.centers_ned))
        rims = pose.to_cam(self.rims_ned(n))  # (k, n, 3), optical frame
        cos_field = lens.cos_field
        if surely_in_field:
            margin = None
            in_field = [True] * count
        else:  # signed angular margin of each sample to the field cone
            margin = rims[..., 2] - cos_field * np.linalg.norm(rims, axis=2)
            in_field = (margin.min(axis=1) >= 0.0).tolist()
        outlines: list[np.ndarray] = [_NO_PIXELS] * count
        inside = [False] * count
        whole = [i for i in range(count) if in_field[i]]
        x0, y0, x1, y1 = lens.image_bounds
        lo: list[list[float]] = []
        hi: list[list[float]] = []
        if whole:  # one lens call (and one bounds pass) for every ring wholly in the field
            projected = lens.project(rims if len(whole) == count else rims[whole])
            lo, hi = projected.min(axis=1).tolist(), projected.max(axis=1).tolist()
            for k, i in enumerate(whole):
                outlines[i] = projected[k]
                inside[i] = lo[k][0] >= x0 and lo[k][1] >= y0 and hi[k][0] <= x1 and \
                    hi[k][1] <= y1
        for i in range(count):
            if not in_field[i]:
                assert margin is not None
                ring = clip_to_half_space(rims[i], margin[i])
                ring = ring[ring[:, 2] > 0.0] if len(ring) else ring  # rounding at the cone
                if len(ring) >= 3:
                    outlines[i] = lens.project(ring)
        if len(whole) == count and all(inside):
            return FrameOutlines(outlines, in_field, inside, projected, lo, hi)
        return FrameOutlines(outlines, in_field, inside)

    def views(self, frame: FrameOutlines) -> list[DiscView]:
        """Each disc's visible part, area and area centroid, from its outline."""
        if frame.stacked is not None:  # every disc wholly in view: one vectorized pass
            areas, centroids = stacked_area_centroids(frame.stacked)
            if float(areas.min()) >= MIN_VISIBLE_AREA_PX2:
                return [DiscView(name, outline, outline, centroid, area, area, True)
                        for name, outline, centroid, area in zip(
                            self.names, frame.stacked, centroids, areas.tolist(), strict=True)]
        bounds = self.lens.image_bounds
        views = []
        for name, outline, in_field, inside in zip(self.names, frame.outlines, frame.in_field,
                                                   frame.inside, strict=True):
            full_area, centroid = area_and_centroid(outline)
            visible, area = outline, full_area
            if not inside and len(outline):
                visible = clip_to_image(outline, bounds)
                area, centroid = area_and_centroid(visible)
            if centroid is None or area < MIN_VISIBLE_AREA_PX2:
                views.append(DiscView(name, outline, _NO_PIXELS, None, 0.0, full_area, False))
            else:
                views.append(DiscView(name, outline, visible, centroid, area, full_area,
                                      in_field and inside))
        return views

    def project(self, position_ned, R_ned_body: np.ndarray) -> list[DiscView]:
        """Every disc seen from a pose: `views` of `outlines`."""
        return self.views(self.outlines(position_ned, R_ned_body))

    def _vertex_count(self, centres_cam: np.ndarray) -> tuple[int, bool]:
        """Vertices per rim for this pose, and whether every rim is surely in the field cone.

        The largest disc's radius in pixels is at most f R / (|c| - R) times the lens's
        local stretch at the angle theta off the axis (theta / sin theta for a fisheye's
        tangential direction, 1 / cos^2 theta for a pinhole), with 50 % allowed for the
        distortion; n vertices leave a chord sagitta of r (1 - cos(pi / n)) ~ r pi^2 / (2 n^2).
        A rim point p of a disc with centre c has p_z >= c_z - R and |p| <= |c| + R, so
        c_z - R >= cos_field (|c| + R) puts the whole rim inside the cone (1 um to spare).
        """
        lens = self.lens
        cos_field = lens.cos_field
        fisheye = lens.model == "fisheye"
        largest_px = 0.0
        surely_in = True
        for (x, y, z), radius in zip(centres_cam.tolist(), self.radii_m.tolist(), strict=True):
            rng = math.sqrt(x * x + y * y + z * z)
            if z - radius < cos_field * (rng + radius) + 1e-6:
                surely_in = False
            near = max(rng - radius, 1e-6)
            cos_t = min(max(z / near, cos_field), 1.0)
            if fisheye:
                theta = math.acos(cos_t)
                stretch = theta / math.sin(theta) if theta > 1e-6 else 1.0
            else:
                stretch = 1.0 / (cos_t * cos_t)
            largest_px = max(largest_px, 1.5 * lens.focal_px * radius / near * stretch)
        n = math.ceil(math.pi * math.sqrt(largest_px / (2.0 * self.tol_px)))
        return min(max(n, MIN_VERTICES), MAX_VERTICES), surely_in
