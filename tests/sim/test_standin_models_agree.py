"""The stand-in's own models agree with the companion's on the documented conventions.

The stand-in projects, spins its motors and rotates with its own code (so an error in the
companion's cannot cancel out in closed loop); these tests hold the two implementations to
the same numbers where docs/CONVENTIONS.md and docs/WIRE.md §2.8 say they must agree."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.config import CameraConfig
from companion.core import quaternion, thrust_model
from companion.core.camera_model import CameraModel, world_to_body
from companion.core.disc_projection import project_targets
from sim import rotations
from sim.camera.lens import Lens
from sim.camera.renderer import CameraRenderer
from sim.physics import motor_curve

PINHOLE = CameraConfig(
    model="pinhole", fx_px=190.0, fy_px=190.0, distortion=[-0.28, 0.07, 0.0, 0.0, -0.008]
)


def _mounted(cfg: CameraConfig, g: np.random.Generator) -> CameraConfig:
    """The same lens with a random mount: a few degrees of each angle, any yaw, an offset."""
    mount = cfg.mount.model_copy(update={
        "roll_deg": float(g.uniform(-10, 10)), "pitch_deg": float(g.uniform(-10, 10)),
        "yaw_deg": float(g.uniform(-180, 180)),
        "offset_m": g.uniform(-0.1, 0.1, 3).tolist()})
    return cfg.model_copy(update={"mount": mount})


def _random_scene(lens: Lens, g: np.random.Generator):
    """A pose and floor-like points that this pose's camera sees inside its field cone."""
    position = np.array([g.uniform(-3, 3), g.uniform(-3, 3), -g.uniform(0.5, 10.0)])
    R = Rotation.from_rotvec(g.normal(0.0, 0.3, 3)).as_matrix()
    pose = lens.pose(position, R)
    points = position + g.uniform(-8, 8, (400, 3)) * (1.0, 1.0, 0.0)
    points[:, 2] = g.uniform(-0.2, 0.2, 400)  # on and about the floor
    cam = pose.to_cam(points)
    keep = cam[:, 2] > lens.cos_field * np.linalg.norm(cam, axis=1)
    return position, R, points[keep]


@pytest.mark.parametrize("which", ["fisheye", "pinhole"])
def test_the_stand_ins_projection_is_the_companions_camera_model(camera_cfg, which):
    """World -> pixel through the pose and the mount: stand-in and companion to 1e-6 px
    (both are OpenCV on the same calibration; any sign or axis mistake is pixels off)."""
    g = np.random.default_rng(11 if which == "fisheye" else 12)
    base = camera_cfg if which == "fisheye" else PINHOLE
    compared = 0
    for _ in range(40):
        cfg = _mounted(base, g)
        lens, model = Lens(cfg), CameraModel.from_config(cfg)
        position, R, points = _random_scene(lens, g)
        ours = lens.project(lens.pose(position, R).to_cam(points))
        theirs = model.project_cam(model.body_to_cam(world_to_body(points, position, R)))
        assert np.abs(ours - theirs).max() < 1e-6
        compared += len(points)
    assert compared > 2000


def test_rendered_truth_centroids_are_the_companions_area_centroids(camera_cfg, targets):
    """The discs' visible area centroids the stand-in renders agree with the companion's
    projection of the same discs; both sample the rim to a 0.02 px chord error, which moves
    an area centroid by far less than 1e-3 px."""
    g = np.random.default_rng(5)
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(0), noise_std=0.0)
    model = CameraModel.from_config(camera_cfg)
    seen = 0
    for _ in range(60):
        position = np.array([g.uniform(-2, 2), g.uniform(-2, 2), -g.uniform(0.8, 8.0)])
        quat_xyzw = Rotation.from_rotvec(g.normal(0.0, 0.3, 3)).as_quat()
        renderer.render(position, np.roll(quat_xyzw, 1))
        R = Rotation.from_quat(quat_xyzw).as_matrix()
        for ours, theirs in zip(renderer.last_projections,
                                project_targets(model, targets, position, R, tol_px=0.02),
                                strict=True):
            assert ours.fully_visible == theirs.fully_visible
            assert ours.visible == theirs.visible
            if ours.visible:
                assert np.abs(ours.centroid_px - theirs.centroid_px).max() < 1e-3
                assert ours.area_px == pytest.approx(theirs.area_px, rel=1e-4)
                seen += 1
    assert seen > 150


unit = st.floats(0.0, 1.0)
factor = st.floats(0.0, 1.0)


# The inverses are compared through the forward curves: the companion's closed form
# (-b + sqrt(b^2 + 4 f c)) / 2 f cancels for tiny f (4e-7 off at f = 1.6e-10, u = 1), the
# stand-in's 2 c / (b + sqrt(...)) does not, so each inverse must undo the other's curve.
@given(u=unit, f=factor)
def test_the_stand_ins_motor_curve_is_the_companions_thrust_curve(u, f):
    c = motor_curve.relative_thrust(u, f)
    assert c == pytest.approx(thrust_model.thrust_curve(u, f), abs=1e-15)
    assert motor_curve.command_for_relative_thrust(thrust_model.thrust_curve(u, f), f) == \
        pytest.approx(u, abs=1e-12)


@given(thrust=unit, hover=st.floats(0.05, 0.95), f=factor, mass=st.floats(0.2, 20.0))
def test_normalized_thrust_means_the_same_force_in_both_programs(thrust, hover, f, mass):
    """docs/WIRE.md §2.8: T means m g c(T) / c(T_h) to both; hover at T_h is m g."""
    force = motor_curve.collective_force_n(thrust, mass, hover, f)
    assert force == pytest.approx(thrust_model.thrust_to_newtons(thrust, mass, hover, f),
                                  rel=1e-12, abs=1e-12)
    assert motor_curve.collective_for_force(
        thrust_model.thrust_to_newtons(thrust, mass, hover, f), mass, hover, f) == \
        pytest.approx(thrust, abs=1e-9)
    weight = mass * motor_curve.STANDARD_GRAVITY
    assert motor_curve.collective_force_n(hover, mass, hover, f) == pytest.approx(weight)
    assert thrust_model.newtons_to_thrust(weight, mass, hover, f) == pytest.approx(hover)


def test_the_stand_ins_rotations_are_the_companions_quaternions():
    g = np.random.default_rng(3)
    for _ in range(500):
        roll, pitch, yaw = g.uniform(-math.pi, math.pi), g.uniform(-1.5, 1.5), g.uniform(
            -math.pi, math.pi)
        q = rotations.quat_from_euler(roll, pitch, yaw)
        assert np.allclose(q, quaternion.quat_from_euler(roll, pitch, yaw), atol=1e-12)
        assert np.allclose(rotations.quat_to_euler(q), quaternion.quat_to_euler(q), atol=1e-9)
        assert np.allclose(rotations.quat_to_matrix(q), quaternion.quat_to_matrix(q), atol=1e-12)
        a, b = tuple(g.normal(size=4)), tuple(g.normal(size=4))
        assert np.allclose(rotations.quat_mul(a, b), quaternion.quat_mul(a, b), atol=1e-12)
        R = quaternion.quat_to_matrix(q)
        assert np.allclose(rotations.quat_from_matrix_columns(*R.T),
                           quaternion.quat_from_matrix_columns(*map(tuple, R.T)), atol=1e-12)


def test_the_stand_ins_matrix_to_quaternion_holds_at_half_turns_and_near_identity():
    """The largest component comes from the diagonal, the others from the off-diagonal terms
    divided by it: rounding-level error (1e-12) at half turns (w = 0), near the identity and
    between."""
    g = np.random.default_rng(8)
    axes = g.normal(size=(600, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([np.full(200, math.pi), np.full(200, 1e-9),
                             g.uniform(0, math.pi, 200)])
    for R in Rotation.from_rotvec(axes * angles[:, None]).as_matrix():
        q = rotations.quat_from_matrix_columns(*R.T)
        assert q[0] >= 0.0
        assert np.abs(rotations.quat_to_matrix(q) - R).max() < 1e-12
