"""Synthetic camera frames for the vision tests and benchmark (not the stand-in's renderer).

Filled discs/ellipses of the target colours on a mildly textured grey floor, with an optional
lighting gradient and gaussian pixel noise, all seeded. Each blob is painted by its exact
coverage (drawn at 16x in a patch and area-averaged), so the true area centroid of an ellipse
is its centre, to well under 0.01 px. Pixel-centre convention as OpenCV: pixel (i, j) is
centred on (x=j, y=i).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

_SS = 16  # supersampling factor for coverage
_SHIFT = 4  # fixed-point bits for cv2.ellipse at the supersampled scale


@dataclass(frozen=True)
class SyntheticBlob:
    x_px: float
    y_px: float
    rgb: tuple[int, int, int]
    radius_px: float  # semi-major axis
    minor_px: float | None = None  # semi-minor axis; None: a disc
    angle_deg: float = 0.0


def textured_floor(width: int, height: int, *, seed: int = 0, grey: float = 128.0,
                   texture: float = 6.0) -> np.ndarray:
    """A float32 RGB floor: a grey level with smooth low-contrast blotches (std ~ texture)."""
    rng = np.random.default_rng(seed)
    coarse = rng.standard_normal((max(2, height // 16), max(2, width // 16)), dtype=np.float32)
    smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    fine = rng.standard_normal((height, width), dtype=np.float32) * 0.5
    lum = grey + texture * (0.8 * smooth + 0.6 * fine)
    floor = np.repeat(lum[:, :, None], 3, axis=2)
    floor[:, :, 0] += 2.0  # a faintly warm grey, not perfectly neutral
    return floor


def paint_blob(img: np.ndarray, blob: SyntheticBlob) -> None:
    """Composite one blob onto a float32 RGB image by its exact pixel coverage (in place)."""
    H, W = img.shape[:2]
    a = float(blob.radius_px)
    b = float(blob.minor_px if blob.minor_px is not None else a)
    reach = int(math.ceil(max(a, b))) + 2
    x0, y0 = int(math.floor(blob.x_px)) - reach, int(math.floor(blob.y_px)) - reach
    x1, y1 = int(math.floor(blob.x_px)) + reach + 2, int(math.floor(blob.y_px)) + reach + 2
    cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if cx1 <= cx0 or cy1 <= cy0:
        return
    pw, ph = x1 - x0, y1 - y0
    hi = np.zeros((ph * _SS, pw * _SS), np.uint8)
    # Low-res pixel j spans [j-0.5, j+0.5]; at 16x its sub-pixels' centres are at
    # ((x - x0 + 0.5) * SS - 0.5) in the patch.
    scale = 1 << _SHIFT
    cx = int(round(((blob.x_px - x0 + 0.5) * _SS - 0.5) * scale))
    cy = int(round(((blob.y_px - y0 + 0.5) * _SS - 0.5) * scale))
    axes = (int(round(a * _SS * scale)), int(round(b * _SS * scale)))
    cv2.ellipse(hi, (cx, cy), axes, blob.angle_deg, 0, 360, 255, -1, cv2.LINE_8, _SHIFT)
    cover = cv2.resize(hi, (pw, ph), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    cover = cover[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0, None]
    colour = np.asarray(blob.rgb, np.float32)
    region = img[cy0:cy1, cx0:cx1]
    region *= 1.0 - cover
    region += cover * colour


def render_frame(width: int, height: int, blobs: Sequence[SyntheticBlob], *, seed: int = 0,
                 noise_sigma: float = 3.0, texture: float = 6.0, gradient: float = 0.0,
                 floor: np.ndarray | None = None, channel_order: str = "bgr") -> np.ndarray:
    """An 8-bit frame: floor, blobs, a lighting gain 1 + gradient * (x - cx) / width applied to
    everything, then gaussian noise of `noise_sigma` grey levels. Deterministic in `seed`."""
    img = (floor.copy() if floor is not None
           else textured_floor(width, height, seed=seed + 7919, texture=texture))
    for blob in blobs:
        paint_blob(img, blob)
    if gradient:
        gain = 1.0 + gradient * (np.arange(width, dtype=np.float32) - width / 2) / width
        img *= gain[None, :, None]
    if noise_sigma > 0:
        rng = np.random.default_rng(seed)
        img += rng.standard_normal(img.shape, dtype=np.float32) * noise_sigma
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return out[:, :, ::-1].copy() if channel_order == "bgr" else out


def pattern_blobs(targets, centre_px: tuple[float, float], metres_to_px: float,
                  yaw_deg: float = 0.0) -> list[SyntheticBlob]:
    """The configured pattern seen straight down by an ideal camera (image x = east, y = south):
    each target at centre + scale * (east, -north) rotated by yaw, radius scaled alike."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    out = []
    for t in targets.blobs:
        u, v = t.y_m, -t.x_m
        u, v = c * u - s * v, s * u + c * v
        out.append(SyntheticBlob(centre_px[0] + metres_to_px * u, centre_px[1] + metres_to_px * v,
                                 tuple(t.rgb), metres_to_px * t.radius_m))
    return out
