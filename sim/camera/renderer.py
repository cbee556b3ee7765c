"""The stand-in's downward camera: coloured floor discs rendered from the true pose.

Rendering has a budget of about 1 ms per 640x480 frame on one core, so it never touches the
whole frame with anything expensive:

- Lens distortion is applied to the disc *outlines* (`sim.camera.disc_outlines`, prepared
  once per camera and layout, projects finely sampled rims through the stand-in's own lens,
  `sim.camera.lens`: OpenCV straight from the calibration, never the companion's camera
  model), never to the image: a plain floor looks the same distorted or not, so no
  full-frame remap is needed.
- Each disc is filled only inside its bounding box, supersampled (up to 8x8 per pixel) and
  box-filtered down, so edge pixels carry their true area coverage and the rendered blob's
  intensity centroid matches the polygon's area centroid to a few hundredths of a pixel.
- Lighting (a mild vignette and a gradient) is a precomputed gain map; the floor image is
  precomputed with it, discs are shaded with the same map.
- Sensor noise comes from a precomputed bank of Gaussian noise split into positive and
  negative parts (uint8). Each frame reads the bank at a fresh random offset (seeded). The lit
  floor plus noise never saturates (checked at start-up), so the whole frame is made in ONE
  pass, a saturating add of a floor lowered by k and a bank of noise + k (k = the largest
  negative sample): exactly floor + noise. Only the discs' bounding boxes then get the
  general treatment (paint on a clean floor, then the two saturating noise adds), so the
  frame is identical, byte for byte, to copy + paint + add + subtract over the whole frame.
- Frames in which every disc is certainly outside the lens's field (e.g. sitting on the
  floor) skip the outline projection: a bounding-sphere test on the disc centres. Frames in
  which every disc is wholly in view are painted from the stacked outlines alone; the
  per-disc areas and centroids (`last_projections`) are made only if someone asks.

Output: (H, W, 3) uint8 BGR, a new array every frame (callers may keep it, e.g. a frame
server sending it in the background).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from companion.config import CameraConfig, TargetsConfig
from sim.camera.coverage import (
    FILL_GROWTH_PX,
    FILL_GROWTH_PX2,
    FIX_ONE,
    box_from_extent,
    fill_coverage,
    fixed_outline,
    supersample_factor,
)
from sim.camera.disc_outlines import DiscOutlines, DiscView, FrameOutlines
from sim.camera.lens import Lens
from sim.rotations import quat_to_matrix

# Extra bank length beyond one frame: the number of distinct noise offsets.
_NOISE_BANK_EXTRA = 1 << 20
# Pixels a shared box around all discs may add beyond twice their own boxes (each box costs
# a few calls; a pixel costs a few nanoseconds).
_UNION_SLACK_PX = 20_000
# Coverage (0..255) -> blend weights, float32 as `mask.astype(float32) * (1 / 255)` gives them.
_ALPHA = np.arange(256, dtype=np.float32)
_ALPHA *= 1.0 / 255.0
_BETA = 1.0 - _ALPHA


quat_wxyz_to_matrix = quat_to_matrix  # the renderer's name for it (docs/CONVENTIONS.md §2)


def _lighting_gain(width: int, height: int, vignette: float, gradient: float) -> np.ndarray:
    """Per-pixel brightness gain (H, W) float32: radial fall-off plus a diagonal gradient."""
    xs = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
    ys = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (height / 2)
    xx, yy = np.meshgrid(xs, ys)
    r2 = (xx * xx + yy * yy) / 2.0  # 1 at the corners
    return (1.0 - vignette * r2 + gradient * 0.5 * (xx - yy)).astype(np.float32)


class CameraRenderer:
    """Renders the configured floor pattern through the configured camera from a pose.

    camera: the calibration (intrinsics, distortion, mount), projected by `sim.camera.lens`.
    targets: the disc layout and colours (RGB in the config; rendered as BGR).
    rng: the stand-in's seeded generator; the noise bank and every per-frame offset come
        from it, so the same seed gives the same frames.
    noise_std: sensor noise in grey levels (0 disables it).
    """

    def __init__(
        self,
        camera: CameraConfig,
        targets: TargetsConfig,
        rng: np.random.Generator,
        noise_std: float = 2.0,
        *,
        floor_bgr: tuple[int, int, int] = (118, 124, 128),
        vignette: float = 0.25,
        gradient: float = 0.08,
        supersample: int = 8,
        tol_px: float = 0.02,
    ) -> None:
        self.lens = Lens(camera)
        if not (noise_std >= 0 and math.isfinite(noise_std)):
            raise ValueError(f"noise_std must be >= 0 grey levels, got {noise_std!r}")
        if not 1 <= int(supersample) <= 16:
            raise ValueError(f"supersample must be 1..16, got {supersample!r}")
        self.targets = targets
        self.rng = rng
        self.noise_std = float(noise_std)
        self.supersample = int(supersample)
        self.tol_px = float(tol_px)
        self.width, self.height = self.lens.width, self.lens.height
        self._centres = targets.points_inertial()
        self._radii = np.array([b.radius_m for b in targets.blobs])
        self._names = [b.name for b in targets.blobs]
        # the discs' rims, prepared once for this camera and layout
        self._projector = DiscOutlines(self.lens, self._centres, self._radii, self._names,
                                       tol_px=self.tol_px)

        self._gain = _lighting_gain(self.width, self.height, vignette, gradient)
        floor = np.asarray(floor_bgr, dtype=np.float32)
        self._floor = self._lit(floor)
        # Each disc's colour under the same lighting, precomputed: blending reads only the ROI.
        self._lit_discs = [self._lit(np.asarray(b.rgb[::-1], np.float32)) for b in targets.blobs]
        self._frame_bytes = self.width * self.height * 3
        self._noise_pos = self._noise_neg = None
        # One-pass noise (see the module docstring): floor - k and noise + k, when floor + noise
        # cannot saturate; None otherwise (a very dark or bright floor: two full passes).
        self._floor_low: np.ndarray | None = None
        self._noise_shifted: np.ndarray | None = None
        if self.noise_std > 0:
            noise = np.rint(rng.normal(0.0, self.noise_std, self._frame_bytes + _NOISE_BANK_EXTRA))
            self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
            self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
            k = int(self._noise_neg.max())
            top = int(self._noise_pos.max())
            if int(self._floor.min()) >= k and int(self._floor.max()) + top <= 255 and k + top <= 255:
                self._floor_low = self._floor - np.uint8(k)
                self._noise_shifted = (noise + k).astype(np.uint8)
        # A clean floor to paint discs on (restored after each frame, never handed out).
        self._canvas = self._floor.copy()
        self._empty_projections = [
            DiscView(name, np.zeros((0, 2)), np.zeros((0, 2)), None, 0.0, 0.0, False)
            for name in self._names
        ]
        self._last_projections: list[DiscView] | None = []
        self._last_outlines: FrameOutlines | None = None
        self._saw_nothing = True

    @property
    def projector(self) -> DiscOutlines:
        """The prepared projection every frame is rendered with (discs, lens, tol_px)."""
        return self._projector

    @property
    def last_projections(self) -> list[DiscView]:
        """Every disc as seen in the last frame (outline, visible part, area centroid).

        Made on first use when the frame did not need them (every disc wholly in view: it
        was painted from the outlines alone), from the same outlines: the same numbers."""
        if self._last_projections is None:
            assert self._last_outlines is not None
            self._last_projections = self._projector.views(self._last_outlines)
        return self._last_projections

    @property
    def floor_image(self) -> np.ndarray:
        """The empty, lit, noise-free floor (a read-only view)."""
        view = self._floor.view()
        view.flags.writeable = False
        return view

    def disc_colour_image(self, index: int) -> np.ndarray:
        """Disc `index`'s colour under the lighting, as a full frame (read-only view)."""
        view = self._lit_discs[index].view()
        view.flags.writeable = False
        return view

    def _lit(self, bgr: np.ndarray) -> np.ndarray:
        return np.clip(self._gain[..., None] * bgr + 0.5, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------------------ frames

    def render(self, position_ned, quat_wxyz) -> np.ndarray:
        """The frame seen from a pose: position (NED, m) and attitude [w, x, y, z] body->NED."""
        return self.render_matrix(position_ned, quat_wxyz_to_matrix(quat_wxyz))

    def render_matrix(self, position_ned, R_ned_body: np.ndarray) -> np.ndarray:
        """As `render`, with the attitude as a rotation matrix body -> NED."""
        # The cull test only pays on the floor: skip it while the last frame saw an outline.
        stack = None
        if self._saw_nothing and self._all_outside_field(position_ned, R_ned_body):
            self._last_projections = self._empty_projections
            painted = []
        else:
            outlines = self._projector.outlines(position_ned, R_ned_body)
            self._saw_nothing = not any(len(outline) for outline in outlines.outlines)
            if outlines.stacked is not None:
                stack = outlines  # every disc wholly in view: the stack is all it takes
                self._last_outlines = outlines
                self._last_projections = None
                painted = list(zip(outlines.stacked, self._lit_discs, strict=True))
            else:  # some disc is cut by the image border or the field: painted one by one
                projections = self._projector.views(outlines)
                self._last_projections = projections
                painted = [(proj.visible_px, lit) for proj, lit in zip(
                    projections, self._lit_discs, strict=True) if proj.visible]
        if self._noise_pos is None:
            frame = self._floor.copy()
            self._paint_discs(frame, painted, stack)
            return frame
        offset = int(self.rng.integers(0, _NOISE_BANK_EXTRA))
        end = offset + self._frame_bytes
        shape = self._floor.shape
        pos = self._noise_pos[offset:end].reshape(shape)
        neg = self._noise_neg[offset:end].reshape(shape)  # type: ignore[index]
        if self._floor_low is None:  # the general path: every pass over the whole frame
            frame = self._floor.copy()
            self._paint_discs(frame, painted, stack)
            cv2.add(frame, pos, dst=frame)
            cv2.subtract(frame, neg, dst=frame)
            return frame
        # The discs first: each disc's box painted on the clean floor and noised with the
        # saturating adds (a disc colour may saturate), into small patches. Boxes may
        # overlap: paint them all first, then noise each box from the canvas (idempotent),
        # then clean the canvas. This runs before the full-frame pass below, which streams
        # megabytes through the caches: the many small calls here find them warm.
        patches = []
        canvas = self._canvas
        boxes = self._paint_discs(canvas, painted, stack) if painted else []
        if boxes:
            # Outside the disc boxes the canvas is the floor, whose noised value the one-pass
            # add gives exactly: so one box around them all is as right as each box alone,
            # and far fewer calls when the discs are close together (as from a few metres up).
            area = sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1, _ in boxes)
            ux0, uy0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
            ux1, uy1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
            if len(boxes) > 1 and (ux1 - ux0) * (uy1 - uy0) <= 2 * area + _UNION_SLACK_PX:
                boxes = [(ux0, uy0, ux1, uy1, 0.0)]
            for x0, y0, x1, y1, _ in boxes:
                patch = cv2.add(canvas[y0:y1, x0:x1], pos[y0:y1, x0:x1])
                cv2.subtract(patch, neg[y0:y1, x0:x1], dst=patch)
                patches.append((x0, y0, x1, y1, patch))
            floor = self._floor
            for x0, y0, x1, y1, _ in boxes:  # only once every box is noised (they may overlap)
                canvas[y0:y1, x0:x1] = floor[y0:y1, x0:x1]
        # Then floor + noise in one pass (a new array: callers may keep it); numpy's plain
        # add, a little faster here than cv2.add, is exact: the start-up check rules out
        # overflow. The disc patches go on top.
        frame = np.add(self._floor_low, self._noise_shifted[offset:end].reshape(shape))  # type: ignore[index]
        for x0, y0, x1, y1, patch in patches:
            frame[y0:y1, x0:x1] = patch
        return frame

    def _all_outside_field(self, position_ned, R_ned_body: np.ndarray) -> bool:
        """True when every disc is certainly outside the field cone (nothing to project).

        A rim point p = c + r (cos t e_n + sin t e_e) of a horizontal disc (centre c, radius
        r) has, in the optical frame, depth p_z <= c_z + r |(A_nz, A_ez)| and range |p| >=
        |c| - r; when the first bound is below cos_limit times the second, every rim sample
        fails the projection's cone test, which then reports the disc empty. Sitting on the
        floor (discs edge-on) is the case this catches. Non-finite input answers False, so
        the projection reports it.
        """
        position = np.asarray(position_ned, dtype=np.float64).reshape(-1)
        R = np.asarray(R_ned_body, dtype=np.float64)
        cos_field = self.lens.cos_field
        if position.shape != (3,) or R.shape != (3, 3) or not cos_field > 0:
            return False
        pose = self.lens.pose(position, R)
        rel = pose.to_cam(self._centres)
        rng = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        radii = self._radii
        depth_max = rel[:, 2] + radii * math.hypot(pose.A[0, 2], pose.A[1, 2])
        # 1 um of margin for the rounding in the projection's own samples
        return bool(np.all(depth_max + 1e-6 < cos_field * (rng - radii)))

    def noise_free(self, position_ned, quat_wxyz) -> np.ndarray:
        """The same frame without sensor noise (draws nothing from the generator)."""
        saved, self._noise_pos = self._noise_pos, None
        try:
            return self.render(position_ned, quat_wxyz)
        finally:
            self._noise_pos = saved

    # ----------------------------------------------------------------------------- painting

    def _disc_box(self, polygon: np.ndarray) -> tuple[int, int, int, int, float] | None:
        """Pixel box (x0, y0, x1, y1), ends exclusive, whose area the outline touches, and the
        outline's width + height (px)."""
        lo = polygon.min(axis=0)
        hi = polygon.max(axis=0)
        return self._box_from_extent(lo[0], lo[1], hi[0], hi[1], float((hi - lo).sum()))

    def _box_from_extent(self, lox, loy, hix, hiy, span_px: float):
        return box_from_extent(lox, loy, hix, hiy, span_px, self.width, self.height)

    def _paint_discs(self, frame: np.ndarray, painted,
                     stack: FrameOutlines | None = None) -> list:
        """Paint every (polygon, lit) in `painted` into `frame`; returns the boxes painted.

        Outlines of one length (the common case: project_discs gives every fully visible
        disc the same vertex count) are prepared together, the same operations on a stacked
        array; the rest one by one. `stack`: the same polygons, already stacked with their
        bounds by the projection (every painted disc wholly in view).
        """
        boxes = []
        if stack is not None and stack.stacked is not None and len(painted) > 1:
            lo, hi = stack.lo, stack.hi
            spans = [(h[0] - lo_[0]) + (h[1] - lo_[1]) for lo_, h in zip(lo, hi, strict=True)]
            fixed = self._fixed_outlines(stack.stacked, lo, hi, spans)
            for (box, s, pts), (_, lit) in zip(fixed, painted, strict=True):
                if box is not None:
                    self._fill_and_blend(frame, pts, s, lit, box)
                    boxes.append(box)
            return boxes
        if len(painted) > 1 and len({len(poly) for poly, _ in painted}) == 1:
            polys = np.stack([poly for poly, _ in painted])
            lo = polys.min(axis=1)
            hi = polys.max(axis=1)
            spans = (hi - lo).sum(axis=1).tolist()
            fixed = self._fixed_outlines(polys, lo.tolist(), hi.tolist(), spans)
            for (box, s, pts), (_, lit) in zip(fixed, painted, strict=True):
                if box is not None:
                    self._fill_and_blend(frame, pts, s, lit, box)
                    boxes.append(box)
            return boxes
        for polygon, lit in painted:
            box = self._disc_box(polygon)
            if box is not None:
                self._paint_disc(frame, polygon, lit, box)
                boxes.append(box)
        return boxes

    def _factor(self, w: int, h: int) -> int:
        return supersample_factor(w, h, self.supersample)

    def _fixed_outlines(self, polys: np.ndarray, lo, hi, spans) -> list:
        """(box, factor, fixed-point sub-pixel outline) per stacked outline (k, n, 2); the
        same arithmetic as `_paint_disc`, element for element."""
        k = len(polys)
        boxes = [self._box_from_extent(lo[i][0], lo[i][1], hi[i][0], hi[i][1], spans[i])
                 for i in range(k)]
        # per outline: x offset, y offset, factor, shrink scale (1: none), in one array
        params, ss, shrink = [], [], []
        for box in boxes:
            if box is None:  # nothing to paint: any harmless numbers
                params.append((0.0, 0.0, 1.0, 1.0))
                ss.append(1)
                shrink.append(False)
                continue
            x0, y0, x1, y1, span_px = box
            s = self._factor(x1 - x0, y1 - y0)
            ss.append(s)
            radius = span_px * s * 0.25
            big = radius > 2.0
            shrink.append(big)
            params.append((x0 - 0.5, y0 - 0.5, float(s),
                           1.0 - (FILL_GROWTH_PX + FILL_GROWTH_PX2 / radius) / radius
                           if big else 1.0))
        table = np.array(params).reshape(k, 1, 4)
        pts = (polys - table[:, :, 0:2]) * table[:, :, 2:3] - 0.5
        if any(shrink):
            centre = pts.sum(axis=1, keepdims=True) / polys.shape[1]
            shrunk = centre + (pts - centre) * table[:, :, 3:4]
            pts = shrunk if all(shrink) else np.where(
                np.array(shrink).reshape(k, 1, 1), shrunk, pts)
        fixed = (pts * FIX_ONE).astype(np.int32)
        return [(boxes[i], ss[i], fixed[i]) for i in range(k)]

    def _paint_disc(self, frame: np.ndarray, polygon: np.ndarray, lit: np.ndarray,
                    box: tuple[int, int, int, int, float]) -> None:
        """Blend one disc into its bounding box with supersampled area coverage.

        lit: the disc's colour under the lighting, a full frame (only its ROI is read).
        """
        x0, y0, x1, y1, _ = box
        s = self._factor(x1 - x0, y1 - y0)
        self._fill_and_blend(frame, fixed_outline(polygon, box, s), s, lit, box)

    def _fill_and_blend(self, frame: np.ndarray, fixed_pts: np.ndarray, s: int,
                        lit: np.ndarray, box) -> None:
        """Fill the fixed-point sub-pixel outline at factor s, box-filter it down to area
        coverage and blend the lit colour into the frame's box by it."""
        x0, y0, x1, y1, _ = box
        w, h = x1 - x0, y1 - y0
        mask = fill_coverage(fixed_pts, w, h, s)
        # coverage / 255 and its complement, by table (the same float32 values as computing)
        roi = frame[y0:y1, x0:x1]
        cv2.blendLinear(lit[y0:y1, x0:x1], roi, _ALPHA[mask], _BETA[mask], dst=roi)
