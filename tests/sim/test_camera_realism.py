"""The realistic camera (`[camera_realism]`, docs/CAMERA.md): motion blur as long as the motion
over the exposure, rolling-shutter skew, centroid truth equal to the blurred blob's intensity
centroid, a floor texture that moves with the pose, seeded determinism, clear errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from companion.config import CameraConfig, TargetsConfig
from sim.camera.pose_track import PoseTrack, quats_to_matrices
from sim.camera.realistic_renderer import RealisticRenderer
from sim.camera.tone import to_linear
from sim.config import CameraRealismConfig
from sim.rotations import quat_to_matrix

F_PX = 250.0
PINHOLE = CameraConfig(model="pinhole", fx_px=F_PX, fy_px=F_PX)  # no distortion: f dx / h
FLOOR_BGR = (118, 124, 128)  # the plain floor's colour
# One disc under the camera, red, 6 cm.
ONE_DISC = TargetsConfig(blobs=[{"name": "red", "x_m": 0.0, "y_m": 0.0, "radius_m": 0.06,
                                 "rgb": [220, 40, 40]}])
# Everything off but the exposure: a plain floor, no lighting, no noise, no defocus.
BARE = dict(floor="plain", distractors=[], shadows=[], vignette=0.0, gradient=0.0,
            white_balance_rgb=[1.0, 1.0, 1.0], read_noise_dn=0.0, shot_noise_dn=0.0,
            defocus_px=0.0, line_time_us=0.0, exposure_ms=8.0)


def _realism(**changes) -> CameraRealismConfig:
    return CameraRealismConfig(**{**BARE, **changes})


def _renderer(realism: CameraRealismConfig, camera=PINHOLE, targets=ONE_DISC, seed=0):
    return RealisticRenderer(camera, targets, realism, np.random.default_rng(seed))


def _moving_track(start_ned, velocity_ned, t0=-0.05, t1=0.05, dt=0.0025) -> PoseTrack:
    """Level flight at constant velocity, sampled like the physics (2.5 ms)."""
    track = PoseTrack()
    for t in np.arange(t0, t1 + dt / 2, dt):
        track.add(float(t), np.asarray(start_ned) + np.asarray(velocity_ned) * t,
                  [1.0, 0.0, 0.0, 0.0])
    return track


def _coverage(image: np.ndarray) -> np.ndarray:
    """The red disc's coverage per pixel, from the red channel in linear light (the renderer
    blends light: floor + c (disc - floor))."""
    red = to_linear(image[..., 2].astype(np.float64))
    floor, disc = to_linear(np.array(FLOOR_BGR[2])), to_linear(np.array(220.0))
    return np.clip((red - floor) / (disc - floor), 0.0, 1.0)


def _moments(c: np.ndarray) -> tuple[float, float, float, float]:
    """Centroid (x, y) and variances along x and y of a coverage image."""
    ys, xs = np.indices(c.shape)
    m = c.sum()
    cx, cy = (c * xs).sum() / m, (c * ys).sum() / m
    return cx, cy, (c * (xs - cx) ** 2).sum() / m, (c * (ys - cy) ** 2).sum() / m


def test_pose_track_matrices_are_the_standins_rotations():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    got = quats_to_matrices(q)
    for qi, Ri in zip(q, got, strict=True):
        assert np.allclose(Ri, quat_to_matrix(qi), atol=1e-12)


def test_blur_length_is_the_motion_over_the_exposure():
    """A disc smeared by b px has its variance along the motion raised by b^2/12 (a uniform
    smear), times (1 - 1/K^2) for K evenly spaced sub-exposures; b = f v T / h."""
    h, v, exposure_ms = 1.0, 4.0, 8.0
    small = TargetsConfig(blobs=[ONE_DISC.blobs[0].model_copy(update={"radius_m": 0.02})])
    renderer = _renderer(_realism(exposure_ms=exposure_ms, max_subframes=64, blur_step_px=0.5),
                         targets=small)
    still = renderer.render(_moving_track([0.0, 0.0, -h], [0.0, 0.0, 0.0]), 0.0)
    moving = renderer.render(_moving_track([0.0, 0.0, -h], [0.0, v, 0.0]), 0.0)  # east
    b = F_PX * v * exposure_ms / 1000.0 / h  # 8 px, on a disc of radius 5 px
    k = moving.subframes
    assert k == math.ceil(b / 0.5)  # one sub-exposure per 0.5 px of motion
    _, _, var_x0, var_y0 = _moments(_coverage(still.image))
    _, _, var_x1, var_y1 = _moments(_coverage(moving.image))
    want = b * b / 12.0 * (1.0 - 1.0 / (k * k))
    # 3 %: the disc's own variance (r^2 / 4 = 6.25 px^2) is measured through 8-bit output
    # levels; their rounding at the rim moves each variance by ~0.05 px^2 (0.9 % of b^2/12)
    assert var_x1 - var_x0 == pytest.approx(want, rel=0.03)
    assert abs(var_y1 - var_y0) < 0.02 * want  # nothing across the motion


def test_rolling_shutter_skews_a_vertical_edge_by_rate_times_line_time():
    """Flying east (image right), the floor moves left across the image at v_px = f v / h
    px/s; each row is read line_time after the one above, so each row of the disc sits
    v_px * line_time further left: the coverage's per-row centroid leans by that slope."""
    h, v, line_us = 0.5, 3.0, 100.0
    renderer = _renderer(_realism(exposure_ms=0.0, line_time_us=line_us))
    frame = renderer.render(_moving_track([0.0, 0.0, -h], [0.0, v, 0.0], -0.06, 0.06), 0.0)
    c = _coverage(frame.image)
    rows = np.nonzero(c.sum(axis=1) > 20)[0]  # rows well inside the disc
    xs = np.arange(c.shape[1])
    centres = [(c[r] * xs).sum() / c[r].sum() for r in rows]
    slope = np.polyfit(rows, centres, 1)[0]
    want = -F_PX * v / h * line_us * 1e-6  # 0.15 px per row, to the left
    # 2 %: sub-pixel centroids of rows of 1-60 px of 8-bit coverage (measured 0.4 %)
    assert slope == pytest.approx(want, rel=0.02)


@pytest.mark.parametrize("line_us", [0.0, 25.0])
def test_truth_centroid_is_the_blurred_blobs_intensity_centroid(line_us):
    """Blurred by motion, rotation and defocus, the rendered noise-free blob's intensity
    centroid (in linear light) is the truth's exposure-averaged area centroid. Tolerance
    0.03 px: 8-bit rounding moves it by ~0.002 px (coverage steps of 0.007 over ~1000
    pixels at ~15 px lever arm), the supersampled fill by up to ~0.02 px."""
    renderer = _renderer(_realism(line_time_us=line_us, defocus_px=0.8, exposure_ms=10.0))
    track = PoseTrack()
    for t in np.arange(-0.05, 0.0501, 0.0025):  # flying and yawing and rolling
        rot = np.array([0.3 * t, 0.0, 2.0 * t])
        x, y, z, w = _rotvec_quat(rot)
        track.add(float(t), [0.05 + 0.4 * t, 0.03 - 0.8 * t, -0.8], [w, x, y, z])
    frame = renderer.render(track, 0.0)
    assert frame.subframes > 1
    (truth,) = frame.truths
    cx, cy, _, _ = _moments(_coverage(frame.image))
    assert np.hypot(cx - truth.centroid_px[0], cy - truth.centroid_px[1]) < 0.03
    assert truth.visible_fraction == pytest.approx(1.0)
    assert truth.radius_px == pytest.approx(F_PX * 0.06 / 0.8, rel=0.02)


def _rotvec_quat(rotvec) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_quat()


def test_floor_texture_moves_with_the_pose():
    """Flying dx north at height h moves the floor f dx / h px down the image (the top of
    the image is forward): measured by phase correlation of two noise-free frames."""
    h, dx = 1.0, 0.02
    renderer = _renderer(_realism(floor="concrete", exposure_ms=0.0))
    far_targets_pose = [3.0, 3.0, -h]  # the disc far out of view: only floor
    a = renderer.render(_moving_track(far_targets_pose, [0, 0, 0]), 0.0).image
    b = renderer.render(_moving_track(np.add(far_targets_pose, [dx, 0, 0]), [0, 0, 0]), 0.0).image
    crop = (slice(140, 340), slice(220, 420))
    ga = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)[crop].astype(np.float32)
    gb = cv2.cvtColor(b, cv2.COLOR_BGR2GRAY)[crop].astype(np.float32)
    assert float(ga.std()) > 1.0  # there is a texture to see (a plain floor: 0)
    (sx, sy), _ = cv2.phaseCorrelate(ga, gb)
    # 0.2 px: phase correlation of a smooth texture, and the floor's half-resolution grid
    assert sy == pytest.approx(F_PX * dx / h, abs=0.2) and abs(sx) < 0.2


def test_the_lighting_and_cast_are_on_the_floor_and_the_discs():
    """Vignetting darkens the corners; the warm cast raises red over blue on grey."""
    renderer = _renderer(_realism(vignette=0.35, white_balance_rgb=[1.05, 1.0, 0.93],
                                  exposure_ms=0.0))
    image = renderer.render(_moving_track([3.0, 3.0, -1.0], [0, 0, 0]), 0.0).image
    centre = image[230:250, 310:330].reshape(-1, 3).mean(axis=0)
    corner = image[:20, :20].reshape(-1, 3).mean(axis=0)
    assert corner.mean() < 0.9 * centre.mean()
    assert centre[2] - centre[0] > FLOOR_BGR[2] - FLOOR_BGR[0] + 5  # R - B grew


def test_noise_grows_with_the_shot_noise_and_is_seeded():
    track = _moving_track([3.0, 3.0, -1.0], [0, 0, 0])
    base = _renderer(_realism(exposure_ms=0.0)).render(track, 0.0).image.astype(np.float64)

    def noise_std(shot_dn: float) -> float:
        r = _renderer(_realism(read_noise_dn=1.5, shot_noise_dn=shot_dn, exposure_ms=0.0))
        return float((r.render(track, 0.0).image - base).std())

    # mid-grey shows the read noise through the curve's slope (~0.4 DN) and the shot noise
    assert 0.2 < noise_std(0.0) < 0.8 and noise_std(4.0) == pytest.approx(4.0, rel=0.1)
    a, b = (_renderer(_realism(shot_noise_dn=4.0, exposure_ms=0.0), seed=9) for _ in range(2))
    first = a.render(track, 0.0).image
    assert np.array_equal(first, b.render(track, 0.0).image)  # the same seed, the same draw
    assert not np.array_equal(first, a.render(track, 0.0).image)  # a fresh draw per frame


def test_a_shadow_darkens_the_part_of_the_disc_it_covers():
    """A shadow edge through the disc's middle (east half shaded): the shaded half has half
    the light (the shadow's depth), the other half is as bright as without the shadow."""
    shadow = {"x_m": 0.0, "y_m": 0.5, "radius_m": 0.5, "depth": 0.5, "softness_m": 0.005}
    lit = _renderer(_realism(exposure_ms=0.0))
    shaded = _renderer(_realism(exposure_ms=0.0, shadows=[shadow]))
    track = _moving_track([0.0, 0.0, -0.5], [0, 0, 0])
    a = to_linear(lit.render(track, 0.0).image[..., 2].astype(np.float64))
    b = to_linear(shaded.render(track, 0.0).image[..., 2].astype(np.float64))
    # the disc (30 px radius) about the centre (319.5, 239.5); east is image right; the
    # shadow is evaluated on the floor grid (every 16 px), so its edge is soft over 311-328
    west, east = (slice(230, 250), slice(294, 308)), (slice(230, 250), slice(331, 345))
    assert np.allclose(b[west], a[west], rtol=0.02)
    assert np.allclose(b[east] / a[east], 0.5, atol=0.03)


def test_default_realism_is_deterministic_for_a_seed(camera_cfg, targets):
    realism = CameraRealismConfig()
    track = PoseTrack()
    for t in np.arange(-0.05, 0.0501, 0.0025):
        track.add(float(t), [2.0 - 0.3 * t, 1.5 - 0.2 * t, -3.0 + 0.5 * t], [1.0, 0.0, 0.0, 0.0])
    frames = []
    for seed in (5, 5, 6):
        r = RealisticRenderer(camera_cfg, targets, realism, np.random.default_rng(seed))
        frames.append([r.render(track, t).image for t in (-0.02, 0.0, 0.02)])
    assert all(np.array_equal(a, b) for a, b in zip(frames[0], frames[1], strict=True))
    assert not np.array_equal(frames[0][0], frames[2][0])


def test_bad_realism_values_are_clear_errors():
    with pytest.raises(ValidationError, match="white_balance_rgb"):
        CameraRealismConfig(white_balance_rgb=[3.0, 1.0, 1.0])
    with pytest.raises(ValidationError, match="exposure_ms"):
        CameraRealismConfig(exposure_ms=-1.0)
    with pytest.raises(ValidationError, match="floor"):
        CameraRealismConfig(floor="marble")
