"""A disc outline's area coverage of pixels: supersampled fill, box-filtered down.

Shared by the ideal renderer (`sim.camera.renderer`) and the exposure's sub-frames
(`sim.camera.disc_exposure`), so both paint exactly the same coverage for the same outline.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

# Supersampled pixels one disc may cost at most; beyond it the factor drops (large discs are
# large in pixels, so their centroid needs less help).
MAX_SUPERSAMPLED_PX = 25_000
# fillPoly's fixed-point vertices: 8 fractional bits.
FIX_SHIFT = 8
FIX_ONE = float(1 << FIX_SHIFT)
# How far cv2.fillPoly's filled area reaches beyond a smooth outline (in the pixels it fills):
# 0.45 + 0.9 / radius, measured on ellipses of radius 3-120 px.
FILL_GROWTH_PX = 0.45
FILL_GROWTH_PX2 = 0.9

Box = tuple[int, int, int, int, float]  # x0, y0, x1, y1 (ends exclusive), width + height px


def box_from_extent(lox, loy, hix, hiy, span_px: float, width: int, height: int) -> Box | None:
    """The pixel box an outline's extent touches (pixel i spans [i - 0.5, i + 0.5]), clipped
    to the image; None when it is empty."""
    x0, y0 = max(int(lox + 0.5), 0), max(int(loy + 0.5), 0)
    x1, y1 = min(int(hix + 0.5) + 1, width), min(int(hiy + 0.5) + 1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1, span_px


def supersample_factor(w: int, h: int, supersample: int) -> int:
    """The supersampling factor for a w x h box (smaller for large boxes)."""
    s = supersample
    if w * h * s * s > MAX_SUPERSAMPLED_PX:
        s = max(1, int(math.sqrt(MAX_SUPERSAMPLED_PX / (w * h))))
    return s


def fixed_outline(polygon: np.ndarray, box: Box, s: int) -> np.ndarray:
    """The outline in fixed-point sub-pixels of the box at factor s, shrunk by cv2.fillPoly's
    measured growth about its centre (which keeps the centroid)."""
    x0, y0, _, _, span_px = box
    # Sub-pixel i at factor s has its centre at x = (i + 0.5) / s - 0.5 in the ROI.
    pts = (polygon - (x0 - 0.5, y0 - 0.5)) * s - 0.5
    centre = pts.sum(axis=0) / len(pts)  # = pts.mean(axis=0), bit for bit, cheaper
    radius = span_px * s * 0.25
    if radius > 2.0:
        growth = FILL_GROWTH_PX + FILL_GROWTH_PX2 / radius
        pts = centre + (pts - centre) * (1.0 - growth / radius)
    return (pts * FIX_ONE).astype(np.int32)


def fill_coverage(fixed_pts: np.ndarray, w: int, h: int, s: int) -> np.ndarray:
    """(h, w) uint8 coverage 0..255 of a fixed-point sub-pixel outline at factor s."""
    mask = np.zeros((h * s, w * s), dtype=np.uint8)
    cv2.fillPoly(mask, [fixed_pts], 255, cv2.LINE_8, FIX_SHIFT)
    if s > 1:
        mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA)
    return mask
