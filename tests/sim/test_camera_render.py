"""The stand-in's camera renderer: the default camera sees the pattern from the start pose with
tilt to spare, rendered blob centroids match disc_projection's area centroids, and frames are
deterministic for a seed."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.config import CameraConfig
from companion.core.camera_model import CameraModel
from companion.core.disc_projection import project_targets
from sim.camera.renderer import CameraRenderer, quat_wxyz_to_matrix

START = np.array([2.0, 1.5, -3.0])
GOAL = np.array([0.0, 0.0, -1.0])


def _quat(rotvec) -> np.ndarray:
    x, y, z, w = Rotation.from_rotvec(rotvec).as_quat()
    return np.array([w, x, y, z])


def _tilts(max_deg: float, n_dirs: int = 24):
    """Attitudes tilted by up to max_deg in every direction (yaw 0, the spawn heading)."""
    yield np.array([1.0, 0.0, 0.0, 0.0])
    for tilt in np.linspace(max_deg / 3, max_deg, 3):
        for az in np.linspace(0, 2 * math.pi, n_dirs, endpoint=False):
            axis = np.array([math.cos(az), math.sin(az), 0.0])
            yield _quat(axis * math.radians(tilt))


def _soft_centroid(image, floor, lit, search_poly) -> tuple[np.ndarray, float]:
    """What a careful detector measures: threshold the colour change to find the blob, then
    cv2.moments of the blob's coverage (the projection of each pixel's change onto the disc
    colour's), so edge pixels count by how much of them the disc covers."""
    diff = image.astype(np.float32) - floor.astype(np.float32)
    ref = lit.astype(np.float32) - floor.astype(np.float32)
    coverage = np.clip((diff * ref).sum(axis=2) / np.maximum((ref * ref).sum(axis=2), 1e-6), 0, 1)
    near = np.zeros(image.shape[:2], np.uint8)
    cv2.fillPoly(near, [np.rint(search_poly).astype(np.int32)], 1)
    near = cv2.dilate(near, np.ones((5, 5), np.uint8))  # the blob and its soft rim
    mask = (coverage > 0.02) & (near > 0)  # the threshold: which pixels belong to this blob
    m = cv2.moments(np.where(mask, coverage, 0).astype(np.float32))
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]), m["m00"]


def test_default_camera_sees_all_discs_from_the_start_with_15_degrees_to_spare(camera_cfg, targets):
    cam = CameraModel.from_config(camera_cfg)
    worst_margin = math.inf
    for q in _tilts(15.0):
        for disc in project_targets(cam, targets, START, quat_wxyz_to_matrix(q)):
            assert disc.fully_visible, f"{disc.name} leaves the image at tilt {q}"
            lo, hi = disc.visible_px.min(axis=0), disc.visible_px.max(axis=0)
            worst_margin = min(worst_margin, lo[0] + 0.5, lo[1] + 0.5,
                               cam.width - 0.5 - hi[0], cam.height - 0.5 - hi[1])
    assert worst_margin > 5.0  # pixels between the nearest disc edge and the image border


def test_rendered_frame_shows_the_four_colours_from_the_start(camera_cfg, targets):
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(0))
    for q in _tilts(15.0, n_dirs=4):
        frame = renderer.render(START, q)
        for blob, disc in zip(targets.blobs, renderer.last_projections, strict=True):
            cx, cy = np.rint(disc.centroid_px).astype(int)
            b, g, r = (int(v) for v in frame[cy, cx])
            want_r, want_g, want_b = blob.rgb
            # Lighting dims by at most ~30 %, noise adds a few grey levels.
            assert abs(r - want_r) < 0.35 * want_r + 12 and abs(b - want_b) < 0.35 * want_b + 12
            assert abs(g - want_g) < 0.35 * want_g + 12


PINHOLE = CameraConfig(
    model="pinhole", fx_px=190.0, fy_px=190.0, distortion=[-0.28, 0.07, 0.0, 0.0, -0.008]
)
POSES = [
    (START, np.zeros(3)),
    (START, np.radians([12.0, -9.0, 0.0])),
    (GOAL, np.zeros(3)),
    (np.array([0.1, -0.05, -0.8]), np.radians([5.0, 8.0, 20.0])),
    (np.array([0.4, 0.3, -1.5]), np.radians([-10.0, 4.0, -30.0])),
]


@pytest.mark.parametrize("which", ["fisheye", "pinhole"])
def test_rendered_centroids_match_projected_area_centroids(camera_cfg, targets, which):
    cfg = camera_cfg if which == "fisheye" else PINHOLE
    renderer = CameraRenderer(cfg, targets, np.random.default_rng(1), noise_std=0.0)
    worst = 0.0
    for position, rotvec in POSES:
        frame = renderer.render(position, _quat(rotvec))
        for i, disc in enumerate(renderer.last_projections):
            assert disc.visible
            centroid, area = _soft_centroid(
                frame, renderer.floor_image, renderer.disc_colour_image(i), disc.visible_px
            )
            error = float(np.linalg.norm(centroid - disc.centroid_px))
            worst = max(worst, error)
            assert error < 0.1, f"{which} {disc.name} at {position}: {error:.3f} px"
            # Coverage integrates to the polygon's area (8-bit rounding costs a little).
            assert abs(area - disc.area_px) < 0.02 * disc.area_px + 0.5
    assert worst < 0.05  # typically 0.01-0.02 px


def test_binary_threshold_centroids_at_the_goal(camera_cfg, targets):
    """A plain binary mask is good to 0.1 px only where discs are large (near the goal)."""
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(1), noise_std=0.0)
    frame = renderer.render(GOAL, [1.0, 0.0, 0.0, 0.0])
    diff = np.abs(frame.astype(np.int16) - renderer.floor_image.astype(np.int16)).sum(axis=2)
    for i, disc in enumerate(renderer.last_projections):
        lit = renderer.disc_colour_image(i).astype(np.int16)
        full = np.abs(lit - renderer.floor_image.astype(np.int16)).sum(axis=2)
        near = np.zeros(frame.shape[:2], np.uint8)
        cv2.fillPoly(near, [np.rint(disc.visible_px).astype(np.int32)], 1)
        near = cv2.dilate(near, np.ones((5, 5), np.uint8))
        mask = ((diff > full / 2) & (near > 0)).astype(np.uint8)
        m = cv2.moments(mask, binaryImage=True)
        centroid = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        assert np.linalg.norm(centroid - disc.centroid_px) < 0.1


def test_disc_cut_by_the_image_border_renders_its_visible_part(targets):
    cam = CameraConfig(model="pinhole", fx_px=300.0, fy_px=300.0)
    renderer = CameraRenderer(cam, targets, np.random.default_rng(2), noise_std=0.0)
    # From here the red disc (north) straddles the top border of the image.
    position = np.array([-0.15, 0.0, -0.5])
    frame = renderer.render(position, [1.0, 0.0, 0.0, 0.0])
    red = renderer.last_projections[0]
    assert red.visible and not red.fully_visible and red.area_px < 0.9 * red.full_area_px
    centroid, _ = _soft_centroid(frame, renderer.floor_image, renderer.disc_colour_image(0),
                                 red.visible_px)
    assert np.linalg.norm(centroid - red.centroid_px) < 0.1


def test_upside_down_camera_sees_only_floor(camera_cfg, targets):
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(3), noise_std=0.0)
    frame = renderer.render(START, _quat([math.pi, 0.0, 0.0]))
    assert not any(d.visible for d in renderer.last_projections)
    assert np.array_equal(frame, renderer.floor_image)


def test_seeded_frames_are_deterministic_and_noise_has_its_std(camera_cfg, targets):
    a = CameraRenderer(camera_cfg, targets, np.random.default_rng(42), noise_std=3.0)
    b = CameraRenderer(camera_cfg, targets, np.random.default_rng(42), noise_std=3.0)
    c = CameraRenderer(camera_cfg, targets, np.random.default_rng(43), noise_std=3.0)
    poses = [(START, _quat([0.1, 0.0, 0.0])), (GOAL, _quat([0.0, 0.05, 0.3]))] * 3
    frames_a = [a.render(p, q) for p, q in poses]
    frames_b = [b.render(p, q) for p, q in poses]
    frames_c = [c.render(p, q) for p, q in poses]
    assert all(np.array_equal(x, y) for x, y in zip(frames_a, frames_b, strict=True))
    assert not any(np.array_equal(x, y) for x, y in zip(frames_a, frames_c, strict=True))
    assert not np.array_equal(frames_a[0], frames_a[2])  # a fresh noise draw every frame
    clean = a.noise_free(*poses[0]).astype(np.float32)
    noise = frames_a[0].astype(np.float32) - clean
    assert abs(float(noise.std()) - 3.0) < 0.3 and abs(float(noise.mean())) < 0.1


def test_bad_inputs_are_clear_errors(camera_cfg, targets):
    with pytest.raises(ValueError, match="noise_std"):
        CameraRenderer(camera_cfg, targets, np.random.default_rng(0), noise_std=-1.0)
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(0))
    with pytest.raises(ValueError, match="quaternion"):
        renderer.render(START, [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="not finite"):
        renderer.render([np.nan, 0.0, -1.0], [1.0, 0.0, 0.0, 0.0])


def test_bench_functions_report_their_figures():
    from sim.camera.bench import bench_frame_transport, bench_render

    figures = bench_render(n_poses=5, repeats=1)
    for case in ("fisheye_640x480", "fisheye_1280x720", "pinhole_640x480"):
        assert figures[f"render_{case}_median_ms"] > 0
        assert figures[f"render_{case}_p99_ms"] >= figures[f"render_{case}_median_ms"]
    from sim.camera.bench import DEFECTS_OFF, bench_realistic

    realistic = bench_realistic(n_frames=5, repeats=1)
    assert realistic["render_realistic_640x480_p99_ms"] >= realistic[
        "render_realistic_640x480_median_ms"] > 0
    for defect in DEFECTS_OFF:
        assert realistic[f"render_realistic_no_{defect}_640x480_median_ms"] > 0
    transport = bench_frame_transport(n_frames=5)
    assert transport["delivery_640x480_median_ms"] >= transport["publish_640x480_median_ms"] > 0


def test_mount_extrinsics_move_the_image(targets):
    """A camera mounted with 90 degrees of yaw sees the pattern turned by 90 degrees; an offset
    mount sees it shifted."""
    base = CameraConfig(model="pinhole", fx_px=300.0, fy_px=300.0)
    turned = base.model_copy(update={"mount": base.mount.model_copy(update={"yaw_deg": 90.0})})
    shifted = base.model_copy(update={"mount": base.mount.model_copy(
        update={"offset_m": [0.1, 0.0, 0.0]})})
    centre = np.array([319.5, 239.5])
    seen = {}
    for name, cfg in (("base", base), ("turned", turned), ("shifted", shifted)):
        r = CameraRenderer(cfg, targets, np.random.default_rng(0), noise_std=0.0)
        r.render(GOAL, [1.0, 0.0, 0.0, 0.0])
        seen[name] = np.array([p.centroid_px for p in r.last_projections]) - centre
    # Red (north) is straight up in the default image; the yawed camera sees it sideways.
    assert seen["base"][0][0] == pytest.approx(0.0, abs=1e-6) and seen["base"][0][1] < -50
    assert np.allclose(np.abs(seen["turned"][0]), np.abs(seen["base"][0][::-1]), atol=1e-6)
    # 0.1 m forward at 1 m height: the pattern moves about 30 px down the image.
    assert np.allclose(seen["shifted"][:, 1] - seen["base"][:, 1], 30.0, atol=1.0)
