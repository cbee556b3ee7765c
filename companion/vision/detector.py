"""Colour blob detection with sub-pixel centroids.

Pipeline (per target colour, inside a window of the frame):
  1. HSV segmentation: hue within a tolerance of the target's configured colour, saturation and
     value above minima (the grey floor has no saturation; anti-aliased rims keep their hue).
  2. Optional opening (only for blobs large enough to survive it), connected components.
  3. Gates: coverage-weighted area, and for blobs big enough to have a measurable shape:
     circularity, fill ratio against the moment-equivalent ellipse, aspect ratio. Blobs that
     touch the image border are rejected (a truncated disc has a biased centroid).
  4. Sub-pixel centroid: a soft coverage mask alpha = (pixel - floor) . (target - floor) /
     |target - floor|^2 (the floor colour measured on the window's border), taken over the
     hard mask dilated by a few pixels; the centroid is alpha's first moment. For an
     anti-aliased rendering (and a real lens's blur) alpha is the pixel's coverage by the disc,
     so this is an unbiased estimate of the disc's *area centroid*; pixel noise averages out
     instead of flipping pixels in and out of a hard mask.

Full-frame acquisition (when a target is lost) segments all saturated pixels once, proposes
candidate regions with `cv2.findContours` (much cheaper than a full-frame connected-components
pass) and measures each candidate in a small window as above.

Coordinates: OpenCV's pixel convention, the centre of pixel (row i, column j) is (x=j, y=i),
the same convention as `cv2.projectPoints` and `CameraModel`.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from companion.config import ConfigError, TargetsConfig
from companion.vision.config import VisionConfig

# (x0, y0, x1, y1): a half-open pixel rectangle, x1/y1 exclusive.
Rect = tuple[int, int, int, int]

_ALPHA_CLIP = (-0.5, 1.5)  # symmetric about 0.5: noise is never clipped, outliers are


_HSV_VECTOR_WIDTH = 64  # OpenCV's BGR->HSV is vectorised from this row width on

class VisionError(ValueError):
    """Base of the vision errors: the message says what is wrong."""


class FrameError(VisionError):
    """A frame is missing, empty, of the wrong type, channel count or size."""


def validate_frame(frame: object, width_px: int | None = None, height_px: int | None = None
                   ) -> np.ndarray:
    """Return `frame` (made contiguous if it was a strided view) if it is a usable 8-bit
    3-channel image of the expected size, else raise FrameError saying what is wrong (never a
    traceback from deep inside OpenCV)."""
    if frame is None:
        raise FrameError("no frame (got None): the camera returned nothing")
    if not isinstance(frame, np.ndarray):
        raise FrameError(f"a frame must be a numpy image array, got {type(frame).__name__}")
    if frame.size == 0:
        raise FrameError(f"empty frame (shape {frame.shape})")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise FrameError(f"a frame must be a 3-channel colour image (H, W, 3), got shape {frame.shape}")
    if frame.dtype != np.uint8:
        raise FrameError(f"a frame must be 8-bit (uint8), got {frame.dtype}")
    h, w = frame.shape[:2]
    if (width_px is not None and w != width_px) or (height_px is not None and h != height_px):
        raise FrameError(
            f"frame is {w}x{h} but the camera is configured as {width_px}x{height_px}"
            " (check camera.width_px / camera.height_px or the calibration)"
        )
    if not frame.flags.c_contiguous:  # e.g. a channel-reversed view: OpenCV needs rows
        frame = np.ascontiguousarray(frame)
    return frame


# ------------------------------------------------------------------------------ colours


@dataclass(frozen=True)
class ColourSpec:
    """The segmentation range of one target, in OpenCV's 8-bit full-range HSV (hue 0-255)."""

    name: str
    colour: tuple[float, float, float]  # the target colour in the frame's channel order
    hue: float  # 0-256 (HSV_FULL scale)
    hue_tol: float
    sat_min: int
    val_min: int
    radius_m: float
    saturation: float = 255.0  # the target colour's own saturation (0-255)

    def hue_ranges(self) -> list[tuple[int, int]]:
        """Inclusive hue intervals (split in two when the range wraps past red)."""
        lo, hi = self.hue - self.hue_tol, self.hue + self.hue_tol
        if lo < 0:
            return [(0, int(math.floor(hi))), (int(math.ceil(lo + 256)), 255)]
        if hi > 255:
            return [(int(math.ceil(lo)), 255), (0, int(math.floor(hi - 256)))]
        return [(int(math.ceil(lo)), int(math.floor(hi)))]

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """255 where a pixel of an HSV_FULL image is of this colour."""
        ranges = self.hue_ranges()
        lo, hi = ranges[0]
        m = cv2.inRange(hsv, (lo, self.sat_min, self.val_min), (hi, 255, 255))
        for lo, hi in ranges[1:]:
            m |= cv2.inRange(hsv, (lo, self.sat_min, self.val_min), (hi, 255, 255))
        return m


def _hue_full(rgb: Sequence[int]) -> tuple[float, float]:
    h, s, _ = colorsys.rgb_to_hsv(*(c / 255.0 for c in rgb))
    return h * 256.0, s * 255.0


def colour_specs(targets: TargetsConfig, vision: VisionConfig) -> tuple[ColourSpec, ...]:
    """Derive each target's HSV range from its rgb and the vision config.

    Raises ConfigError when an override names an unknown target, a target colour is too grey
    to segment, or two targets' hue ranges overlap (they could not be told apart).
    """
    names = [b.name for b in targets.blobs]
    unknown = sorted(set(vision.colours) - set(names))
    if unknown:
        raise ConfigError(
            f"vision.colours: no target named {', '.join(map(repr, unknown))} "
            f"(targets are {', '.join(names)})"
        )
    specs = []
    for blob in targets.blobs:
        over = vision.colours.get(blob.name)
        hue, sat = _hue_full(blob.rgb)
        tol = vision.hue_tol_deg * 256.0 / 360.0
        sat_min, val_min = vision.sat_min, vision.val_min
        if over is not None:
            if over.hue_deg is not None:
                hue = over.hue_deg * 256.0 / 360.0
            if over.hue_tol_deg is not None:
                tol = over.hue_tol_deg * 256.0 / 360.0
            sat_min = over.sat_min if over.sat_min is not None else sat_min
            val_min = over.val_min if over.val_min is not None else val_min
        if sat < sat_min * 1.2 and (over is None or over.hue_deg is None):
            raise ConfigError(
                f"targets.blobs {blob.name!r}: colour {list(blob.rgb)} is too grey to separate "
                f"from the floor (saturation {sat:.0f} vs vision.sat_min {sat_min}); use a more "
                "saturated colour or lower vision.sat_min"
            )
        r, g, b = (float(c) for c in blob.rgb)
        colour = (b, g, r) if vision.channel_order == "bgr" else (r, g, b)
        specs.append(ColourSpec(blob.name, colour, hue, tol, sat_min, val_min, blob.radius_m,
                                sat))
    for i, a in enumerate(specs):
        for b in specs[i + 1:]:
            gap = abs(a.hue - b.hue) % 256.0
            gap = min(gap, 256.0 - gap)
            if gap < a.hue_tol + b.hue_tol:
                raise ConfigError(
                    f"vision: the hue ranges of targets {a.name!r} and {b.name!r} overlap "
                    f"({gap * 360 / 256:.0f} deg apart, tolerances "
                    f"{a.hue_tol * 360 / 256:.0f}+{b.hue_tol * 360 / 256:.0f} deg); "
                    "lower vision.hue_tol_deg or choose more distinct colours"
                )
    return tuple(specs)


# ------------------------------------------------------------------------------ blobs


@dataclass(frozen=True)
class Blob:
    """One connected blob of a target's colour, measured at sub-pixel precision."""

    name: str
    x_px: float
    y_px: float
    area_px2: float  # coverage-weighted area (sum of alpha, normalized by the blob's contrast)
    pixel_count: int  # pixels in the hard mask
    contrast: float  # alpha of the blob's fully covered pixels (1 = the configured colour)
    circularity: float | None  # None when too small to measure
    fill_ratio: float | None
    aspect: float | None
    bbox: Rect
    rejected: str | None = None  # why the gates refused it, None when accepted

    @property
    def radius_px(self) -> float:
        return math.sqrt(max(self.area_px2, 0.0) / math.pi)

    @property
    def confidence(self) -> float:
        """0..1: contrast times shape quality (an unmeasurable shape counts 0.75)."""
        contrast = min(max(self.contrast, 0.0), 1.0)
        if self.circularity is None or self.fill_ratio is None:
            shape = 0.75
        else:
            shape = min(1.0, self.circularity / 0.85) * max(0.0, 1.0 - abs(1.0 - self.fill_ratio))
        return round(contrast * shape, 3)


def clip_rect(rect: Rect, width: int, height: int) -> Rect:
    x0, y0, x1, y1 = rect
    return max(0, x0), max(0, y0), min(width, x1), min(height, y1)


def window_around(x: float, y: float, half: float, width: int, height: int) -> Rect:
    """The window of half-size `half` centred on (x, y), clipped to the image."""
    h = int(math.ceil(half))
    xi, yi = int(round(x)), int(round(y))
    return clip_rect((xi - h, yi - h, xi + h + 1, yi + h + 1), width, height)


def hsv_of_window(frame: np.ndarray, x0: int, y0: int, x1: int, y1: int,
                  conversion: int = cv2.COLOR_BGR2HSV_FULL) -> np.ndarray:
    """HSV_FULL (`conversion`: from BGR or RGB) of frame[y0:y1, x0:x1] (a view).

    Speed only: OpenCV converts rows narrower than 64 pixels one pixel at a time (about
    7 ns per pixel here) and wider rows vectorised (about 1 ns), so a narrow window is
    converted with its rows widened to 64 pixels inside the image and cut back. The
    conversion is per pixel: the values are the same.
    """
    W = frame.shape[1]
    if x1 - x0 >= _HSV_VECTOR_WIDTH or W < _HSV_VECTOR_WIDTH:
        return cv2.cvtColor(frame[y0:y1, x0:x1], conversion)
    wx0 = max(0, min(x0 - (_HSV_VECTOR_WIDTH - (x1 - x0)) // 2, W - _HSV_VECTOR_WIDTH))
    wide = cv2.cvtColor(frame[y0:y1, wx0:wx0 + _HSV_VECTOR_WIDTH], conversion)
    return wide[:, x0 - wx0:x1 - wx0]


class BlobDetector:
    """Finds the configured targets' blobs in windows or in the whole frame. Stateless."""

    def __init__(self, targets: TargetsConfig, vision: VisionConfig | None = None) -> None:
        self.vision = vision or VisionConfig()
        self.specs = colour_specs(targets, self.vision)
        self.by_name = {s.name: s for s in self.specs}
        self._to_hsv = (cv2.COLOR_BGR2HSV_FULL if self.vision.channel_order == "bgr"
                        else cv2.COLOR_RGB2HSV_FULL)
        k = self.vision.morph_kernel_px
        self._open_kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
                             if k >= 3 else None)
        m = self.vision.support_margin_px
        self._support_kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * m + 1, 2 * m + 1))
        self._sat_min_any = min(s.sat_min for s in self.specs)
        self._val_min_any = min(s.val_min for s in self.specs)
        # Pixels at least this saturated are not floor (anti-aliased rims included, after
        # dilation); and the full-frame proposals use it on a 3x3-smoothed frame.
        self._sat_not_floor = max(8, self._sat_min_any // 2)
        # A proposal must peak at 40 % of the palest target's saturation (a 1.25 px disc keeps
        # about half after smoothing; smoothed noise of 15 grey levels peaks near 25 %).
        self._proposal_peak = max(self._sat_not_floor + 8.0,
                                  0.4 * min(s.saturation for s in self.specs))
        self._not_floor_kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))

    # ------------------------------------------------------------------ one window

    def measure_window(self, frame: np.ndarray, name: str, rect: Rect,
                       expect_radius_px: float | None = None,
                       hsv_window: np.ndarray | None = None) -> list[Blob]:
        """Every blob of target `name`'s colour inside `rect`, measured and gated.

        `frame` must already be validated (validate_frame); `hsv_window`, when given, is the
        window (clipped to the image) already converted to HSV_FULL. Rejected blobs are
        returned too, with `rejected` saying why, so callers can report them.
        """
        spec = self.by_name[name]
        H, W = frame.shape[:2]
        x0, y0, x1, y1 = clip_rect(rect, W, H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return []
        crop = frame[y0:y1, x0:x1]
        hsv_crop = (hsv_window if hsv_window is not None
                    else hsv_of_window(frame, x0, y0, x1, y1, self._to_hsv))
        mask = spec.mask(hsv_crop)
        if (self._open_kernel is not None and expect_radius_px is not None
                and expect_radius_px >= self.vision.morph_min_radius_px):
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open_kernel)
        # Outer contours are the connected components (holes, e.g. from noise, are filled);
        # findContours is several times cheaper than connectedComponentsWithStats here.
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return []
        floor = self._floor_colour(crop, hsv_crop)
        d = np.asarray(spec.colour, dtype=np.float64) - floor
        dd = float(d @ d)
        if dd < 100.0:  # the floor looks like the target: coverage is not measurable here
            return []
        # alpha = (P - floor) . d / |d|^2 as one affine colour transform.
        coeff = np.array([*(d / dd).tolist(), -float(floor @ d) / dd], np.float32).reshape(1, 4)
        return [self._measure_component(spec, c, mask, crop, coeff, (x0, y0, x1, y1), (W, H))
                for c in contours]

    def _measure_component(self, spec: ColourSpec, contour: np.ndarray, mask: np.ndarray,
                           crop: np.ndarray, coeff: np.ndarray, window: Rect,
                           image_size: tuple[int, int]) -> Blob:
        cfg = self.vision
        bx, by, bw, bh = cv2.boundingRect(contour)
        ox, oy = window[:2]
        m = cfg.support_margin_px
        # Work in the component's bounding box grown by the support margin (clipped to crop).
        hh, ww = mask.shape[:2]
        sx0, sy0 = max(0, bx - m), max(0, by - m)
        sx1, sy1 = min(ww, bx + bw + m), min(hh, by + bh + m)
        comp = np.zeros((sy1 - sy0, sx1 - sx0), np.uint8)
        cv2.drawContours(comp, [contour], 0, 1, -1, offset=(-sx0, -sy0))
        support = cv2.dilate(comp, self._support_kernel)
        # The soft coverage, computed only where it is used (the support's box).
        a = cv2.transform(crop[sy0:sy1, sx0:sx1].astype(np.float32), coeff)
        cv2.max(a, _ALPHA_CLIP[0], dst=a)
        cv2.min(a, _ALPHA_CLIP[1], dst=a)
        a *= support
        mom = cv2.moments(a)
        m00 = mom["m00"]
        bbox = (ox + bx, oy + by, ox + bx + bw, oy + by + bh)
        cmom = cv2.moments(comp, binaryImage=True)
        count = int(cmom["m00"])
        if m00 <= 1e-6 or count == 0:
            return Blob(spec.name, math.nan, math.nan, 0.0, count, 0.0, None, None, None, bbox,
                        rejected="no contrast against the floor")
        x = ox + sx0 + mom["m10"] / m00
        y = oy + sy0 + mom["m01"] / m00
        # The coverage is signed (noise below the floor's colour counts negative), so a blob
        # with almost no net contrast can put its centroid outside its own pixels, even
        # outside the image: that is no measurement of a disc.
        if not (ox + sx0 - 0.5 <= x <= ox + sx1 - 0.5 and oy + sy0 - 0.5 <= y <= oy + sy1 - 0.5):
            return Blob(spec.name, math.nan, math.nan, 0.0, count, 0.0, None, None, None, bbox,
                        rejected="centroid outside its own pixels (too little contrast)")
        # Contrast: alpha of fully covered pixels (the eroded hard mask when it has any), so
        # the area does not depend on the lighting; a tiny blob's peak pixel is never full.
        inner = cv2.erode(comp, None) if count >= 9 else None
        if inner is not None and cv2.countNonZero(inner):
            contrast = max(cv2.mean(a, mask=inner)[0], 0.05)
            area = m00 / contrast
        else:
            contrast = max(cv2.minMaxLoc(a, mask=comp)[1], 0.05)
            area = m00 / max(contrast, 1.0)
        circ = fill = aspect = None
        if area >= cfg.shape_min_area_px2:
            mu20, mu02, mu11 = (cmom[s] / cmom["m00"] for s in ("mu20", "mu02", "mu11"))
            # +1/12: a pixel is a unit square, not a point (keeps 1-px-wide blobs finite).
            mu20, mu02 = mu20 + 1 / 12, mu02 + 1 / 12
            tr, det = mu20 + mu02, mu20 * mu02 - mu11 * mu11
            disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
            l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-9)
            aspect = math.sqrt(l1 / l2)
            # The fill counts the colour's own pixels inside the outline: a ring (or a disc
            # with a bite out of it) fills its moment ellipse poorly; noise pin-holes do not.
            own = cv2.countNonZero(cv2.bitwise_and(mask[sy0:sy1, sx0:sx1], mask[sy0:sy1, sx0:sx1],
                                                   mask=comp))
            fill = own / (4.0 * math.pi * math.sqrt(max(det, 1e-12)))
            perim = cv2.arcLength(contour, True)
            circ = 4.0 * math.pi * cv2.contourArea(contour) / perim**2 if perim > 0 else 0.0
        rejected = self._gate(area, circ, fill, aspect, bbox, window, image_size)
        return Blob(spec.name, x, y, area, count, contrast, circ, fill, aspect, bbox, rejected)

    def _gate(self, area: float, circ: float | None, fill: float | None, aspect: float | None,
              bbox: Rect, window: Rect, image_size: tuple[int, int]) -> str | None:
        cfg = self.vision
        W, H = image_size
        if bbox[0] <= 0 or bbox[1] <= 0 or bbox[2] >= W or bbox[3] >= H:
            return "touches the image border (truncated)"
        m = cfg.support_margin_px
        x0, y0, x1, y1 = window
        if ((bbox[0] - m < x0 and x0 > 0) or (bbox[1] - m < y0 and y0 > 0)
                or (bbox[2] + m > x1 and x1 < W) or (bbox[3] + m > y1 and y1 < H)):
            return "cut by the search window"
        if area < cfg.min_area_px2:
            return f"too small ({area:.1f} px2 < vision.min_area_px2 {cfg.min_area_px2})"
        if area > cfg.max_area_px2:
            return f"too large ({area:.0f} px2 > vision.max_area_px2 {cfg.max_area_px2:.0f})"
        if aspect is not None and aspect > cfg.max_aspect:
            return f"elongated (aspect {aspect:.1f} > vision.max_aspect {cfg.max_aspect})"
        if fill is not None and not cfg.min_fill_ratio <= fill <= cfg.max_fill_ratio:
            return f"not disc-like (fill ratio {fill:.2f})"
        if circ is not None and circ < cfg.min_circularity:
            return f"ragged outline (circularity {circ:.2f} < vision.min_circularity)"
        return None

    def _floor_colour(self, crop: np.ndarray, hsv_crop: np.ndarray) -> np.ndarray:
        """The window's floor colour: the mean of its unsaturated pixels away from any blob
        (other targets inside the window would bias a plain border estimate)."""
        colourful = cv2.inRange(hsv_crop, (0, self._sat_not_floor, 0), (255, 255, 255))
        floor_mask = cv2.bitwise_not(cv2.dilate(colourful, self._not_floor_kernel))
        if cv2.countNonZero(floor_mask) >= 16:
            return np.array(cv2.mean(crop, mask=floor_mask)[:3], dtype=np.float64)
        return _border_floor(crop)

    # ------------------------------------------------------------------ whole frame

    def candidate_regions(self, frame: np.ndarray) -> list[Rect]:
        """Rectangles around every saturated region of the frame, the most saturated and
        largest first, with a margin about the region's own size (room for the floor
        estimate); at most vision.max_candidates of them."""
        H, W = frame.shape[:2]
        # Proposals come from a 3x3-smoothed frame: pixel noise (which makes the grey floor
        # look faintly coloured at random) drops threefold, while even a 1.25 px disc keeps
        # half its saturation in the smoothed pixel over it.
        smooth = cv2.cvtColor(cv2.blur(frame, (3, 3)), self._to_hsv)
        sat = cv2.inRange(smooth, (0, self._sat_not_floor + 8, self._val_min_any), (255, 255, 255))
        contours, _ = cv2.findContours(sat, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        s_channel = smooth[:, :, 1]
        scored = []
        for c in contours:
            x, y, w, h = cv2.boundingRect(c)
            peak = float(s_channel[y:y + h, x:x + w].max())
            if peak >= self._proposal_peak:
                scored.append((peak * w * h, (x, y, w, h)))
        scored.sort(key=lambda pr: pr[0], reverse=True)  # strongest, largest first
        out = []
        for _, (x, y, w, h) in scored[: self.vision.max_candidates]:
            margin = max(4 + self.vision.support_margin_px, (max(w, h) + 1) // 2)
            out.append(clip_rect((x - margin, y - margin, x + w + margin, y + h + margin), W, H))
        return out

    def search_full_frame(self, frame: np.ndarray, names: Iterable[str]) -> dict[str, list[Blob]]:
        """All blobs of each named target's colour anywhere in the frame (gated, deduplicated)."""
        wanted = [self.by_name[n] for n in names]
        found: dict[str, list[Blob]] = {s.name: [] for s in wanted}
        if not wanted:
            return found
        for rect in self.candidate_regions(frame):  # already clipped to the image
            x0, y0, x1, y1 = rect
            hsv_crop = hsv_of_window(frame, x0, y0, x1, y1, self._to_hsv)
            radius_guess = max(x1 - x0, y1 - y0) / 4.0  # the rect is ~twice the region's size
            for spec in wanted:
                if not cv2.countNonZero(spec.mask(hsv_crop)):
                    continue  # no pixel of this colour here: skip the measurement
                for blob in self.measure_window(frame, spec.name, rect, radius_guess, hsv_crop):
                    _add_unique(found[spec.name], blob)
        return found


def _overlaps(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _add_unique(blobs: list[Blob], blob: Blob) -> None:
    """Add `blob` unless it is one already listed (overlapping boxes: the same pixels seen
    from two candidate windows); of the two, keep the accepted, then the more complete one."""
    for i, other in enumerate(blobs):
        if _overlaps(blob.bbox, other.bbox):
            better = ((blob.rejected is None, blob.pixel_count)
                      > (other.rejected is None, other.pixel_count))
            if better:
                blobs[i] = blob
            return
    blobs.append(blob)


def _border_floor(crop: np.ndarray) -> np.ndarray:
    """The local floor colour: per channel, the mean of the middle two of the four window
    edges' mean colours (robust to one edge crossing another blob, cheap)."""
    edges = np.array([cv2.mean(crop[:1])[:3], cv2.mean(crop[-1:])[:3],
                      cv2.mean(crop[:, :1])[:3], cv2.mean(crop[:, -1:])[:3]])
    edges.sort(axis=0)
    return 0.5 * (edges[1] + edges[2])
