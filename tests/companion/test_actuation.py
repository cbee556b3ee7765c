"""Actuation: F (body, gravity included) -> attitude quaternion + normalized thrust."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.core.actuation import (
    GRAVITY,
    ActuationLimits,
    attitude_to_force,
    force_to_attitude,
    level_command,
    newtons_to_thrust,
    quaternion_to_rotation,
    rate_limit,
    rotation_to_quaternion,
    thrust_to_newtons,
    yaw_of,
)

MASS = 1.0
HOVER = 0.5
LIMITS = ActuationLimits(max_tilt_rad=math.radians(25.0), min_thrust=0.05, max_thrust=0.9)

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
forces = st.tuples(finite, finite, finite).map(np.array)
angles = st.floats(-math.pi, math.pi, allow_nan=False)
small_angles = st.floats(-0.6, 0.6, allow_nan=False)


def attitude(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def test_hover_force_is_level_at_hover_thrust():
    cmd = force_to_attitude(np.zeros(3), np.eye(3), 0.3, MASS, HOVER, LIMITS)
    assert cmd.thrust == pytest.approx(HOVER)
    assert cmd.tilt_rad == pytest.approx(0.0, abs=1e-12)
    assert yaw_of(quaternion_to_rotation(cmd.q_wxyz)) == pytest.approx(0.3)
    assert not cmd.saturated


def test_forward_force_pitches_nose_down():
    # F along body +x (north at yaw 0) needs the thrust tilted forward: negative pitch (FRD).
    cmd = force_to_attitude(np.array([1.0, 0.0, 0.0]), np.eye(3), 0.0, MASS, HOVER, LIMITS)
    pitch = Rotation.from_matrix(quaternion_to_rotation(cmd.q_wxyz)).as_euler("ZYX")[1]
    assert pitch == pytest.approx(-math.atan2(1.0, MASS * GRAVITY))
    assert cmd.thrust == pytest.approx(math.hypot(1.0, MASS * GRAVITY) / (MASS * GRAVITY) * HOVER)


def test_thrust_model_round_trip_with_curve():
    for f in (0.0, 0.3, 1.0):
        for u in (0.1, 0.5, 0.8):
            n = thrust_to_newtons(u, MASS, 0.4, f)
            assert newtons_to_thrust(n, MASS, 0.4, f) == pytest.approx(u)
        assert thrust_to_newtons(0.4, MASS, 0.4, f) == pytest.approx(MASS * GRAVITY)


def test_downward_demand_beyond_gravity_stays_upright_at_min_thrust():
    F = np.array([0.0, 0.0, 100.0])  # wants to accelerate down at ~100 m/s^2
    cmd = force_to_attitude(F, np.eye(3), 0.0, MASS, HOVER, LIMITS)
    assert cmd.saturated
    assert cmd.tilt_rad == pytest.approx(0.0, abs=1e-9)
    assert cmd.thrust == pytest.approx(LIMITS.min_thrust)


def test_non_finite_force_is_rejected():
    from companion.core.errors import NonFiniteInput

    with pytest.raises(NonFiniteInput):
        force_to_attitude(np.array([np.nan, 0, 0]), np.eye(3), 0.0, MASS, HOVER, LIMITS)


def test_level_command():
    cmd = level_command(1.0, 0.0)
    assert cmd.thrust == 0.0
    R = quaternion_to_rotation(cmd.q_wxyz)
    assert R[:, 2] == pytest.approx([0, 0, 1])
    assert yaw_of(R) == pytest.approx(1.0)


@settings(max_examples=300, deadline=None)
@given(forces, small_angles, small_angles, angles, angles)
def test_never_upside_down_and_within_limits(F, roll, pitch, yaw, cmd_yaw):
    R = attitude(roll, pitch, yaw)
    cmd = force_to_attitude(F, R, cmd_yaw, MASS, HOVER, LIMITS)
    R_d = quaternion_to_rotation(cmd.q_wxyz)
    assert R_d[2, 2] > 0.0  # body z has a downward component: thrust points up
    assert cmd.tilt_rad <= LIMITS.max_tilt_rad + 1e-9
    assert LIMITS.min_thrust - 1e-12 <= cmd.thrust <= LIMITS.max_thrust + 1e-12
    assert abs(np.linalg.norm(cmd.q_wxyz) - 1.0) < 1e-12
    # Yaw is preserved exactly (ZYX heading), wrapped to (-pi, pi].
    err = (yaw_of(R_d) - cmd_yaw + math.pi) % (2 * math.pi) - math.pi
    assert abs(err) < 1e-9


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-3, 3)).map(np.array),
    small_angles,
    small_angles,
    angles,
    angles,
)
def test_unsaturated_force_is_reproduced_exactly(F, roll, pitch, yaw, cmd_yaw):
    R = attitude(roll, pitch, yaw)
    cmd = force_to_attitude(F, R, cmd_yaw, MASS, HOVER, LIMITS)
    if cmd.saturated:
        return
    F_back = attitude_to_force(cmd.q_wxyz, cmd.thrust, R, MASS, HOVER)
    np.testing.assert_allclose(F_back, F, atol=1e-9)


def test_small_forces_are_never_saturated():
    # 2 N horizontal with 1 kg needs ~11.5 deg: well inside 25 deg and the thrust range.
    cmd = force_to_attitude(np.array([2.0, -1.0, 1.0]), np.eye(3), 0.0, MASS, HOVER, LIMITS)
    assert not cmd.saturated


@settings(max_examples=200, deadline=None)
@given(forces, angles)
def test_saturation_keeps_vertical_priority(F, yaw):
    cmd = force_to_attitude(F, np.eye(3), yaw, MASS, HOVER, LIMITS)
    wanted_up = MASS * GRAVITY - F[2]
    t_min = thrust_to_newtons(LIMITS.min_thrust, MASS, HOVER)
    t_max = thrust_to_newtons(LIMITS.max_thrust, MASS, HOVER)
    up = -cmd.thrust_ned[2]
    assert up == pytest.approx(min(max(wanted_up, t_min), t_max), rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(forces, forces, angles, st.floats(0.001, 0.1))
def test_rate_limit_bounds_change_and_stays_upright(F1, F2, yaw, dt):
    a = force_to_attitude(F1, np.eye(3), yaw, MASS, HOVER, LIMITS)
    b = force_to_attitude(F2, np.eye(3), yaw, MASS, HOVER, LIMITS)
    out = rate_limit(a, b, dt, MASS, HOVER, LIMITS)
    z_a = quaternion_to_rotation(a.q_wxyz)[:, 2]
    z_out = quaternion_to_rotation(out.q_wxyz)[:, 2]
    angle = math.acos(float(np.clip(z_a @ z_out, -1, 1)))
    assert angle <= LIMITS.max_tilt_rate_rad_s * dt + 1e-9
    assert abs(out.thrust - a.thrust) <= LIMITS.max_thrust_rate_per_s * dt + 1e-12
    assert z_out[2] > 0
    assert out.tilt_rad <= LIMITS.max_tilt_rad + 1e-9


def test_rate_limit_converges_to_target():
    a = level_command(0.0, HOVER)
    b = force_to_attitude(np.array([3.0, 0, -2.0]), np.eye(3), 0.0, MASS, HOVER, LIMITS)
    cmd = a
    for _ in range(200):
        cmd = rate_limit(cmd, b, 0.02, MASS, HOVER, LIMITS)
    np.testing.assert_allclose(cmd.q_wxyz, b.q_wxyz, atol=1e-12)
    assert cmd.thrust == pytest.approx(b.thrust)
    assert not cmd.rate_limited


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = Rotation.random(random_state=rng).as_matrix()
        np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(R)), R, atol=1e-12)
