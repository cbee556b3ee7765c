"""q, Q and delta (eqs. 9-12), the goal feature, and the typed errors on degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.core.errors import DegenerateTargets, NonFiniteInput, TargetAboveHorizon
from companion.core.features import (
    E3,
    features_at,
    goal_feature,
    goal_from_q_star,
    image_error,
    rays_to_features,
    true_rays_body,
)

POINTS = np.array([[0.25, 0, 0], [0, 0.25, 0], [-0.25, 0, 0], [0, -0.25, 0]], float)
finite = dict(allow_nan=False, allow_infinity=False)


def test_goal_feature_of_the_paper():
    goal = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(goal.q_star_A, [0.0, 0.0, 3.8806], atol=5e-5)


def test_goal_from_q_star_recovers_the_paper_goal_height():
    goal = goal_from_q_star(np.array([0.0, 0.0, 3.8806]), POINTS)
    np.testing.assert_allclose(goal.position_ned, [0, 0, -1.0], atol=1e-3)
    np.testing.assert_allclose(goal.Q0, goal_feature(POINTS, goal.position_ned).Q0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-4, 4, **finite), st.floats(-4, 4, **finite), st.floats(-12, -0.3, **finite),
    st.tuples(*[st.floats(-1, 1, **finite)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2),
)
def test_Q_is_positive_definite_and_symmetric_for_noncollinear_targets(x, y, z, quat):
    R = Rotation.from_quat(quat).as_matrix()
    f = features_at(POINTS, np.array([x, y, z]), R)
    np.testing.assert_allclose(f.Q, f.Q.T, atol=1e-12)
    assert np.linalg.eigvalsh(f.Q)[0] > 0


def test_Q_is_rank_deficient_for_collinear_targets_seen_along_their_line():
    """The paper: for collinear points Q > 0 except along the line containing them. Seen
    from a point on that line (off the floor here, so the normal can be chosen freely) all
    rays coincide and Q loses rank."""
    line = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]], float)
    rays = true_rays_body(line, np.zeros(3), np.eye(3))
    eta = np.array([0.6, 0.0, 0.8])
    cos = rays @ eta
    Q = sum(c * (np.eye(3) - np.outer(p, p)) for c, p in zip(cos, rays, strict=True))
    assert np.linalg.matrix_rank(Q, tol=1e-9) == 2


def test_collinear_floor_targets_are_a_typed_error():
    line = np.array([[-0.5, 0, 0], [0, 0, 0], [0.5, 0, 0]], float)
    rays = true_rays_body(line, np.array([0.3, 0.2, -2.0]), np.eye(3))
    with pytest.raises(DegenerateTargets, match="collinear"):
        rays_to_features(rays, E3)


def test_fewer_than_three_targets_is_a_typed_error():
    with pytest.raises(DegenerateTargets, match="at least 3"):
        rays_to_features(true_rays_body(POINTS[:2], np.array([0, 0, -1.0]), np.eye(3)), E3)


def test_target_above_horizon_is_a_typed_error():
    rays = np.array([[0, 0, 1.0], [0.1, 0, 0.99], [1.0, 0.0, -0.01]])
    with pytest.raises(TargetAboveHorizon, match="horizon"):
        rays_to_features(rays, E3)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_rays_are_a_typed_error(bad):
    rays = true_rays_body(POINTS, np.array([0, 0, -1.0]), np.eye(3))
    rays[1, 0] = bad
    with pytest.raises(NonFiniteInput):
        rays_to_features(rays, E3)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-2, 2, **finite), st.floats(-2, 2, **finite), st.floats(-6, -0.5, **finite),
    st.tuples(*[st.floats(-1, 1, **finite)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2),
)
def test_delta_rotates_with_the_body_and_vanishes_only_at_the_goal(x, y, z, quat):
    """delta = q - R^T q*_A is the inertial error seen in the body frame: R delta is the same
    for every attitude at a position, and it is zero at the goal whatever the attitude."""
    goal = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
    R = Rotation.from_quat(quat).as_matrix()
    xi = np.array([x, y, z])
    d_rot = image_error(features_at(POINTS, xi, R).q, goal.q_star_A, R)
    d_level = image_error(features_at(POINTS, xi, np.eye(3)).q, goal.q_star_A, np.eye(3))
    np.testing.assert_allclose(R @ d_rot, d_level, atol=1e-9)
    at_goal = image_error(features_at(POINTS, goal.position_ned, R).q, goal.q_star_A, R)
    np.testing.assert_allclose(at_goal, 0.0, atol=1e-12)


def test_goal_from_measured_disc_centroids_differs_from_point_targets_by_millimetres():
    from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate
    from companion.core.camera_model import CameraModel
    from companion.core.disc_projection import measured_rays_body
    from companion.core.features import goal_from_rays

    cam = CameraModel.from_config(validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"]))
    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    goal_pos = np.array([0.0, 0.0, -1.0])
    measured = goal_from_rays(measured_rays_body(cam, targets, goal_pos, np.eye(3)), goal_pos)
    point = goal_feature(targets.points_inertial(), goal_pos)
    gap = np.linalg.norm(measured.q_star_A - point.q_star_A)
    assert 0 < gap < 5e-3  # |dq/dz| ~ 0.23 per m at the goal: a few mm of height
