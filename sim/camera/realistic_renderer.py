"""The stand-in's camera as a real USB camera over a real floor (`[camera_realism]`).

One frame integrates the scene over its exposure, from the vehicle's true poses (a
`PoseTrack`), and its timestamp is the exposure's middle (of the middle row, with a rolling
shutter). Per frame, with each step's module:

1. motion: how far the scene moves in the image over one row's exposure (floor samples and
   disc centres between the poses at its start and end) sets the sub-exposure count K,
   one per `blur_step_px` of motion (at most `max_subframes`); the floor takes at most
   `_FLOOR_SUBFRAMES`, one per pixel of motion (it is soft);
2. the floor (`sim.camera.floor_view`): the textured floor and its distractors at half
   resolution, each grid row at its own time, summed over the floor's sub-exposures;
   averaged, lit (vignette, gradient, white balance, shadows) and upsampled;
3. the discs (`sim.camera.disc_exposure`): their exposure-averaged, defocused coverage,
   blended over the floor in linear light (`sim.camera.tone`), lit by the same light;
4. sensor noise: read plus shot noise from a seeded bank of normal samples read at a fresh
   offset every frame: in each disc's box at each pixel's std (a table by clean output
   level), on the floor at the std of its mean level (two saturating adds).

The floor is averaged and lit in output levels (gains as g^0.45, the tone curve's power):
its contrast is a few percent, where averaging output levels instead of light differs by
under 0.05 grey levels. Same generator, same frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.config import CameraConfig, TargetsConfig
from sim.camera.disc_exposure import DiscExposure, DiscTruth
from sim.camera.disc_outlines import DiscOutlines
from sim.camera.floor_texture import base_colour, floor_pyramid
from sim.camera.floor_view import GRID_STEP, FloorView
from sim.camera.lens import Lens
from sim.camera.pose_track import PoseTrack
from sim.camera.tone import LINEAR_TABLE, noise_std_table, to_linear, to_output

_FLOOR_SUBFRAMES = 3
_FLOOR_STEP_PX = 2.0
_NOISE_BANK_EXTRA = 1 << 20
_NOISE_UNIT = 16.0  # noise tables and banks in 1/16 grey level: products scaled by 1/256
_ENCODED_POWER = 0.45
_GAIN_ONE = 128.0  # 8-bit gains: 128 is 1 (gains up to 1.99)


@dataclass(frozen=True)
class RenderedFrame:
    """One exposure: the image (H, W, 3) uint8 BGR, each disc's truth, the sub-exposures."""

    image: np.ndarray
    truths: list[DiscTruth]
    subframes: int


def lighting_gain(width: int, height: int, vignette: float, gradient: float,
                  wb_rgb) -> np.ndarray:
    """(H, W, 3) float32 gain on the light: radial fall-off (`vignette` at the corners), a
    diagonal gradient and the white balance (RGB gains, applied to B, G, R)."""
    xs = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
    ys = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (height / 2)
    xx, yy = np.meshgrid(xs, ys)
    r2 = (xx * xx + yy * yy) / 2.0  # 1 at the corners
    light = 1.0 - vignette * r2 + gradient * 0.5 * (xx - yy)
    wb = np.asarray(wb_rgb, np.float32)[::-1]
    return (light[..., None] * wb).astype(np.float32)


class RealisticRenderer:
    """Frames of an exposure from a pose track, with the defects of `realism` (a
    `sim.config.CameraRealismConfig`); rng: the stand-in's seeded generator (noise)."""

    def __init__(self, camera: CameraConfig, targets: TargetsConfig, realism,
                 rng: np.random.Generator, *, supersample: int = 8, tol_px: float = 0.02) -> None:
        self.lens = Lens(camera)
        self.cfg = realism
        self.rng = rng
        self.width, self.height = self.lens.width, self.lens.height
        self.exposure_s = realism.exposure_ms / 1000.0
        self.line_time_s = realism.line_time_us / 1e6
        names = [b.name for b in targets.blobs]
        projector = DiscOutlines(self.lens, targets.points_inertial(),
                                 np.array([b.radius_m for b in targets.blobs]), names,
                                 tol_px=tol_px)
        self.discs = DiscExposure(projector, supersample)
        self._disc_light = [to_linear(np.array(b.rgb[::-1], np.float64)).astype(np.float32)
                            for b in targets.blobs]
        self._centres = targets.points_inertial()
        gain = lighting_gain(self.width, self.height, realism.vignette, realism.gradient,
                             realism.white_balance_rgb)
        self._gain = gain
        blobs = targets.blobs
        distractors = tuple(
            (tuple(blobs[d.colour_of % len(blobs)].rgb[::-1]), d.x_m, d.y_m, d.radius_m,
             d.length_m, d.yaw_deg) for d in realism.distractors)
        self._textured = realism.floor != "plain" or bool(distractors) or bool(realism.shadows)
        pyramid = floor_pyramid(realism.floor, realism.floor_texel_m, realism.floor_seed,
                                distractors)
        self.floor = FloorView(self.lens, pyramid, realism.floor_texel_m)
        h2, w2 = self.floor.half_h, self.floor.half_w
        half_gain = cv2.resize(gain, (w2, h2), interpolation=cv2.INTER_AREA)
        self._half_gain_out = np.power(half_gain, _ENCODED_POWER).astype(np.float32)
        self._half_gain_u8 = np.clip(np.rint(self._half_gain_out * _GAIN_ONE), 0, 255).astype(
            np.uint8)
        self._plain = np.clip(np.asarray(base_colour(realism.floor), np.float32)
                              * np.power(gain, _ENCODED_POWER) + 0.5, 0, 255).astype(np.uint8)
        self._shadows = [(s.x_m, s.y_m, s.radius_m, s.depth, s.softness_m)
                         for s in realism.shadows]
        std = noise_std_table(realism.read_noise_dn, realism.shot_noise_dn)
        self._noisy = bool(std.max() > 0)
        self._std_table = np.clip(np.rint(std * _NOISE_UNIT), 0, 255).astype(np.uint8)
        n = self.width * self.height * 3
        if self._noisy:
            z = rng.standard_normal(n + _NOISE_BANK_EXTRA)
            # the floor's: at the std of its mean level, in grey levels
            floor_std = float(std[int(round(float(self._plain.mean())))])
            floor_noise = np.rint(z * floor_std)
            self._floor_pos = np.clip(floor_noise, 0, 255).astype(np.uint8)
            self._floor_neg = np.clip(-floor_noise, 0, 255).astype(np.uint8)
            z = np.rint(z * _NOISE_UNIT)  # the discs': unit normal in 1/16, times the table
            self._z_pos = np.clip(z, 0, 255).astype(np.uint8)
            self._z_neg = np.clip(-z, 0, 255).astype(np.uint8)
        # samples for the motion estimate: a 3 x 3 grid of rays over the image (the corners
        # move most under rotation), and the disc centres
        ny, nx = self.floor.grid_shape
        pick = np.ix_(np.linspace(1, ny - 2, 3).astype(int), np.linspace(1, nx - 2, 3).astype(int))
        self._motion_rays = self.floor.rays[pick].reshape(-1, 3)

    # ------------------------------------------------------------------------------ frames

    def render(self, track: PoseTrack, mid_s: float) -> RenderedFrame:
        """The frame whose exposure's middle (middle row) is at `mid_s` on the track."""
        half_t = self.exposure_s / 2.0
        motion = self.motion_px(track, mid_s - half_t, mid_s + half_t) if half_t > 0 else 0.0
        cfg = self.cfg
        k = min(max(math.ceil(motion / cfg.blur_step_px - 1e-6), 1), cfg.max_subframes)
        offsets = ((np.arange(k) + 0.5) / k - 0.5) * self.exposure_s
        shade = self._shadow_factor(track, mid_s)
        frame = self._floor_image(track, mid_s, motion, shade)
        coverages, truths = self.discs.expose(track, mid_s + offsets, self.line_time_s,
                                              cfg.defocus_px)
        full_shade = None
        if shade is not None:
            ny, nx = shade.shape
            step = 2 * GRID_STEP
            full_shade = cv2.resize(shade, (nx * step, ny * step),
                                    interpolation=cv2.INTER_LINEAR)[
                step:step + self.height, step:step + self.width]
        boxes = []
        for cov in coverages:
            boxes.append(self._blend(frame, cov, full_shade))
        if self._noisy:
            self._add_noise(frame, boxes)
        return RenderedFrame(frame, truths, k)

    def motion_px(self, track: PoseTrack, t0_s: float, t1_s: float) -> float:
        """The largest image motion (px) of the floor samples and disc centres from t0 to t1."""
        pos, R = track.at([t0_s, t1_s])
        lens = self.lens
        A = R @ lens.mount  # (2, 3, 3): the optical axes in NED at t0 and t1
        c = pos + R @ lens.offset_body  # (2, 3): the optical centres
        d = self._motion_rays @ A[0].T  # the sample rays in NED at t0
        s = max(-float(c[0, 2]), 0.0) / np.maximum(d[:, 2], 0.05)
        points = np.vstack([c[0] + s[:, None] * d, self._centres])
        cam = (points[None] - c[:, None]) @ A  # (2, m, 3): the points at t0 and t1
        # only points in the lens's field at both ends (a disc far out of view moves nothing)
        front = (cam[..., 2] > lens.cos_field * np.linalg.norm(cam, axis=2)).all(axis=0)
        if not front.any():
            return 0.0
        px = lens.project(cam[:, front])  # one lens call for both ends
        return float(np.max(np.linalg.norm(px[1] - px[0], axis=1)))

    # ------------------------------------------------------------------------------ parts

    def _floor_image(self, track: PoseTrack, mid_s: float, motion: float,
                     shade: np.ndarray | None) -> np.ndarray:
        """The lit floor (H, W, 3) uint8, averaged over the floor's sub-exposures."""
        if not self._textured:
            return self._plain.copy()
        view = self.floor
        k = min(max(math.ceil(motion / _FLOOR_STEP_PX - 1e-6), 1), _FLOOR_SUBFRAMES)
        row_offsets = (view.row_y - (self.height - 1) / 2.0) * self.line_time_s
        offsets = ((np.arange(k) + 0.5) / k - 0.5) * self.exposure_s
        times = np.append((mid_s + offsets[:, None] + row_offsets[None, :]).ravel(), mid_s)
        pos, R = track.at(times)  # every grid row of every sub-exposure, then the middle
        level = view.level(-float(pos[-1, 2]))
        rows = len(row_offsets)
        patches = [view.sample(pos[j * rows:(j + 1) * rows], R[j * rows:(j + 1) * rows], level)
                   for j in range(k)]
        gain = self._half_gain_out
        if shade is not None:
            ny, nx = shade.shape
            half = cv2.resize(shade, (nx * GRID_STEP, ny * GRID_STEP),
                              interpolation=cv2.INTER_LINEAR)[
                GRID_STEP:GRID_STEP + view.half_h, GRID_STEP:GRID_STEP + view.half_w]
            gain = gain * np.power(half, _ENCODED_POWER)[..., None]
        if k == 1 and shade is None:  # one sample: lit in 8 bits (gain in 1/128 steps)
            lit = cv2.multiply(patches[0], self._half_gain_u8, scale=1.0 / _GAIN_ONE)
        else:
            acc = np.zeros((view.half_h, view.half_w, 3), np.float32)
            for patch in patches:
                cv2.accumulate(patch, acc)
            lit = cv2.convertScaleAbs(cv2.multiply(acc, gain, scale=1.0 / k))
        full = cv2.resize(lit, (2 * view.half_w, 2 * view.half_h),
                          interpolation=cv2.INTER_LINEAR)
        if full.shape[0] != self.height or full.shape[1] != self.width:
            full = np.ascontiguousarray(full[:self.height, :self.width])
        return full

    def _shadow_factor(self, track: PoseTrack, mid_s: float) -> np.ndarray | None:
        """(ny, nx) float32 light factor on the floor grid from the mid-exposure pose."""
        if not self._shadows:
            return None
        view = self.floor
        ny = view.grid_shape[0]
        pos, R = track.at(np.full(ny, mid_s))
        pts = view.floor_points(pos, R)
        factor = np.ones(pts.shape[:2])
        for x_m, y_m, radius, depth, soft in self._shadows:
            dist = np.hypot(pts[..., 0] - x_m, pts[..., 1] - y_m)
            edge = np.clip((dist - radius) / soft + 0.5, 0.0, 1.0)
            edge = edge * edge * (3.0 - 2.0 * edge)  # smoothstep: lit outside, shade inside
            factor *= 1.0 - depth * (1.0 - edge)
        return factor.astype(np.float32)

    def _blend(self, frame: np.ndarray, cov, shade: np.ndarray | None) -> tuple:
        """Blend a disc's coverage over the frame in linear light (its colour lit); returns
        the box (x0, y0, x1, y1)."""
        h, w = cov.coverage.shape
        y0, x0 = cov.y0, cov.x0
        roi = frame[y0:y0 + h, x0:x0 + w]
        floor_light = cv2.LUT(roi, LINEAR_TABLE)
        disc_light = self._gain[y0:y0 + h, x0:x0 + w] * self._disc_light[cov.index]
        if shade is not None:
            disc_light = disc_light * shade[y0:y0 + h, x0:x0 + w, None]
        c = cov.coverage[..., None]
        light = floor_light + c * (disc_light - floor_light)
        roi[...] = np.clip(np.rint(to_output(light)), 0, 255).astype(np.uint8)
        return x0, y0, x0 + w, y0 + h

    def _add_noise(self, frame: np.ndarray, boxes) -> None:
        """Read + shot noise from a seeded normal bank read at a fresh offset: the floor at
        the std of its mean level (over its few percent of contrast and the vignette the
        std changes by under 5 %: the tone curve nearly evens out shot noise), each disc's
        box at every pixel's own std (table by clean level)."""
        offset = int(self.rng.integers(0, _NOISE_BANK_EXTRA))
        end = offset + frame.size
        shape = frame.shape
        z_pos = self._z_pos[offset:end].reshape(shape)
        z_neg = self._z_neg[offset:end].reshape(shape)
        scale = 1.0 / (_NOISE_UNIT * _NOISE_UNIT)
        patches = []
        for x0, y0, x1, y1 in boxes:  # boxes may overlap: all from the clean frame first
            clean = frame[y0:y1, x0:x1]
            std = cv2.LUT(clean, self._std_table)
            patch = cv2.add(clean, cv2.multiply(std, z_pos[y0:y1, x0:x1], scale=scale))
            cv2.subtract(patch, cv2.multiply(std, z_neg[y0:y1, x0:x1], scale=scale), dst=patch)
            patches.append((x0, y0, x1, y1, patch))
        cv2.add(frame, self._floor_pos[offset:end].reshape(shape), dst=frame)
        cv2.subtract(frame, self._floor_neg[offset:end].reshape(shape), dst=frame)
        for x0, y0, x1, y1, patch in patches:
            frame[y0:y1, x0:x1] = patch
