"""Integral action (companion/core/integral_action.py, docs/SHAPING.md 5): a constant force
the law does not model leaves no steady offset, within a stable, bounded correction."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core import integral_action as ia
from companion.core import law
from companion.core.errors import CoreError
from companion.core.features import E3, features_at, goal_feature, image_error

POINTS = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]])
GOAL = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
TUNED = law.Gains(k=0.9, sigma=0.03, c=3.0, lam=0.0)
BIAS = np.array([0.5, -0.3, 0.4])  # m/s^2: 2 m/s of wind through 0.25/s of rotor drag, and more


def _hover_offset(params: ia.IntegralParams | None, seconds: float = 40.0, h: float = 0.004):
    """The ideal translational dynamics at the goal, level, with a constant unmodelled
    acceleration BIAS; the final position minus the goal."""
    xi, V, z = GOAL.position_ned.copy(), np.zeros(3), np.zeros(3)
    adaptive = law.AdaptiveState(1.0, 1.0)
    R = np.eye(3)
    for _ in range(int(seconds / h)):
        f = features_at(POINTS, xi, R)
        W = V / -xi[2]
        delta = image_error(f.q, GOAL.q_star_A, R)
        u_i = None if params is None else ia.correction(params, z, R, GOAL.Q0_inv)
        terms = law.compute_law(TUNED, delta, W, f.Q, E3, np.zeros(3), GOAL.Q0_inv, None, u_i)
        V = V + h * (law.force(adaptive, terms, 1.0) + BIAS)
        xi = xi + h * V
        if params is not None:
            z = ia.integrate(params, z, delta, R, GOAL.Q0_inv, h)
    return xi - GOAL.position_ned


def test_without_integral_a_constant_force_leaves_an_offset_and_with_it_none():
    assert np.linalg.norm(_hover_offset(None)) > 0.05  # centimetres per 0.1 m/s^2
    assert np.linalg.norm(_hover_offset(ia.IntegralParams(gain=2.0, limit=3.0))) < 1e-3


def test_the_correction_is_bounded_so_a_larger_force_is_only_partly_rejected():
    bounded = _hover_offset(ia.IntegralParams(gain=2.0, limit=0.2))
    free = _hover_offset(None)
    assert 1e-3 < np.linalg.norm(bounded) < np.linalg.norm(free)


def test_the_bound_holds_after_every_step():
    params = ia.IntegralParams(gain=2.0, limit=0.5)
    z = np.zeros(3)
    for _ in range(100):
        z = ia.integrate(params, z, np.array([0.3, -0.1, 0.05]), np.eye(3), GOAL.Q0_inv, 0.1)
        assert np.linalg.norm(ia.correction(params, z, np.eye(3), GOAL.Q0_inv)) <= 0.5 + 1e-12


@pytest.mark.parametrize("bad", [dict(gain=0.0, limit=1.0), dict(gain=1.0, limit=float("inf"))])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(CoreError, match="integral"):
        ia.IntegralParams(**bad)
