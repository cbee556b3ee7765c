"""What a camera sees of a floor disc: its outline in pixels and the outline's area centroid.

A vision pipeline measures the centroid of the blob it segments, and that is the area centroid
of the disc's *projected outline*, not the projection of the disc's centre (perspective and lens
distortion both move them apart). This module computes that outline and centroid from a pose,
so the renderer paints exactly this shape and the goal feature q* can be computed from what the
vision will measure at the goal.

Method: sample the circle in NED, move the samples to the optical frame, clip the 3-D polygon to
a cone a little wider than the image's field of view (so nothing behind the camera, or far
outside the lens's calibrated range, is projected), project with the camera model (distortion
included), then clip the pixel polygon to the image rectangle and take its shoelace centroid.
The vertex count adapts to the disc's size in pixels so that the chord error stays below a
tolerance (0.01 px by default).

Pixel convention: OpenCV's, pixel centres at integer coordinates, so the image covers
[-0.5, W - 0.5] x [-0.5, H - 0.5] and `cv2.moments` of a rendered mask agrees with these
centroids. Pure functions: numbers in, numbers out. `DiscProjector` is `project_discs` prepared
once for a camera and a disc layout (the renderer projects every frame with one); it keeps only
caches of what never changes, so its answers do not depend on what it projected before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.camera_model import CameraModel
from companion.core.errors import CameraModelError, CoreError, require_finite
from companion.core.field_of_view import field_limit_cos, image_rect
from companion.core.polygon import (
    batched_area_centroid,
    batched_areas,
    clip_half_plane,
    clip_polygon_to_rect,
    polygon_area_centroid,
)

# The geometry helpers live in polygon.py and field_of_view.py and are re-exported: the
# renderer and the tests take the whole projection API from this module.
__all__ = [
    "MIN_VISIBLE_AREA_PX2", "DiscNotVisible", "DiscProjection", "DiscProjector", "OutlineStack",
    "area_centroids_px", "clip_polygon_to_rect", "field_limit_cos", "image_rect",
    "measured_rays_body", "polygon_area_centroid", "project_disc", "project_discs",
    "project_targets",
]

# Smallest visible area that counts as "seen" (px^2): a sliver below this is noise for a detector.
MIN_VISIBLE_AREA_PX2 = 1e-3
MIN_VERTICES = 24
MAX_VERTICES = 720


class DiscNotVisible(CoreError):
    """A disc the caller needs is not (wholly) in the image from this pose."""


@dataclass(frozen=True)
class DiscProjection:
    """One disc as the camera sees it.

    outline_px: the projected outline (n, 2), possibly extending beyond the image; empty when
        the disc is wholly outside the camera's field.
    visible_px: the outline clipped to the image rectangle (m, 2); empty when not in the image.
    centroid_px: area centroid of the visible part (2,), or None when nothing is visible.
    area_px: area of the visible part; full_area_px: area of the whole projected outline.
    fully_visible: the whole disc is in front of the camera and inside the image.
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


# ------------------------------------------------------------------------------ the projection


@dataclass(frozen=True)
class OutlineStack:
    """The outlines of the discs wholly in view from one pose, stacked.

    outlines: (k, n, 2) pixels, row j is the `outline_px` (and `visible_px`) of disc
    `discs[j]`; lo, hi: each row's smallest and largest (x, y).
    """

    outlines: np.ndarray
    discs: list[int]
    lo: list[tuple[float, float]]
    hi: list[tuple[float, float]]

_UNIT_CIRCLES: dict[int, np.ndarray] = {}


def _unit_circle(n: int) -> np.ndarray:
    """(n, 2) cos/sin samples, cached: the renderer asks for the same few counts every frame."""
    circle = _UNIT_CIRCLES.get(n)
    if circle is None:
        phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        circle = np.column_stack([np.cos(phi), np.sin(phi)])
        if len(_UNIT_CIRCLES) < 64:
            _UNIT_CIRCLES[n] = circle
    return circle


def _circle_ned(center_ned: np.ndarray, radius_m: float, n: int) -> np.ndarray:
    pts = np.empty((n, 3))
    pts[:, :2] = center_ned[:2] + radius_m * _unit_circle(n)
    pts[:, 2] = center_ned[2]
    return pts


def _ned_to_cam(camera: CameraModel, position_ned: np.ndarray, R_ned_body: np.ndarray):
    """The affine map NED -> optical frame as (A, b): p_cam = p_ned @ A + b."""
    A = R_ned_body @ camera.R_body_cam
    b = -(position_ned @ A) - camera.t_body_cam @ camera.R_body_cam
    return A, b


def _vertex_count(r_px: float, tol_px: float) -> int:
    """Enough vertices that the chord sagitta r (1 - cos(pi/n)) stays below tol_px."""
    n = math.ceil(math.pi * math.sqrt(max(r_px, 0.0) / (2.0 * tol_px)))
    return int(min(max(n, MIN_VERTICES), MAX_VERTICES))


def _finish(camera, name, pts_cam, cos_limit, rect) -> DiscProjection:
    """Clip one disc's optical-frame outline to the field cone, project, clip to the image."""
    empty = np.zeros((0, 2))
    in_field = pts_cam[:, 2] - cos_limit * np.sqrt(np.einsum("ij,ij->i", pts_cam, pts_cam))
    whole_in_field = bool(in_field.min() >= 0.0)
    if not whole_in_field:
        pts_cam = clip_half_plane(pts_cam, in_field)
        # Interpolation onto the cone can land a hair outside it; keep z strictly positive.
        if len(pts_cam):
            pts_cam = pts_cam[pts_cam[:, 2] > 0]
        if len(pts_cam) < 3:
            return DiscProjection(name, empty, empty, None, 0.0, 0.0, False)
    outline = camera.project_cam(pts_cam)
    return _from_outline(name, outline, whole_in_field, rect)


def _from_outline(name, outline, whole_in_field, rect) -> DiscProjection:
    empty = np.zeros((0, 2))
    full_area, full_centroid = polygon_area_centroid(outline)
    lo = outline.min(axis=0)
    hi = outline.max(axis=0)
    inside = lo[0] >= rect[0] and lo[1] >= rect[1] and hi[0] <= rect[2] and hi[1] <= rect[3]
    if inside:
        visible, area, centroid = outline, full_area, full_centroid
    else:
        visible = clip_polygon_to_rect(outline, *rect)
        area, centroid = polygon_area_centroid(visible)
    if centroid is None or area < MIN_VISIBLE_AREA_PX2:
        return DiscProjection(name, outline, empty, None, 0.0, full_area, False)
    return DiscProjection(name, outline, visible, centroid, area, full_area, whole_in_field and inside)


class DiscProjector:
    """`project_discs` prepared for one camera and one set of discs (the renderer's form).

    Everything that does not change from frame to frame is worked out once: the discs' rim
    samples in NED for each vertex count used, the field cone, the image rectangle and the
    lens terms. A frame then costs a handful of vectorised calls: one affine map of every
    disc's rim to the optical frame, one lens call for every outline wholly in the field,
    one batched shoelace. `project_discs` is this, built for one call.

    centers_ned (n, 3), radii_m (n,): the discs; names: one per disc (default "0", "1", ...);
    tol_px: chord error allowed on the outline; cos_limit: from `field_limit_cos(camera)`.
    """

    def __init__(
        self,
        camera: CameraModel,
        centers_ned: np.ndarray,
        radii_m: np.ndarray,
        *,
        names: list[str] | None = None,
        tol_px: float = 0.01,
        cos_limit: float | None = None,
    ) -> None:
        centers = np.asarray(centers_ned, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(radii_m, dtype=np.float64).ravel()
        require_finite("disc centres", centers)
        if radii.size != len(centers) or not np.all(radii > 0) or not np.all(np.isfinite(radii)):
            raise CameraModelError(f"need one positive finite radius per disc, got {radii.tolist()}")
        if not tol_px > 0:
            raise CameraModelError(f"tol_px must be positive, got {tol_px!r}")
        if camera.kind not in ("fisheye", "pinhole"):
            raise CameraModelError("the ideal spherical camera has no pixels")
        self.camera = camera
        self.names = list(names) if names is not None else [str(i) for i in range(len(centers))]
        if len(self.names) != len(centers):
            raise CameraModelError(f"need one name per disc: {len(centers)} discs, "
                                   f"{len(self.names)} names")
        self.tol_px = float(tol_px)
        self.cos_limit = field_limit_cos(camera) if cos_limit is None else float(cos_limit)
        self._centers = centers
        self._radii = radii
        self._radii_list = radii.tolist()
        self._rect = image_rect(camera)
        self._fisheye = camera.kind == "fisheye"
        self._K, self._dist = camera.K, camera.dist
        self._zero = np.zeros(3)
        self._focal_px = float(max(camera.K[0, 0], camera.K[1, 1]))
        self._R_body_cam = camera.R_body_cam
        self._t_cam = camera.t_body_cam @ camera.R_body_cam  # the mount offset, optical frame
        self._rims: dict[int, np.ndarray] = {}

    @property
    def centers_ned(self) -> np.ndarray:
        """The discs' centres (n, 3), NED."""
        return self._centers

    @property
    def radii_m(self) -> np.ndarray:
        """The discs' radii (n,), m."""
        return self._radii

    def rim_samples(self, n: int) -> np.ndarray:
        """(discs, n, 3) rim samples in NED for n vertices (cached: few counts recur)."""
        rims = self._rims.get(n)
        if rims is None:
            centers = self._centers
            rims = np.empty((len(centers), n, 3))
            rims[:, :, :2] = centers[:, None, :2] + self._radii[:, None, None] * _unit_circle(n)
            rims[:, :, 2] = centers[:, None, 2]
            if len(self._rims) < 64:
                self._rims[n] = rims
        return rims

    def project(self, position_ned: np.ndarray, R_ned_body: np.ndarray) -> list[DiscProjection]:
        """Every disc seen from a pose (body origin in NED, rotation body -> NED)."""
        return self.project_stacked(position_ned, R_ned_body)[0]

    def project_stacked(
        self, position_ned: np.ndarray, R_ned_body: np.ndarray
    ) -> tuple[list[DiscProjection], OutlineStack | None]:
        """`project`, plus the outlines of the discs wholly in view as one stacked array
        with their pixel bounds (None when there is none): a renderer needs no restacking."""
        results, stack = self._project(position_ned, R_ned_body, lean=False)
        return results, stack  # type: ignore[return-value]

    def project_outlines(
        self, position_ned: np.ndarray, R_ned_body: np.ndarray
    ) -> tuple[list[DiscProjection] | None, OutlineStack | None]:
        """`project_stacked` for a renderer: when every disc is wholly in view (the stack
        holds them all, in order), the per-disc projections are not made and None stands
        in their place; `project_stacked` of the same pose gives them, and this very stack.
        Otherwise exactly `project_stacked`."""
        return self._project(position_ned, R_ned_body, lean=True)

    def _project(self, position_ned, R_ned_body, lean: bool):
        position = np.asarray(position_ned, dtype=np.float64).ravel()
        R = np.asarray(R_ned_body, dtype=np.float64).reshape(3, 3)
        require_finite("camera position", position)
        require_finite("attitude", R)
        if position.size != 3:
            raise CameraModelError("the position must be a 3-vector (NED, m)")
        names = self.names
        count = len(names)
        cos_limit, rect = self.cos_limit, self._rect
        # NED -> optical frame as p_cam = p_ned @ A + b
        A = R @ self._R_body_cam
        b = -(position @ A) - self._t_cam
        if count == 0:
            return [], None

        # One vertex count for all discs (vectorizes everything), from an upper bound on the
        # largest disc's radius in pixels: no lens call needed.
        bound_px, all_in_cone = self._radius_px_bound((self._centers @ A + b).tolist())
        n = _vertex_count(bound_px, self.tol_px)
        rims = self.rim_samples(n) @ A + b  # (discs, n, 3) in the optical frame
        if all_in_cone:
            disc_in_field = [True] * count  # every sample passes the test below
        else:
            in_field = rims[..., 2] - cos_limit * np.sqrt(np.einsum("dij,dij->di", rims, rims))
            disc_in_field = (in_field.min(axis=1) >= 0.0).tolist()

        results: list[DiscProjection | None] = [None] * count
        easy = [i for i in range(count) if disc_in_field[i]]
        for i in range(count):
            if not disc_in_field[i]:
                results[i] = _finish(self.camera, names[i], rims[i], cos_limit, rect)
        if not easy:
            return results, None
        pts = rims if len(easy) == count else rims[easy]
        # The lens call of CameraModel.project_cam, for every outline wholly in the field at
        # once (samples inside the cone are in front of the camera).
        if self._fisheye:
            # fisheye.projectPoints with a zero pose is x/z, y/z then distortPoints: the same
            # operations, bit for bit (checked in the tests), without the Jacobian
            # (2n x 15) that the Python binding always has projectPoints compute.
            normalized = pts[..., :2] / pts[..., 2:3]
            out = cv2.fisheye.distortPoints(normalized.reshape(-1, 1, 2), self._K, self._dist)
        else:
            out, _ = cv2.projectPoints(pts.reshape(-1, 3), self._zero, self._zero, self._K,
                                       self._dist)
        outlines = out.reshape(len(easy), n, 2)
        x_lo, y_lo = outlines.min(axis=1).T.tolist()
        x_hi, y_hi = outlines.max(axis=1).T.tolist()
        x_min, y_min, x_max, y_max = rect
        inside = [x_lo[k] >= x_min and y_lo[k] >= y_min and x_hi[k] <= x_max
                  and y_hi[k] <= y_max for k in range(len(easy))]
        # Lean: every disc in the field and inside the image leaves only the area test (the
        # same numbers as batched_area_centroid's), and no per-disc results.
        if lean and len(easy) == count and all(inside) and all(
                a >= MIN_VISIBLE_AREA_PX2 for a in batched_areas(outlines)):
            return None, OutlineStack(outlines, list(range(count)),
                                      list(zip(x_lo, y_lo, strict=True)),
                                      list(zip(x_hi, y_hi, strict=True)))
        areas, centroids = batched_area_centroid(outlines)
        whole: list[int] = []  # rows of `outlines` wholly in view
        for k, i in enumerate(easy):
            outline = outlines[k]
            area = areas[k]
            if inside[k] and area >= MIN_VISIBLE_AREA_PX2:
                results[i] = DiscProjection(names[i], outline, outline, np.array(centroids[k]),
                                            area, area, True)
                whole.append(k)
            else:
                results[i] = _from_outline(names[i], outline, True, rect)
        if not whole:
            return results, None
        if len(whole) < len(easy):
            outlines = outlines[whole]
        stack = OutlineStack(
            outlines, [easy[k] for k in whole], [(x_lo[k], y_lo[k]) for k in whole],
            [(x_hi[k], y_hi[k]) for k in whole])
        return results, stack

    def _radius_px_bound(self, centres_cam: list[list[float]]) -> tuple[float, bool]:
        """An upper bound on the largest disc's radius in pixels (sets the vertex count),
        and whether every disc is certainly inside the field cone.

        Seen face-on at range |p| and angle theta off the axis, a radius R spans at most
        f R / |p| times the lens's largest local stretch there: theta / sin(theta) for a
        fisheye, 1 / cos^2(theta) for a pinhole; distortion is allowed 50 %. A rim point p of
        a disc of centre c has p_z >= c_z - R and |p| <= |c| + R, so c_z - R >= cos_limit
        (|c| + R) puts the whole rim in the cone (1 um of margin for rounding). Plain floats:
        a few discs, a few numbers each.
        """
        cos_limit = self.cos_limit
        bound = 0.0
        all_in_cone = True
        for (x, y, z), radius in zip(centres_cam, self._radii_list, strict=True):
            rng = math.sqrt(x * x + y * y + z * z)
            if all_in_cone and z - radius < cos_limit * (rng + radius) + 1e-6:
                all_in_cone = False
            near = max(rng - radius, 1e-6)
            cos_t = min(max(z / near, cos_limit), 1.0)
            if self._fisheye:
                theta = math.acos(cos_t)
                stretch = theta / max(math.sin(theta), 1e-6) if theta > 1e-6 else 1.0
            else:
                stretch = 1.0 / (cos_t * cos_t)
            bound = max(bound, 1.5 * self._focal_px * radius / near * stretch)
        return bound, all_in_cone


def project_discs(
    camera: CameraModel,
    centers_ned: np.ndarray,
    radii_m: np.ndarray,
    position_ned: np.ndarray,
    R_ned_body: np.ndarray,
    *,
    names: list[str] | None = None,
    tol_px: float = 0.01,
    cos_limit: float | None = None,
) -> list[DiscProjection]:
    """Project horizontal discs (centres (n, 3) in NED, radii in m) seen from a pose.

    position_ned: the body origin in NED; R_ned_body: rotation body -> NED. cos_limit: from
    `field_limit_cos(camera)`. Projecting every frame with one camera and one disc set, keep
    a `DiscProjector` instead (this builds one per call).
    """
    projector = DiscProjector(camera, centers_ned, radii_m, names=names, tol_px=tol_px,
                              cos_limit=cos_limit)
    return projector.project(position_ned, R_ned_body)


def project_disc(
    camera: CameraModel,
    center_ned: np.ndarray,
    radius_m: float,
    position_ned: np.ndarray,
    R_ned_body: np.ndarray,
    *,
    name: str = "",
    tol_px: float = 0.01,
    cos_limit: float | None = None,
) -> DiscProjection:
    """One horizontal disc (centre in NED, radius in m) seen from a pose; see project_discs."""
    if not (isinstance(radius_m, (int, float)) and math.isfinite(radius_m) and radius_m > 0):
        raise CameraModelError(f"disc radius must be positive and finite, got {radius_m!r}")
    return project_discs(
        camera, np.asarray(center_ned, dtype=np.float64).reshape(1, 3), np.array([radius_m]),
        position_ned, R_ned_body, names=[name], tol_px=tol_px, cos_limit=cos_limit,
    )[0]


def project_targets(
    camera: CameraModel,
    targets,  # companion.config.TargetsConfig
    position_ned: np.ndarray,
    R_ned_body: np.ndarray,
    *,
    tol_px: float = 0.01,
    cos_limit: float | None = None,
) -> list[DiscProjection]:
    """Every configured disc (floor z = 0, pattern yaw applied) as seen from a pose."""
    radii = np.array([blob.radius_m for blob in targets.blobs])
    return project_discs(
        camera, targets.points_inertial(), radii, position_ned, R_ned_body,
        names=[blob.name for blob in targets.blobs], tol_px=tol_px, cos_limit=cos_limit,
    )


def area_centroids_px(
    camera: CameraModel,
    targets,  # companion.config.TargetsConfig
    position_ned: np.ndarray,
    R_ned_body: np.ndarray,
    *,
    require_whole: bool = True,
    tol_px: float = 0.01,
) -> np.ndarray:
    """Pixel centroids (n, 2), in target order, that a vision centroid measures from a pose.

    Raises DiscNotVisible naming the discs that are not (wholly, with require_whole) in view.
    Feed the result to `camera.pixels_to_rays_body` to get the rays of eq. 6 (e.g. for q*).
    """
    projections = project_targets(camera, targets, position_ned, R_ned_body, tol_px=tol_px)
    missing = [
        p.name for p in projections if not (p.fully_visible if require_whole else p.visible)
    ]
    if missing:
        what = "wholly in view" if require_whole else "visible"
        raise DiscNotVisible(f"discs not {what} from {np.round(position_ned, 3).tolist()}: {missing}")
    return np.array([p.centroid_px for p in projections])


def measured_rays_body(
    camera: CameraModel,
    targets,  # companion.config.TargetsConfig
    position_ned: np.ndarray,
    R_ned_body: np.ndarray,
    *,
    tol_px: float = 0.01,
) -> np.ndarray:
    """Unit rays (n, 3) in the body frame that the vision pipeline measures from a pose.

    The rays of the discs' area centroids through the camera model (eq. 6 applied to what a
    centroid detector sees), so a goal feature q* built from them carries the same
    perspective/distortion bias as the features measured in flight. Raises DiscNotVisible.
    """
    pixels = area_centroids_px(camera, targets, position_ned, R_ned_body, tol_px=tol_px)
    return camera.pixels_to_rays_body(pixels)
