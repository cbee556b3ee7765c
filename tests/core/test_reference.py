"""The approach reference (companion/core/reference.py, docs/SHAPING.md): its geometry, its
time law, its exact derivatives, and the law tracking it in the ideal dynamics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import law
from companion.core.errors import CoreError, DegenerateTargets
from companion.core.features import E3, features_at, goal_feature, image_error, true_rays_body
from companion.core.quaternion import quat_from_euler, quat_to_matrix
from companion.core.reference import (
    MIN_JERK_PEAK_ACCELERATION,
    MIN_JERK_PEAK_SPEED,
    ApproachLimits,
    feature_at,
    min_jerk,
    plan_approach,
    position_from_rays,
    reference_at,
)

POINTS = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]])
GOAL = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
START = np.array([2.0, 1.5, -3.0])  # the demo's engagement point
TUNED = law.Gains(k=0.9, sigma=0.03, c=3.0, lam=0.05)


LEVEL = np.eye(3)
DEFAULT_LIMITS = ApproachLimits()


def _rays_A(position, R=LEVEL):
    return true_rays_body(POINTS, position, R) @ R.T


def _plan(position=START, limits=DEFAULT_LIMITS, t0=0.0, goal=GOAL):
    return plan_approach(POINTS, _rays_A(position), goal, t0, limits)


# ------------------------------------------------------------------------------ time law


def test_min_jerk_starts_and_ends_at_rest():
    assert min_jerk(0.0) == (0.0, 0.0, 0.0)
    assert min_jerk(1.0) == (1.0, 0.0, 0.0)
    assert min_jerk(-1.0) == (0.0, 0.0, 0.0) and min_jerk(2.0) == (1.0, 0.0, 0.0)


def test_min_jerk_derivatives_and_peaks():
    tau = np.linspace(0.01, 0.99, 99)
    h = 1e-6
    for t in tau:
        s, ds, dds = min_jerk(t)
        assert ds == pytest.approx((min_jerk(t + h)[0] - min_jerk(t - h)[0]) / (2 * h), abs=1e-6)
        assert dds == pytest.approx((min_jerk(t + h)[1] - min_jerk(t - h)[1]) / (2 * h), abs=1e-5)
    fine = np.linspace(0, 1, 100001)
    assert max(min_jerk(t)[1] for t in fine[::100]) == pytest.approx(MIN_JERK_PEAK_SPEED, rel=1e-4)
    assert max(abs(min_jerk(t)[2]) for t in fine[::100]) == pytest.approx(
        MIN_JERK_PEAK_ACCELERATION, rel=1e-3)


# ----------------------------------------------------------------------------- geometry

positions = st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-8, -0.5))
angles = st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(-math.pi, math.pi))


@settings(max_examples=200, deadline=None)
@given(positions, angles)
def test_the_rays_give_back_the_position_they_were_seen_from(position, rpy):
    """Least squares on exact rays is exact, whatever the attitude (the rays are inertial)."""
    X = np.array(position)
    R = quat_to_matrix(quat_from_euler(*rpy))
    assert np.allclose(position_from_rays(POINTS, _rays_A(X, R)), X, atol=1e-9)


def test_rays_at_the_horizon_are_refused():
    rays = _rays_A(START)
    rays[0] = [1.0, 0.0, 0.0]
    with pytest.raises(DegenerateTargets):
        position_from_rays(POINTS, rays)
    with pytest.raises(CoreError):
        position_from_rays(POINTS, rays[:3])


def test_feature_at_is_the_spherical_cameras():
    f = features_at(POINTS, START, np.eye(3))
    q, Q = feature_at(POINTS, START)
    assert np.allclose(q, f.q, atol=1e-14) and np.allclose(Q, f.Q, atol=1e-14)


# ---------------------------------------------------------------------------------- plan


def test_the_reference_starts_at_the_measured_feature_and_ends_at_q_star():
    # a goal feature with a bias the model does not have (as the measured disc centroids give)
    biased = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
    biased = type(biased)(q_star_A=biased.q_star_A + [1e-3, -2e-3, 5e-4], Q0=biased.Q0,
                          Q0_inv=biased.Q0_inv, position_ned=biased.position_ned)
    noisy = _rays_A(START) + np.array([[1e-3, 0, 0], [0, -1e-3, 0], [0, 0, 0], [2e-3, 0, 0]])
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    plan = plan_approach(POINTS, noisy, biased, 10.0, ApproachLimits())
    start = reference_at(plan, 10.0)
    assert np.allclose(start.q_A, noisy.sum(axis=0), atol=1e-12)
    assert np.allclose(start.W_A, 0.0) and np.allclose(start.q_rate_A, 0.0)
    for t in (10.0 + plan.duration_s, 10.0 + 2 * plan.duration_s):
        end = reference_at(plan, t)
        assert end.finished
        assert np.allclose(end.q_A, biased.q_star_A, atol=1e-12)
        assert np.allclose(end.W_A, 0.0) and np.allclose(end.q_rate_A, 0.0)
    assert not reference_at(plan, 10.0 + 0.5 * plan.duration_s).finished


def test_the_reference_rates_are_the_derivatives_of_the_reference():
    plan = _plan()
    h = 1e-5
    for t in np.linspace(0.05, plan.duration_s - 0.05, 23):
        r = reference_at(plan, t)
        before, after = reference_at(plan, t - h), reference_at(plan, t + h)
        assert np.allclose(r.q_rate_A, (after.q_A - before.q_A) / (2 * h), atol=1e-7)
        assert np.allclose(r.W_rate_A, (after.W_A - before.W_A) / (2 * h), atol=1e-7)


def test_the_planned_flow_is_the_straight_lines_velocity_over_its_height():
    plan = _plan()
    line = GOAL.position_ned - START
    for t in np.linspace(0.0, plan.duration_s, 11):
        r = reference_at(plan, t)
        X = START + r.progress * line
        speed = min_jerk(t / plan.duration_s)[1] / plan.duration_s
        assert np.allclose(r.W_A, speed * line / -X[2], atol=1e-12)


@pytest.mark.parametrize("limits", [ApproachLimits(), ApproachLimits(1.0, 0.5, 3.0, 0.8),
                                    ApproachLimits(5.0, 5.0, 0.3, 1.0)])
def test_the_plans_peaks_stay_margin_inside_the_limits(limits):
    plan = _plan(limits=limits)
    horizontal, vertical = plan.peak_speeds()
    assert horizontal <= limits.margin * limits.max_speed_horizontal_m_s + 1e-9
    assert vertical <= limits.margin * limits.max_speed_vertical_m_s + 1e-9
    length = np.linalg.norm(GOAL.position_ned - START)
    peak_accel = MIN_JERK_PEAK_ACCELERATION * length / plan.duration_s**2
    assert peak_accel <= limits.margin * limits.max_acceleration_m_s2 + 1e-9
    # and the tightest of the three is met exactly (the plan is no slower than it must be)
    assert max(horizontal / limits.max_speed_horizontal_m_s, vertical / limits.max_speed_vertical_m_s,
               peak_accel / limits.max_acceleration_m_s2) == pytest.approx(limits.margin)


def test_a_plan_at_the_goal_takes_the_minimum_duration():
    plan = _plan(position=GOAL.position_ned)
    assert plan.duration_s == ApproachLimits().min_duration_s


@pytest.mark.parametrize("bad", [dict(max_speed_horizontal_m_s=0.0), dict(margin=1.5),
                                 dict(max_acceleration_m_s2=math.nan), dict(min_duration_s=-1.0)])
def test_bad_limits_are_refused_by_name(bad):
    with pytest.raises(CoreError, match=next(iter(bad)).split("_")[0]):
        ApproachLimits(**bad)


# ------------------------------------------------------------------- in the ideal dynamics


def _fly(shaped: bool, dhat_over_d: float = 1.0, seconds: float = 15.0, h: float = 0.002):
    """The paper's translational dynamics (body level, m = 1 kg, F the net force) under the
    modified law: the positions flown (explicit Euler, small h)."""
    xi, V = START.copy(), np.zeros(3)
    adaptive = law.AdaptiveState(dhat_over_d * -START[2], 1.0)
    plan = _plan() if shaped else None
    path = []
    for i in range(int(seconds / h)):
        f = features_at(POINTS, xi, np.eye(3))
        W = V / -xi[2]
        rates = None
        delta = image_error(f.q, GOAL.q_star_A, np.eye(3))
        if plan is not None:
            r = reference_at(plan, i * h)
            if not r.finished:
                delta = f.q - r.q_A
                rates = law.ReferenceRates(r.q_rate_A, r.W_A, r.W_rate_A)
        terms = law.compute_law(TUNED, delta, W, f.Q, E3, np.zeros(3), GOAL.Q0_inv, rates)
        F = law.force(adaptive, terms, 1.0)
        adaptive = law.integrate_adaptation(adaptive, TUNED, W, E3, terms, h)
        V = V + h * F
        xi = xi + h * V
        path.append(xi.copy())
    return np.array(path)


def _distance_from_the_line(path):
    line = GOAL.position_ned - START
    return np.linalg.norm(np.cross(path - START, line), axis=1) / np.linalg.norm(line)


def test_with_the_true_depth_the_law_flies_the_planned_straight_line():
    """Started on the plan (at rest, rhohat dhat = d), the tracking error's dynamics have no
    input (docs/SHAPING.md 3): the vehicle stays on the line up to the integrator's error."""
    path = _fly(shaped=True)
    assert _distance_from_the_line(path).max() < 2e-3  # Euler at h = 2 ms over a 3.2 m line
    assert (-path[:, 2]).max() <= -START[2] + 1e-3  # never above the engagement height
    assert np.allclose(path[-1], GOAL.position_ned, atol=1e-4)


def test_the_unshaped_law_climbs_and_the_shaped_one_does_not():
    unshaped, shaped = _fly(shaped=False), _fly(shaped=True, dhat_over_d=0.66)
    assert (-unshaped[:, 2]).max() - (-START[2]) > 1.0  # the paper's climb
    assert (-shaped[:, 2]).max() - (-START[2]) < 0.05
    assert _distance_from_the_line(shaped).max() < 0.1  # a loop gain of 0.66 lags the plan
    assert np.allclose(shaped[-1], GOAL.position_ned, atol=1e-3)


def test_after_the_plan_the_law_is_the_papers():
    plan = _plan()
    r = reference_at(plan, plan.duration_s + 0.1)
    assert r.finished
    f = features_at(POINTS, START, np.eye(3))
    delta = image_error(f.q, GOAL.q_star_A, np.eye(3))
    W = np.array([0.1, -0.2, 0.05])
    paper = law.compute_law(TUNED, delta, W, f.Q, E3, np.array([0.1, 0, 0.2]), GOAL.Q0_inv)
    zero = law.ReferenceRates(np.zeros(3), np.zeros(3), np.zeros(3))
    tracked = law.compute_law(TUNED, delta, W, f.Q, E3, np.array([0.1, 0, 0.2]), GOAL.Q0_inv, zero)
    assert np.array_equal(paper.U, tracked.U) and np.array_equal(paper.eps, tracked.eps)


def test_a_pattern_near_the_edge_of_the_image_gets_a_gentler_plan():
    """Accelerating towards the pattern tilts the camera away from it: the plan's peak tilt
    stays within the field fraction of the room between the outermost ray and the field."""
    from companion.core.reference import GRAVITY, visible_acceleration

    far = np.array([3.2, 0.0, -3.0])  # the outermost target ~48 degrees off the axis
    rays = _rays_A(far)
    outermost = math.degrees(np.arccos((rays @ E3).min()))
    field = math.radians(outermost + 5.0)  # 5 degrees of room
    limits = ApproachLimits(field_half_angle_rad=field)
    a = visible_acceleration(rays, np.eye(3), limits)
    assert math.degrees(math.atan(a / GRAVITY)) == pytest.approx(0.6 * 5.0, rel=1e-9)
    gentle, free = _plan(position=far, limits=limits), _plan(position=far)
    assert gentle.duration_s > free.duration_s
    # only the horizontal acceleration tilts the vehicle: the plan's horizontal peak is it
    horizontal = np.linalg.norm((GOAL.position_ned - far)[:2])
    assert MIN_JERK_PEAK_ACCELERATION * horizontal / gentle.duration_s**2 == pytest.approx(a)
    # with the pattern already at the field's edge the plan still exists, at a 1 degree tilt
    edge = visible_acceleration(rays, np.eye(3), ApproachLimits(
        field_half_angle_rad=math.radians(outermost - 1.0)))
    assert edge == pytest.approx(GRAVITY * math.tan(math.radians(1.0)))
    with pytest.raises(CoreError, match="half-angle"):
        ApproachLimits(field_half_angle_rad=4.0)


def _rectangle_border(half_short_deg: float, half_long_deg: float, n: int = 144):
    """A border like a rectangular image's seen from its centre: the long side along the
    camera's x (body y, as the default mount), the short along its y, corners wider."""
    from companion.core.reference import FieldBorder

    phi = np.linspace(-math.pi, math.pi, n, endpoint=False)
    a, b = math.tan(math.radians(half_long_deg)), math.tan(math.radians(half_short_deg))
    # a pinhole-like rectangle: tan(theta) to the edge of a |x| <= a, |y| <= b box
    t = np.minimum(np.where(np.cos(phi) != 0, a / np.abs(np.cos(phi) + 1e-300), np.inf),
                   np.where(np.sin(phi) != 0, b / np.abs(np.sin(phi) + 1e-300), np.inf))
    return FieldBorder((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), tuple(phi), tuple(np.arctan(t)))


def test_the_border_gives_each_ray_the_room_in_its_own_direction():
    border = _rectangle_border(50.0, 70.0)
    along_long = np.array([[0.0, math.sin(math.radians(60)), math.cos(math.radians(60))]])
    along_short = np.array([[math.sin(math.radians(45)), 0.0, math.cos(math.radians(45))]])
    assert math.degrees(border.room_rad(along_long)) == pytest.approx(10.0, abs=0.05)
    assert math.degrees(border.room_rad(along_short)) == pytest.approx(5.0, abs=0.05)
    # the smallest room decides
    both = np.vstack([along_long, along_short])
    assert border.room_rad(both) == pytest.approx(border.room_rad(along_short))


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-3.5, 3.5), y=st.floats(-3.5, 3.5), h=st.floats(2.0, 4.0))
def test_a_border_wider_than_the_inscribed_cone_never_slows_the_plan(x, y, h):
    from companion.core.reference import visible_acceleration

    rays = _rays_A(np.array([x, y, -h]))
    cone = ApproachLimits(field_half_angle_rad=math.radians(50.0))
    wide = ApproachLimits(field_half_angle_rad=math.radians(50.0),
                          field_border=_rectangle_border(50.0, 70.0))
    assert visible_acceleration(rays, LEVEL, wide) >= visible_acceleration(rays, LEVEL, cone) - 1e-12


def test_a_bad_border_is_refused():
    from companion.core.reference import FieldBorder

    with pytest.raises(CoreError, match="field border"):
        FieldBorder((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.5, 2.0), (0.5,) * 4)
    with pytest.raises(CoreError, match="field border"):
        FieldBorder((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 2.0, 3.0), (0.5, 0.5, 4.0, 0.5))
