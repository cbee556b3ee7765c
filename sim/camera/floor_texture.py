"""The floor's look: a seeded procedural texture in floor coordinates, with the distractors.

The texture is a square tile of `TILE` texels of `texel_m` metres, repeating (seamless: every
noise octave is periodic over the tile), centred on the pattern's origin: texel (col, row) =
(east / texel_m + TILE / 2, north / texel_m + TILE / 2). Kinds:

- concrete: mid-grey, a fractal (1/f) luminance variation of a few percent from metres down
  to millimetres, a faint low-frequency colour wander, sparse darker specks;
- wood: planks 0.15 m wide along north, each a little lighter or darker, with a grain drawn
  out along the plank, in a warm brown;
- carpet: a fine, high-frequency pile noise over a faint low-frequency variation, grey-blue.

Distractors (patches in the targets' colours, `[camera_realism] distractors`) are painted
into the tile, anti-aliased, so they move and blur with the floor. Values are output levels
(uint8 BGR), like the targets' colours. A pyramid of 2x box-filtered levels serves distant
views (the renderer picks the level by the height above the floor). Pure: the same
parameters give the same tile (cached, since a stand-in may build several renderers).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

TILE = 1024
_SMALLEST_LEVEL = 64
# Output levels (BGR) of each kind's mean colour; concrete is the ideal renderer's floor.
_BASE_BGR = {"concrete": (118, 124, 128), "wood": (78, 118, 156), "carpet": (112, 104, 98),
             "plain": (118, 124, 128)}
_PLANK_M = 0.15
_PAINT_SHIFT = 4  # fixed-point bits for the distractors' outlines


def _upsample2(image: np.ndarray) -> np.ndarray:
    """Twice the size, bicubic, periodic (the image wraps around)."""
    pad = 2
    padded = np.pad(image, pad, mode="wrap")
    big = cv2.resize(padded, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
    return big[2 * pad:2 * pad + 2 * image.shape[0], 2 * pad:2 * pad + 2 * image.shape[1]]


def _fit(image: np.ndarray) -> np.ndarray:
    """Bicubic, periodic upsampling by powers of two to (TILE, TILE)."""
    while image.shape[1] < TILE or image.shape[0] < TILE:
        if image.shape[0] < TILE and image.shape[1] < TILE:
            image = _upsample2(image)
        else:  # one axis already full: stretch the other alone
            rows = np.pad(image, ((2, 2), (0, 0)), mode="wrap")
            image = cv2.resize(rows, (image.shape[1], 2 * rows.shape[0]),
                               interpolation=cv2.INTER_CUBIC)[4:4 + 2 * image.shape[0]]
    return image


def _fractal(rng: np.random.Generator, smallest_cells: int, largest_cells: int,
             falloff: float, stretch: int = 1) -> np.ndarray:
    """(TILE, TILE) float32, unit std: white-noise octaves from `smallest_cells` to
    `largest_cells` per tile, amplitude proportional to cells^-falloff, each octave the sum so
    far upsampled (bicubic, periodic) plus new noise, then fitted to the tile. `stretch`:
    that many times fewer cells along the rows (north), drawn out like a grain."""
    cells = smallest_cells
    total = np.zeros((max(cells // stretch, 1), cells), np.float32)
    while True:
        total += rng.standard_normal(total.shape).astype(np.float32) * float(cells ** -falloff)
        if cells * 2 > largest_cells:
            break
        total = _upsample2(total)
        cells *= 2
    total /= max(float(total.std()), 1e-6)  # the std of the octaves, before fitting
    return _fit(total)


def _kind_luminance(kind: str, texel_m: float, rng: np.random.Generator) -> np.ndarray:
    """(TILE, TILE) float32 relative brightness (about 1) of a floor kind."""
    if kind == "plain":
        return np.ones((TILE, TILE), np.float32)
    if kind == "concrete":
        lum = 1.0 + 0.045 * _fractal(rng, 4, TILE // 2, 0.55)
        specks = _fit(rng.standard_normal((TILE // 4, TILE // 4)).astype(np.float32)) > 2.6
        lum[specks] *= 0.85
        return lum
    if kind == "wood":
        east = (np.arange(TILE) - TILE / 2) * texel_m
        plank = np.floor(east / _PLANK_M).astype(np.int64)
        tone = 1.0 + 0.08 * rng.standard_normal(int(plank.max() - plank.min()) + 1)
        per_col = tone[plank - plank.min()].astype(np.float32)
        grain = _fractal(rng, 16, TILE // 2, 0.35, stretch=16)
        lum = per_col[None, :] * (1.0 + 0.06 * grain)
        gaps = (east % _PLANK_M) < 0.004  # the dark joints between planks
        lum[:, gaps] *= 0.7
        return lum
    pile = cv2.GaussianBlur(rng.standard_normal((TILE, TILE)).astype(np.float32), (0, 0), 0.8)
    pile /= max(float(pile.std()), 1e-6)
    return 1.0 + 0.07 * pile + 0.03 * _fractal(rng, 4, 64, 0.5)


def _paint_distractors(tile: np.ndarray, distractors, texel_m: float) -> None:
    """Paint each (bgr, x_m, y_m, radius_m, length_m, yaw_deg) into the tile."""
    one = 1 << _PAINT_SHIFT
    for bgr, x_m, y_m, radius_m, length_m, yaw_deg in distractors:
        colour = tuple(int(c) for c in bgr)
        col = y_m / texel_m + TILE / 2
        row = x_m / texel_m + TILE / 2
        width = max(int(round(2 * radius_m / texel_m)), 1)
        if length_m <= 0:
            cv2.circle(tile, (int(col * one), int(row * one)), int(radius_m / texel_m * one),
                       colour, -1, cv2.LINE_AA, _PAINT_SHIFT)
            continue
        yaw = math.radians(yaw_deg)  # along north at 0, towards east at 90
        end_col = col + length_m * math.sin(yaw) / texel_m
        end_row = row + length_m * math.cos(yaw) / texel_m
        cv2.line(tile, (int(col * one), int(row * one)), (int(end_col * one), int(end_row * one)),
                 colour, width, cv2.LINE_AA, _PAINT_SHIFT)


@functools.lru_cache(maxsize=4)
def floor_pyramid(kind: str, texel_m: float, seed: int,
                  distractors: tuple = ()) -> tuple[np.ndarray, ...]:
    """The floor tile (TILE, TILE, 3) uint8 BGR and its 2x box-filtered levels (read-only)."""
    if kind not in _BASE_BGR:
        raise ValueError(f"unknown floor kind {kind!r}: one of {sorted(_BASE_BGR)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x666C6F6F72]))
    lum = _kind_luminance(kind, texel_m, rng)
    base = np.asarray(_BASE_BGR[kind], np.float32)
    # the colour: the base times a faint colour wander at metre scale (low saturation)
    small = np.ones((16, 16, 3), np.float32)
    if kind != "plain":
        small += 0.015 * rng.standard_normal((16, 16, 3)).astype(np.float32)
    tint = cv2.resize(np.pad(small, ((2, 2), (2, 2), (0, 0)), mode="wrap"),
                      (20 * TILE // 16, 20 * TILE // 16), interpolation=cv2.INTER_CUBIC)
    off = 2 * TILE // 16
    tint = tint[off:off + TILE, off:off + TILE] * base
    tile = cv2.multiply(tint, cv2.merge([lum, lum, lum]))
    tile = cv2.convertScaleAbs(tile)  # rounded, saturated (never negative)
    _paint_distractors(tile, distractors, texel_m)
    levels = [tile]
    while levels[-1].shape[0] > _SMALLEST_LEVEL:
        levels.append(cv2.resize(levels[-1], None, fx=0.5, fy=0.5,
                                 interpolation=cv2.INTER_AREA))
    for level in levels:
        level.flags.writeable = False
    return tuple(levels)


def base_colour(kind: str) -> tuple[int, int, int]:
    """A kind's mean colour (output levels, BGR)."""
    return _BASE_BGR[kind]
