"""The textured floor as the stand-in's camera sees it, over an exposure, at half resolution.

The floor is the plane z = 0, so the floor point each pixel sees is its lens ray (fixed by the
calibration) cut with the plane at the pose: no depth, no occlusion. That is evaluated on a
coarse grid (every `GRID_STEP` half-resolution pixels, each grid row at its own time for a
rolling shutter), bilinearly resized to a half-resolution map of texel coordinates, and the
texture is sampled through it with one `cv2.remap` (texture wrapping around), once per
sub-exposure; the caller averages, shades and upsamples them. Half resolution: the floor
is soft (texture, defocus) and a full-resolution colour remap alone costs several ms.

Rays that miss the floor (at or above the horizon, with a wide fisheye tilted far) are bent
down to graze it at 1/`_MIN_DOWN` heights away: the floor then shows its far texture there.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sim.camera.floor_texture import TILE
from sim.camera.lens import Lens

GRID_STEP = 8  # half-resolution pixels between grid points
_MIN_DOWN = 0.05  # the smallest downward component of a ray (unit length)
_MAX_TEXEL = 30_000.0  # |texel coordinate| cv2.remap can take (16-bit integer parts)


def pixel_rays(lens: Lens, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unit optical-frame rays (..., 3) of the pixels (x, y) (the calibration's undistortion;
    beyond a fisheye's model the ray is taken at the model's largest angle)."""
    pts = np.stack([x, y], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    if lens.model == "fisheye":
        fx, fy, cx, cy = lens.K[0, 0], lens.K[1, 1], lens.K[0, 2], lens.K[1, 2]
        theta_d = np.hypot((pts[:, 0, 0] - cx) / fx, (pts[:, 0, 1] - cy) / fy)
        theta = _fisheye_theta(theta_d, lens.dist)
        phi = np.arctan2((pts[:, 0, 1] - cy) / fy, (pts[:, 0, 0] - cx) / fx)
        theta = np.minimum(theta, math.radians(89.0))
        rays = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                np.cos(theta)])
    else:
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        norm = cv2.undistortPoints(pts, lens.K, lens.dist, None, None, None,
                                   criteria).reshape(-1, 2)
        rays = np.column_stack([norm, np.ones(len(norm))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(*np.shape(x), 3)


def _fisheye_theta(theta_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Kannala-Brandt: the angle theta with theta (1 + k1 t^2 + ... + k4 t^8) = theta_d, by
    Newton's method from theta_d (monotone models of real lenses converge in a few steps)."""
    k1, k2, k3, k4 = (float(k) for k in dist[:4])
    theta = theta_d.copy()
    for _ in range(12):
        t2 = theta * theta
        f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        theta = np.clip(theta - f / np.maximum(df, 1e-3), 0.0, math.pi / 2)
    return theta


class FloorView:
    """The floor through one lens: grid rays, half-resolution size, the texture pyramid."""

    def __init__(self, lens: Lens, pyramid: tuple[np.ndarray, ...], texel_m: float) -> None:
        self.lens = lens
        self.pyramid = pyramid
        self.texel_m = float(texel_m)
        self.half_w, self.half_h = (lens.width + 1) // 2, (lens.height + 1) // 2
        # grid point j at half-res pixel 8 j - 4.5: cv2.resize by 8, cropped at 8, is then
        # exactly bilinear between the grid points (docs/CAMERA.md "Floor")
        nx = math.ceil((self.half_w + 3.5) / GRID_STEP) + 1
        ny = math.ceil((self.half_h + 3.5) / GRID_STEP) + 1
        u = GRID_STEP * np.arange(nx) - 4.5
        v = GRID_STEP * np.arange(ny) - 4.5
        # half-res pixel u covers full-res pixels 2u, 2u + 1: centre 2u + 0.5
        xs, ys = np.meshgrid(2 * u + 0.5, 2 * v + 0.5)
        self.grid_shape = (ny, nx)
        self.rays = pixel_rays(lens, xs, ys)  # (ny, nx, 3)
        self.row_y = 2 * v + 0.5  # full-res row of each grid row (its readout time)
        self._centre_ray = pixel_rays(lens, np.array(lens.K[0, 2]), np.array(lens.K[1, 2]))

    def level(self, height_m: float) -> int:
        """The pyramid level whose texels are nearest one half-res pixel at the image centre
        (in octaves; the periphery of a wide lens sees them smaller)."""
        footprint = 2.0 * max(height_m, 1e-3) / (self.lens.focal_px * self.texel_m)
        level = int(round(math.log2(footprint))) if footprint > 1 else 0
        return min(level, len(self.pyramid) - 1)

    def floor_points(self, positions: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(ny, nx, 2) floor (north, east) seen by the grid, row r from pose r
        (positions (ny, 3), R (ny, 3, 3))."""
        A = R @ self.lens.mount  # (ny, 3, 3): optical axes in NED
        centres = positions + R @ self.lens.offset_body
        d = self.rays @ A.transpose(0, 2, 1)  # (ny, nx, 3): each row's rays in NED
        down = np.maximum(d[..., 2], _MIN_DOWN)
        s = np.maximum(-centres[:, 2:3], 0.0) / down  # along the ray to the floor
        return centres[:, None, :2] + s[..., None] * d[..., :2]

    def sample(self, positions: np.ndarray, R: np.ndarray, level: int) -> np.ndarray:
        """The floor (half-res uint8 BGR) seen from the grid's poses (one per grid row),
        sampled at pyramid `level`."""
        pts = self.floor_points(positions, R)
        scale = 1.0 / (self.texel_m * (1 << level))
        size = self.pyramid[level].shape[0]
        grid = np.empty(self.grid_shape + (2,), np.float32)
        # texel (col, row) = (east, north) / texel + half the tile; pixel centres at + 0.5
        grid[..., 0] = pts[..., 1] * scale + (size / 2 - 0.5)
        grid[..., 1] = pts[..., 0] * scale + (size / 2 - 0.5)
        # remap takes 16-bit integer parts: move by whole tiles (the texture repeats) to
        # near the tile, then keep far samples (near the horizon) within reach
        grid -= np.floor(grid[self.grid_shape[0] // 2, self.grid_shape[1] // 2] / size) * size
        np.clip(grid, -_MAX_TEXEL, _MAX_TEXEL, out=grid)
        ny, nx = self.grid_shape
        big = cv2.resize(grid, (nx * GRID_STEP, ny * GRID_STEP), interpolation=cv2.INTER_LINEAR)
        mapping = big[GRID_STEP:GRID_STEP + self.half_h, GRID_STEP:GRID_STEP + self.half_w]
        # wrapped after the interpolation (the texture repeats): remap's fast path takes
        # only samples inside the texture, BORDER_WRAP then serves the last texel's edge
        # (m - floor(m / size) size: np.remainder is ten times slower)
        turns = mapping * np.float32(1.0 / size)
        np.floor(turns, out=turns)
        turns *= np.float32(size)
        mapping = mapping - turns
        # fixed-point maps (1/32 texel): converting costs less than remap saves with them
        xy, frac = cv2.convertMaps(mapping, None, cv2.CV_16SC2)
        return cv2.remap(self.pyramid[level], xy, frac, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_WRAP)


assert TILE % (1 << 5) == 0  # the pyramid halves the tile exactly
