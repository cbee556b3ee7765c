"""The law's terms, the adaptation's integration and its typed errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.errors import CoreError, InvalidDepth, NonFiniteInput
from companion.core.features import E3, features_at, goal_feature, image_error
from companion.core.law import (
    AdaptiveState,
    Gains,
    compute_law,
    force,
    integrate_adaptation,
    lyapunov,
    lyapunov_measurable,
)

POINTS = np.array([[0.25, 0, 0], [0, 0.25, 0], [-0.25, 0, 0], [0, -0.25, 0]], float)
GOAL = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
PAPER = Gains(k=0.005, sigma=0.005, c=0.1, lam=0.5, law="modified")


def terms_at(xi, W=None, gains=PAPER):
    W = np.zeros(3) if W is None else W
    f = features_at(POINTS, xi, np.eye(3))
    return compute_law(gains, image_error(f.q, GOAL.q_star_A, np.eye(3)), W, f.Q, E3, np.zeros(3), GOAL.Q0_inv)


def test_at_the_goal_at_rest_the_law_commands_nothing():
    t = terms_at(GOAL.position_ned)
    np.testing.assert_allclose(t.U, 0.0, atol=1e-12)
    np.testing.assert_allclose(t.eps, 0.0, atol=1e-12)


def test_force_points_towards_the_goal():
    """From (2, 1.5, -3) at rest the lateral force points back over the pattern."""
    t = terms_at(np.array([2.0, 1.5, -3.0]))
    F = force(AdaptiveState(2.0, 1.0), t, 1.0)
    assert F[0] < 0 and F[1] < 0


def test_dhat_integration_is_exact_exponential_and_stays_positive():
    s = AdaptiveState(dhat=2.0, rhohat=1.0)
    W = np.array([0.0, 0.0, 5.0])  # fast descent in W units
    t = terms_at(np.array([0.0, 0.0, -2.0]), W)
    out = integrate_adaptation(s, PAPER, W, E3, t, 1.0)
    assert out.dhat == pytest.approx(2.0 * math.exp(-5.0))
    assert out.dhat > 0


def test_rhohat_rate_and_freeze():
    W = np.array([0.1, 0.0, 0.0])
    t = terms_at(np.array([1.0, 0.0, -2.0]), W)
    s = AdaptiveState(dhat=2.0, rhohat=1.0)
    moved = integrate_adaptation(s, PAPER, W, E3, t, 0.1)
    assert moved.rhohat == pytest.approx(1.0 - 0.5 * float(t.U @ t.eps) * 0.1)
    frozen = integrate_adaptation(s, PAPER, W, E3, t, 0.1, freeze_rhohat=True)
    assert frozen.rhohat == 1.0
    bounded = integrate_adaptation(s, PAPER, W, E3, t, 1e6, rhohat_bounds=(0.5, 2.0))
    assert 0.5 <= bounded.rhohat <= 2.0


def test_lyapunov_parts():
    t = terms_at(np.array([1.0, 0.0, -2.0]), np.array([0.05, 0, 0]))
    m = lyapunov_measurable(PAPER, t)
    assert m == pytest.approx(0.5 * PAPER.sigma * t.delta @ t.delta + 0.5 * t.eps @ t.eps)
    a = 2.0 / 3.0
    assert lyapunov(PAPER, t, 1.0, a) == pytest.approx(m + a / (2 * 0.5) * (1.5 - 1.0) ** 2)


def test_non_positive_depth_estimate_is_a_typed_error():
    with pytest.raises(InvalidDepth):
        AdaptiveState(dhat=0.0, rhohat=1.0)
    with pytest.raises(NonFiniteInput):
        AdaptiveState(dhat=float("nan"), rhohat=1.0)


def test_non_finite_law_input_is_a_typed_error():
    f = features_at(POINTS, np.array([1.0, 0.0, -2.0]), np.eye(3))
    with pytest.raises(NonFiniteInput):
        compute_law(PAPER, np.array([np.nan, 0, 0]), np.zeros(3), f.Q, E3, None, GOAL.Q0_inv)


def test_bad_gains_are_rejected():
    with pytest.raises(CoreError, match="gain k"):
        Gains(k=-1, sigma=1, c=1, lam=1)
    with pytest.raises(CoreError, match="law"):
        Gains(k=1, sigma=1, c=1, lam=1, law="pid")
