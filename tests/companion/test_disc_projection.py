"""disc_projection: projected outlines and area centroids of floor discs, against closed forms
for a pinhole camera, dense sampling, and the visibility/clipping rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.config import CameraConfig, Target, TargetsConfig
from companion.core.camera_model import CameraModel
from companion.core.disc_projection import (
    DiscNotVisible,
    DiscProjector,
    area_centroids_px,
    clip_polygon_to_rect,
    polygon_area_centroid,
    project_disc,
    project_discs,
    project_targets,
)
from companion.core.errors import CameraModelError, NonFiniteInput

PINHOLE = CameraModel.from_config(CameraConfig(model="pinhole", fx_px=400.0, fy_px=400.0))
FISHEYE = CameraModel.from_config(CameraConfig())  # the default fisheye
LEVEL = np.eye(3)


def _ellipse_centre_pinhole(cam, center, radius, position):
    """Closed form: a level pinhole sees a floor circle as a circle (fronto-parallel)."""
    depth = center[2] - position[2]
    f = cam.K[0, 0]
    # Default mount: image x = body y (east), image y = -body x (north).
    u = cam.K[0, 2] + f * (center[1] - position[1]) / depth
    v = cam.K[1, 2] - f * (center[0] - position[0]) / depth
    return np.array([u, v]), math.pi * (f * radius / depth) ** 2


def test_level_pinhole_matches_the_closed_form():
    center = np.array([0.3, -0.2, 0.0])
    proj = project_disc(PINHOLE, center, 0.06, [0.0, 0.0, -1.5], LEVEL)
    c, area = _ellipse_centre_pinhole(PINHOLE, center, 0.06, np.array([0.0, 0.0, -1.5]))
    assert proj.fully_visible
    assert np.allclose(proj.centroid_px, c, atol=1e-6)
    assert abs(proj.area_px - area) < 0.001 * area  # chord error of the sampled rim


def test_tilted_view_centroid_is_not_the_projected_centre():
    """Perspective moves the centroid of an oblique disc towards the near side."""
    R = Rotation.from_euler("x", -35, degrees=True).as_matrix()  # looks east, at the disc
    center = np.array([0.0, 0.0, 0.0])
    proj = project_disc(PINHOLE, center, 0.3, [0.0, -1.0, -1.0], R)
    pts_cam = PINHOLE.body_to_cam((center - [0.0, -1.0, -1.0]) @ R)
    centre_px = PINHOLE.project_cam(pts_cam)[0]
    # Dense-sampled reference for the polygon centroid.
    phi = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    rim = center + 0.3 * np.column_stack([np.cos(phi), np.sin(phi), 0 * phi])
    dense = PINHOLE.project_cam(PINHOLE.body_to_cam((rim - [0.0, -1.0, -1.0]) @ R))
    _, ref = polygon_area_centroid(dense)
    assert np.linalg.norm(proj.centroid_px - ref) < 0.01
    assert np.linalg.norm(proj.centroid_px - centre_px) > 1.0


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-1.5, 1.5), y=st.floats(-1.5, 1.5), z=st.floats(-4.0, -0.5),
    roll=st.floats(-25, 25), pitch=st.floats(-25, 25), yaw=st.floats(-180, 180),
)
def test_adaptive_vertex_count_is_sub_pixel_accurate(x, y, z, roll, pitch, yaw):
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    center = np.array([0.25, 0.0, 0.0])
    proj = project_disc(FISHEYE, center, 0.06, [x, y, z], R)
    if not proj.fully_visible:
        return
    phi = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    rim = center + 0.06 * np.column_stack([np.cos(phi), np.sin(phi), 0 * phi])
    dense = FISHEYE.project_cam(FISHEYE.body_to_cam((rim - [x, y, z]) @ R))
    area, ref = polygon_area_centroid(dense)
    assert np.linalg.norm(proj.centroid_px - ref) < 0.01
    assert abs(proj.area_px - area) < 0.005 * area + 0.05


def test_clipping_to_the_image():
    square = np.array([[-10.0, 10.0], [10.0, 10.0], [10.0, 30.0], [-10.0, 30.0]])
    clipped = clip_polygon_to_rect(square, -0.5, -0.5, 639.5, 479.5)
    area, centroid = polygon_area_centroid(clipped)
    assert area == pytest.approx(10.5 * 20)
    assert np.allclose(centroid, [(10 - 0.5) / 2, 20.0])
    # A disc half out of the image: area and centroid of the visible half.
    proj = project_disc(PINHOLE, [0.0, 0.8, 0.0], 0.1, [0.0, 0.0, -1.0], LEVEL)
    c, full = _ellipse_centre_pinhole(PINHOLE, np.array([0.0, 0.8, 0.0]), 0.1, np.zeros(3) - [0, 0, 1])
    assert c[0] == pytest.approx(639.5)
    assert proj.visible and not proj.fully_visible
    assert proj.area_px == pytest.approx(full / 2, rel=0.002)
    assert proj.centroid_px[0] == pytest.approx(639.5 - 4 * 40 / (3 * math.pi), abs=0.05)


def test_behind_and_partly_behind_the_camera():
    up = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    assert not project_disc(FISHEYE, [0.0, 0.0, 0.0], 0.06, [0.0, 0.0, -1.0], up).visible
    # Camera on the floor plane's level looking sideways: the disc straddles the field edge.
    side = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    proj = project_disc(FISHEYE, [0.0, 0.0, 0.0], 0.5, [0.0, 0.0, -0.01], side)
    assert not proj.fully_visible
    assert np.all(np.isfinite(proj.outline_px))


def test_area_centroids_px_and_errors():
    targets = TargetsConfig(blobs=[
        Target(name="a", x_m=0.25, y_m=0.0, rgb=[255, 0, 0]),
        Target(name="b", x_m=-0.25, y_m=0.0, rgb=[0, 255, 0]),
        Target(name="c", x_m=0.0, y_m=0.25, rgb=[0, 0, 255]),
    ])
    px = area_centroids_px(FISHEYE, targets, [0.0, 0.0, -1.0], LEVEL)
    assert px.shape == (3, 2)
    assert [p.name for p in project_targets(FISHEYE, targets, [0, 0, -1.0], LEVEL)] == ["a", "b", "c"]
    with pytest.raises(DiscNotVisible, match="a"):
        area_centroids_px(PINHOLE, targets, [-0.25, 0.0, -0.3], LEVEL)
    with pytest.raises(NonFiniteInput):
        project_disc(FISHEYE, [0.0, 0.0, 0.0], 0.06, [np.nan, 0.0, -1.0], LEVEL)
    with pytest.raises(CameraModelError, match="radius"):
        project_disc(FISHEYE, [0.0, 0.0, 0.0], -0.06, [0.0, 0.0, -1.0], LEVEL)


def test_measured_rays_differ_from_centre_rays_by_the_centroid_bias():
    from companion.core.disc_projection import measured_rays_body

    targets = TargetsConfig(blobs=[
        Target(name="a", x_m=0.25, y_m=0.0, rgb=[255, 0, 0]),
        Target(name="b", x_m=0.0, y_m=0.25, rgb=[0, 255, 0]),
    ])
    position = np.array([2.0, 1.5, -3.0])
    rays = measured_rays_body(FISHEYE, targets, position, LEVEL)
    centres = targets.points_inertial() - position  # body = NED when level
    centre_rays = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    angle = np.arccos(np.clip((rays * centre_rays).sum(axis=1), -1, 1))
    # Small but not zero: ~0.03 px at ~4 mrad/px here, i.e. around 1e-4 rad.
    assert np.all(angle < 1e-3) and np.all(angle > 1e-6)


# ------------------------------------------------------------------ the prepared projector

DEFAULT_TARGETS = TargetsConfig(blobs=[
    Target(name="red", x_m=2.25, y_m=1.5, rgb=[255, 0, 0]),
    Target(name="green", x_m=1.75, y_m=1.5, rgb=[0, 255, 0]),
    Target(name="blue", x_m=2.0, y_m=1.75, rgb=[0, 0, 255]),
    Target(name="yellow", x_m=2.0, y_m=1.25, rgb=[255, 255, 0]),
])


def _random_poses(n: int, seed: int):
    """Hover-like poses over the pattern (most see every disc) and wilder ones (cut or lost)."""
    g = np.random.default_rng(seed)
    for i in range(n):
        spread = 0.3 if i % 2 else 1.2
        position = np.array([2.0 + g.uniform(-1.5, 1.5), 1.5 + g.uniform(-1.5, 1.5),
                             -g.uniform(0.05, 5.0)])
        yield position, Rotation.from_rotvec(g.normal(0.0, spread, 3)).as_matrix()


def _sampled_reference(camera, center, radius, n, position, R):
    """One disc the plain way: n rim samples, each through the camera model, then the
    shoelace formula (what the prepared projector must reproduce when the disc is in view)."""
    phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    rim = center + radius * np.column_stack([np.cos(phi), np.sin(phi), 0.0 * phi])
    pixels = camera.project_cam(camera.body_to_cam((rim - position) @ R))
    area, centroid = polygon_area_centroid(pixels)
    return pixels, area, centroid


@pytest.mark.parametrize("camera", [FISHEYE, PINHOLE], ids=["fisheye", "pinhole"])
def test_prepared_projector_equals_the_per_disc_computation(camera):
    """Outlines, areas and centroids of wholly visible discs match sampling each disc alone
    through the camera model to 1e-9 px (float rounding of the batched arithmetic only)."""
    centres = DEFAULT_TARGETS.points_inertial()
    radii = np.array([b.radius_m for b in DEFAULT_TARGETS.blobs])
    projector = DiscProjector(camera, centres, radii, tol_px=0.02)
    checked = 0
    for position, R in _random_poses(300, seed=1):
        for i, proj in enumerate(projector.project(position, R)):
            if not proj.fully_visible:
                continue
            pixels, area, centroid = _sampled_reference(camera, centres[i], radii[i],
                                                        len(proj.outline_px), position, R)
            assert np.abs(proj.outline_px - pixels).max() < 1e-9
            assert abs(proj.area_px - area) < 1e-9 * max(1.0, area)
            assert np.abs(proj.centroid_px - centroid).max() < 1e-9
            checked += 1
    assert checked > 300  # most hover poses see all four discs


def test_fisheye_outlines_are_bit_for_bit_what_fisheye_projectpoints_gives():
    """The projector's lens call (x/z, y/z then cv2.fisheye.distortPoints, no Jacobian) makes
    exactly the pixels of cv2.fisheye.projectPoints with a zero pose, so rendered frames do
    not change by a bit; checked on the projector's own rims and on a million wild points."""
    import cv2

    centres = DEFAULT_TARGETS.points_inertial()
    radii = np.array([b.radius_m for b in DEFAULT_TARGETS.blobs])
    projector = DiscProjector(FISHEYE, centres, radii, tol_px=0.02)
    zero = np.zeros(3)
    checked = 0
    for position, R in _random_poses(200, seed=3):
        got, stack = projector.project_stacked(position, R)
        if stack is None:
            continue
        A = R @ FISHEYE.R_body_cam
        b = -(position @ A) - FISHEYE.t_body_cam @ FISHEYE.R_body_cam
        n = stack.outlines.shape[1]
        rims = projector.rim_samples(n)[stack.discs] @ A + b
        want, _ = cv2.fisheye.projectPoints(rims.reshape(-1, 1, 3), zero, zero, FISHEYE.K,
                                            FISHEYE.dist)
        assert np.array_equal(stack.outlines.reshape(-1, 2), want.reshape(-1, 2))
        checked += 1
    assert checked > 100
    g = np.random.default_rng(4)
    pts = np.column_stack([g.normal(0, 2, 10**6), g.normal(0, 2, 10**6),
                           g.uniform(1e-3, 6, 10**6)])
    want, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), zero, zero, FISHEYE.K,
                                        FISHEYE.dist)
    got = cv2.fisheye.distortPoints((pts[:, :2] / pts[:, 2:]).reshape(-1, 1, 2), FISHEYE.K,
                                    FISHEYE.dist)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))


def test_prepared_projector_is_project_discs_whatever_it_projected_before():
    """Its caches (rim samples per vertex count) never leak one pose into the next: a
    projector reused over many poses gives exactly what a fresh project_discs call gives."""
    centres = DEFAULT_TARGETS.points_inertial()
    radii = np.array([b.radius_m for b in DEFAULT_TARGETS.blobs])
    names = [b.name for b in DEFAULT_TARGETS.blobs]
    projector = DiscProjector(FISHEYE, centres, radii, names=names)
    cut = 0
    for position, R in _random_poses(200, seed=2):
        got, stack = projector.project_stacked(position, R)
        want = project_discs(FISHEYE, centres, radii, position, R, names=names)
        for a, b in zip(got, want, strict=True):
            assert (a.name, a.visible, a.fully_visible) == (b.name, b.visible, b.fully_visible)
            assert np.array_equal(a.outline_px, b.outline_px)
            assert np.array_equal(a.visible_px, b.visible_px)
            assert a.area_px == b.area_px and a.full_area_px == b.full_area_px
            assert (a.centroid_px is None) == (b.centroid_px is None)
            if a.centroid_px is not None:
                assert np.array_equal(a.centroid_px, b.centroid_px)
        # the stack holds exactly the wholly visible discs, with their bounds
        whole = [i for i, p in enumerate(got) if p.fully_visible]
        cut += len(whole) < len(got)
        if not whole:
            assert stack is None
            continue
        assert stack is not None and stack.discs == whole
        for row, i in enumerate(stack.discs):
            assert np.array_equal(stack.outlines[row], got[i].outline_px)
            assert stack.lo[row] == tuple(got[i].outline_px.min(axis=0).tolist())
            assert stack.hi[row] == tuple(got[i].outline_px.max(axis=0).tolist())
    assert cut > 20  # the partial and empty cases were exercised too


def test_project_outlines_is_project_stacked_without_the_per_disc_results_when_all_in_view():
    centres = DEFAULT_TARGETS.points_inertial()
    radii = np.array([b.radius_m for b in DEFAULT_TARGETS.blobs])
    projector = DiscProjector(FISHEYE, centres, radii, tol_px=0.02)
    lean = 0
    for position, R in _random_poses(300, seed=5):
        results, stack = projector.project_outlines(position, R)
        want, want_stack = projector.project_stacked(position, R)
        if results is None:  # every disc wholly in view: the same stack, nothing else
            lean += 1
            assert all(p.fully_visible for p in want) and want_stack is not None
        else:
            assert len(results) == len(want)
            for a, b in zip(results, want, strict=True):
                assert np.array_equal(a.visible_px, b.visible_px)
                assert (a.area_px, a.fully_visible) == (b.area_px, b.fully_visible)
        assert (stack is None) == (want_stack is None)
        if stack is not None:
            assert np.array_equal(stack.outlines, want_stack.outlines)
            assert (stack.discs, stack.lo, stack.hi) == (
                want_stack.discs, want_stack.lo, want_stack.hi)
    assert 50 < lean < 300  # both paths taken


def test_prepared_projector_rejects_bad_input_with_clear_errors():
    centres = DEFAULT_TARGETS.points_inertial()
    radii = np.array([b.radius_m for b in DEFAULT_TARGETS.blobs])
    with pytest.raises(CameraModelError, match="one name per disc"):
        DiscProjector(FISHEYE, centres, radii, names=["only-one"])
    with pytest.raises(CameraModelError, match="radius"):
        DiscProjector(FISHEYE, centres, radii[:2])
    with pytest.raises(CameraModelError, match="tol_px"):
        DiscProjector(FISHEYE, centres, radii, tol_px=0.0)
    with pytest.raises(NonFiniteInput):
        DiscProjector(FISHEYE, centres * np.nan, radii)
    with pytest.raises(CameraModelError, match="no pixels"):
        DiscProjector(CameraModel.from_config(CameraConfig(model="sphere")), centres, radii)
    projector = DiscProjector(FISHEYE, centres, radii)
    with pytest.raises(NonFiniteInput):
        projector.project([2.0, math.inf, -3.0], LEVEL)
    with pytest.raises(NonFiniteInput):
        projector.project([2.0, 1.5, -3.0], LEVEL * np.nan)
    with pytest.raises(CameraModelError, match="3-vector"):
        projector.project([2.0, 1.5], LEVEL)
    assert DiscProjector(FISHEYE, np.zeros((0, 3)), np.zeros(0)).project_stacked(
        [0.0, 0.0, -1.0], LEVEL) == ([], None)
