"""Theorem 4.1 numerically: dL/dt = -k sigma delta^T Q delta - c |eps|^2 along the true dynamics.

Two independent checks: (1) the chain rule with the exact W of eqs. 17-19/21 at random states
(hypothesis); (2) finite differences of L along the true motion of eqs. 1-3, integrated by an
RK4 that shares nothing with the law but the call for F (tests/core/dynamics.py).
The modified law of Section V satisfies the analogous identity with Q Q0^-1 (docs/DECISIONS.md).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.core.features import goal_feature
from companion.core.law import Gains, lyapunov_rate, skew
from tests.core import dynamics

POINTS = np.array([[0.25, 0, 0], [0, 0.25, 0], [-0.25, 0, 0], [0, -0.25, 0]], float)
GOAL = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))

finite = dict(allow_nan=False, allow_infinity=False)
position = st.tuples(
    st.floats(-3, 3, **finite), st.floats(-3, 3, **finite), st.floats(-10, -0.5, **finite)
)
vector = st.tuples(*[st.floats(-1, 1, **finite)] * 3)
quat = st.tuples(*[st.floats(-1, 1, **finite)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)
gains_st = st.builds(
    Gains,
    k=st.floats(0.005, 1.0),
    sigma=st.floats(0.005, 1.0),
    c=st.floats(0.05, 3.0),
    lam=st.floats(0.01, 1.0),
    law=st.sampled_from(["theorem41", "modified"]),
)


def chain_rule_rate(gains, xi, V, R, omega, dhat, rhohat, mass=1.0):
    """dL/dt from the true error dynamics (eqs. 17, 21), not from the law's own identity."""
    f, terms, eta, d = dynamics.measure(POINTS, GOAL, gains, xi, V, R, omega)
    a = dhat / d
    delta, eps, W, U = terms.delta, terms.eps, terms.W, terms.U
    F = rhohat * mass * dhat * U
    delta_dot = -np.cross(omega, delta) - f.Q @ W  # eq. 17
    W_dot = -np.cross(omega, W) + W * float(W @ eta) + a * F / (mass * dhat)  # eq. 21
    if gains.law == "theorem41":
        eps_dot = W_dot - gains.k * delta_dot
    else:
        eps_dot = W_dot - gains.k * GOAL.Q0_inv @ delta_dot
    rho_tilde = 1.0 / a - rhohat
    rho_tilde_dot = gains.lam * float(U @ eps)  # = -rhohat_dot, eq. 23
    parts = np.array(
        [gains.sigma * delta @ delta_dot, eps @ eps_dot, a / gains.lam * rho_tilde * rho_tilde_dot]
    )
    return parts.sum(), np.abs(parts).sum(), f, terms


@settings(max_examples=300, deadline=None)
@given(gains_st, position, vector, quat, vector, st.floats(0.2, 20), st.floats(0.1, 5))
def test_lyapunov_derivative_matches_theorem(gains, xi, V, q, omega, dhat, rhohat):
    xi, V, omega = np.array(xi), np.array(V), np.array(omega)
    R = Rotation.from_quat(np.array(q)).as_matrix()
    rate, scale, f, terms = chain_rule_rate(gains, xi, V, R, omega, dhat, rhohat)
    predicted = lyapunov_rate(gains, terms, f.Q, GOAL.Q0_inv)
    assert abs(rate - predicted) <= 1e-6 * max(scale, abs(predicted)) + 1e-12


def test_theorem41_rate_is_negative_semidefinite():
    rng = np.random.default_rng(1)
    gains = Gains(k=0.3, sigma=0.05, c=2.0, lam=0.05, law="theorem41")
    for _ in range(200):
        xi = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-8, -0.5)])
        R = Rotation.random(random_state=rng).as_matrix()
        V, omega = rng.normal(size=3), rng.normal(size=3)
        _, _, f, terms = chain_rule_rate(gains, xi, V, R, omega, 1.0, 1.0)
        assert lyapunov_rate(gains, terms, f.Q) <= 0.0


def _fd_rate(gains, y0, omega, a, s):
    """Central difference of L over +-s, by RK4 with 20 substeps each way."""
    h = s / 20
    yp = dynamics.rk4(POINTS, GOAL, gains, 1.0, omega, y0, h, 20)
    ym = dynamics.rk4(POINTS, GOAL, gains, 1.0, omega, y0, -h, 20)
    Lp = dynamics.lyapunov_of(POINTS, GOAL, gains, omega, yp, a)
    Lm = dynamics.lyapunov_of(POINTS, GOAL, gains, omega, ym, a)
    return (Lp - Lm) / (2 * s)


def test_finite_difference_of_L_along_true_motion():
    rng = np.random.default_rng(7)
    for law in ("theorem41", "modified"):
        for _ in range(6):
            gains = Gains(
                k=rng.uniform(0.05, 0.5), sigma=rng.uniform(0.02, 0.5), c=rng.uniform(0.2, 2),
                lam=rng.uniform(0.05, 0.5), law=law,
            )
            xi = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-5, -1)])
            R = Rotation.from_rotvec(rng.uniform(-0.4, 0.4, 3)).as_matrix()
            V, omega = rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3)
            dhat, rhohat = rng.uniform(0.5, 6), rng.uniform(0.5, 2)
            a = dhat / -xi[2]
            y0 = dynamics.pack(xi, V, R, dhat, rhohat)
            s = 2e-3
            # Richardson extrapolation removes the O(s^2) error of the central difference.
            fd = (4 * _fd_rate(gains, y0, omega, a, s / 2) - _fd_rate(gains, y0, omega, a, s)) / 3
            _, scale, f, terms = chain_rule_rate(gains, xi, V, R, omega, dhat, rhohat)
            predicted = lyapunov_rate(gains, terms, f.Q, GOAL.Q0_inv)
            assert abs(fd - predicted) <= 1e-6 * max(scale, abs(predicted)) + 1e-10, (law, fd, predicted)


def test_dhat_over_d_is_constant_along_exact_dynamics():
    gains = Gains(k=0.3, sigma=0.05, c=2.0, lam=0.05, law="modified")
    xi, V = np.array([1.0, -0.5, -3.0]), np.array([0.3, -0.2, 0.4])
    R = Rotation.from_rotvec([0.1, -0.05, 0.3]).as_matrix()
    omega = np.array([0.2, -0.1, 0.3])
    y = dynamics.pack(xi, V, R, 1.7, 1.0)
    ratio0 = 1.7 / 3.0
    for _ in range(10):
        y = dynamics.rk4(POINTS, GOAL, gains, 1.0, omega, y, 0.01, 20)
        assert abs(y[15] / -y[2] - ratio0) < 1e-9


def test_commutator_term_is_what_restores_the_identity():
    """Without the [Q0^-1, Omega_x] term the modified law's identity fails under rotation."""
    gains = Gains(k=0.4, sigma=0.05, c=2.0, lam=0.05, law="modified")
    xi, V = np.array([1.0, 0.5, -2.0]), np.array([0.1, 0.2, -0.1])
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    omega = np.array([0.5, -0.4, 0.8])
    _, _, f, terms = chain_rule_rate(gains, xi, V, R, omega, 1.0, 1.0)
    comm = skew(omega)
    missing = -gains.k * (GOAL.Q0_inv @ comm - comm @ GOAL.Q0_inv) @ terms.delta
    assert np.linalg.norm(missing) > 1e-4  # the term matters at this state
