"""An independent integrator of the true rigid-body translation (paper eqs. 1-3) in closed loop.

It shares no code with the law beyond calling it for F: the features are computed from the
geometry, W from the true velocity, and the state is advanced by classical RK4.
"""

from __future__ import annotations

import numpy as np

from companion.core.features import E3, features_at, image_error
from companion.core.law import AdaptiveState, Gains, compute_law, force, lyapunov


def measure(points, goal, gains, xi, V, R, omega):
    f = features_at(points, xi, R)
    d = -xi[2]
    W = V / d
    eta = R.T @ E3
    delta = image_error(f.q, goal.q_star_A, R)
    terms = compute_law(gains, delta, W, f.Q, eta, omega, goal.Q0_inv)
    return f, terms, eta, d


def derivative(points, goal, gains: Gains, mass, omega, y):
    xi, V, R, dhat, rhohat = y[0:3], y[3:6], y[6:15].reshape(3, 3), y[15], y[16]
    f, terms, eta, d = measure(points, goal, gains, xi, V, R, omega)
    F = force(AdaptiveState(dhat, rhohat), terms, mass)
    om_x = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    xi_dot = R @ V  # eq. 1
    V_dot = -np.cross(omega, V) + F / mass  # eq. 2
    R_dot = R @ om_x  # eq. 3
    W = V / d
    dhat_dot = -dhat * float(eta @ W)  # eq. 20
    rhohat_dot = -gains.lam * float(terms.U @ terms.eps)  # eq. 23
    return np.concatenate([xi_dot, V_dot, R_dot.ravel(), [dhat_dot, rhohat_dot]])


def rk4(points, goal, gains, mass, omega, y, h, steps):
    for _ in range(steps):
        k1 = derivative(points, goal, gains, mass, omega, y)
        k2 = derivative(points, goal, gains, mass, omega, y + 0.5 * h * k1)
        k3 = derivative(points, goal, gains, mass, omega, y + 0.5 * h * k2)
        k4 = derivative(points, goal, gains, mass, omega, y + h * k3)
        y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def lyapunov_of(points, goal, gains, omega, y, a):
    xi, V, R, rhohat = y[0:3], y[3:6], y[6:15].reshape(3, 3), y[16]
    _, terms, _, _ = measure(points, goal, gains, xi, V, R, omega)
    return lyapunov(gains, terms, rhohat, a)


def pack(xi, V, R, dhat, rhohat):
    return np.concatenate([xi, V, np.asarray(R).ravel(), [dhat, rhohat]])
