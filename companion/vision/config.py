"""The `[vision]` config table: colour ranges, morphology, gates and search windows.

Every target's HSV range is derived from its configured `rgb` (TargetsConfig) with the
tolerances below; `[vision.colours.<target name>]` overrides them for one target (a lens or a
light that shifts one colour). Hue is in degrees (0-360) at this edge; saturation and value are
OpenCV's 0-255 scale. Pixel units live in the key names (`_px`, `_px2` for areas).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config import Section

Byte = Annotated[int, Field(ge=0, le=255)]
HueTol = Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class ColourOverride(Section):
    """Per-target override of the derived HSV range (any key left out keeps the default)."""

    hue_deg: Annotated[float, Field(ge=0, lt=360, allow_inf_nan=False)] | None = None
    hue_tol_deg: HueTol | None = None
    sat_min: Byte | None = None
    val_min: Byte | None = None


class VisionConfig(Section):
    # Channel order of the frames handed to the detector (OpenCV cameras give BGR).
    channel_order: Literal["bgr", "rgb"] = "bgr"
    # Expected number of targets in a usable frame; None: all configured targets.
    required_targets: Annotated[int, Field(ge=1)] | None = None

    # Colour segmentation (HSV). The grey floor has saturation near 0; the default discs ~200.
    hue_tol_deg: HueTol = 18.0
    sat_min: Byte = 80
    val_min: Byte = 40
    colours: dict[str, ColourOverride] = Field(default_factory=dict)

    # Morphology: an opening of this size removes specks; applied only to blobs expected to be
    # at least `morph_min_radius_px` in radius (it would erase the 1-2 px blobs seen from 12 m).
    morph_kernel_px: Annotated[int, Field(ge=0, le=15)] = 3
    morph_min_radius_px: PosFloat = 5.0

    # Area gates (pixels, coverage-weighted) and shape gates. Shape is measured only on blobs
    # of at least `shape_min_area_px2`: smaller ones have too few pixels for a shape.
    min_area_px2: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 1.5
    max_area_px2: PosFloat = 40000.0
    shape_min_area_px2: PosFloat = 40.0
    min_circularity: Fraction = 0.55  # 4 pi A / P^2 of the outer contour (disc ~0.9)
    min_fill_ratio: Fraction = 0.70  # A / area of the moment-equivalent ellipse (disc ~1)
    max_fill_ratio: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 1.15
    # major/minor axis; a floor disc 65 deg off a fisheye's axis is ~3:1, at 73 deg ~4.5:1.
    max_aspect: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 4.0

    # Sub-pixel refinement: the soft mask's support reaches this far beyond the hard mask.
    support_margin_px: Annotated[int, Field(ge=1, le=6)] = 2

    # Tracking: a search window of half-size max(min, factor * radius + motion), capped.
    search_min_half_px: Annotated[int, Field(ge=4)] = 12
    search_max_half_px: Annotated[int, Field(ge=8)] = 96
    search_radius_factor: Annotated[float, Field(ge=1.5, allow_inf_nan=False)] = 2.0
    search_motion_factor: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 1.0
    # A target missed for more than this many frames is no longer searched in a window.
    coast_frames: Annotated[int, Field(ge=0, le=100)] = 3
    # Largest accepted gap (px) between a detection and its prediction, beyond the blob size.
    max_jump_px: PosFloat = 40.0
    # Largest accepted frame-to-frame area ratio (areas under `area_gate_min_px2` are exempt).
    # A 1 m/s descent at 1 m and 25 Hz changes the area by 8 % a frame; a look-alike merging
    # with the target doubles it.
    max_area_ratio: Annotated[float, Field(gt=1, allow_inf_nan=False)] = 1.5
    area_gate_min_px2: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 12.0
    # Full-frame acquisition: a candidate must be this consistent (area ratio) with the other
    # targets' (radius-normalized) areas, and at most this many pattern extents from them.
    acquire_area_ratio: Annotated[float, Field(gt=1, allow_inf_nan=False)] = 4.0
    acquire_spread_factor: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 2.0
    # At most this many candidate blobs are examined in a full frame (bounds the cost).
    max_candidates: Annotated[int, Field(ge=1, le=512)] = 48

    # For controlled experiments only: Gaussian noise (sigma, px) added to each detected
    # centroid before it becomes a ray, seeded from `[service] seed` (centroid_noise.py).
    # Never set on a vehicle.
    centroid_noise_px: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False)] = 0.0

    @model_validator(mode="after")
    def _windows_ordered(self) -> VisionConfig:
        if self.search_min_half_px > self.search_max_half_px:
            raise ValueError("vision.search_min_half_px must not exceed vision.search_max_half_px")
        if self.min_area_px2 >= self.max_area_px2:
            raise ValueError("vision.min_area_px2 must be below vision.max_area_px2")
        if self.morph_kernel_px not in (0, 1) and self.morph_kernel_px % 2 == 0:
            raise ValueError("vision.morph_kernel_px must be odd (or 0 to disable)")
        return self
