"""One control step against the same arithmetic written the plain numpy way (`ibvs bench`).

The step is what the service computes per frame: unit rays -> q, Q (eq. 9, 11) -> W from the
previous frame in the inertial form -> delta (eq. 12) -> the modified law's U, eps ->
F = rhohat m dhat U -> dhat, rhohat advanced (companion/core/{features,flow,law}.py).
`textbook_step` is the same arithmetic as a textbook writes it with numpy: a sum of
cos(alpha_i) (I - p_i p_i^T) over the rays, np.linalg.solve, np.cross, the commutator as two
matrix products. Both run interleaved in one process on the same inputs, and the figures
include the largest difference between their outputs (they agree to rounding).
Timing only: never pass/fail.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from companion.core.features import E3, goal_feature, image_error, rays_to_features, true_rays_body
from companion.core.flow import flow_inertial
from companion.core.law import AdaptiveState, Gains, compute_law, force, integrate_adaptation

FRAME_DT_S = 0.04  # 25 Hz camera
STEP_DT_S = 0.02  # 50 Hz setpoints
MASS_KG = 1.0


def ring_layout(n: int, radius: float = 0.25) -> np.ndarray:
    """n targets on a circle on the floor (NED, z = 0)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)])


def scene(n_targets: int) -> dict[str, Any]:
    """A hovering view of a ring of targets, two frames 1 cm apart, a small body rate."""
    pts = ring_layout(n_targets)
    R = np.eye(3)
    return {
        "goal": goal_feature(pts, np.array([0.0, 0.0, -1.0])),
        "gains": Gains(k=0.4, sigma=0.05, c=2.0, lam=0.05, law="modified"),
        "R_prev": R, "R": R,
        "rays_prev": true_rays_body(pts, np.array([2.0, 1.5, -3.0]), R),
        "rays": true_rays_body(pts, np.array([1.99, 1.49, -3.0]), R),
        "omega": np.array([0.01, -0.02, 0.0]),
        "state": AdaptiveState(2.0, 1.0),
    }


def previous_features(s: dict[str, Any]) -> Any:
    """The previous frame's features (computed once: the step differences against them)."""
    return rays_to_features(s["rays_prev"], s["R_prev"].T @ E3)


def companion_step(s: dict[str, Any], prev: Any) -> tuple[np.ndarray, float, float]:
    """The step with the companion's own core: (F, dhat, rhohat) after it."""
    R = s["R"]
    eta = R.T @ E3
    f = rays_to_features(s["rays"], eta)
    flow = flow_inertial(prev.q, s["R_prev"], prev.Q, f.q, R, f.Q, FRAME_DT_S)
    delta = image_error(f.q, s["goal"].q_star_A, R)
    terms = compute_law(s["gains"], delta, flow.W_body, f.Q, eta, s["omega"], s["goal"].Q0_inv)
    F = force(s["state"], terms, MASS_KG)
    new = integrate_adaptation(s["state"], s["gains"], flow.W_body, eta, terms, STEP_DT_S)
    return F, new.dhat, new.rhohat


def _textbook_features(rays: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    cos_alpha = p @ (eta / np.linalg.norm(eta))
    q = np.sum(p, axis=0)
    Q = np.zeros((3, 3))
    for p_i, c_i in zip(p, cos_alpha, strict=True):
        Q += c_i * (np.eye(3) - np.outer(p_i, p_i))
    return q, Q


def textbook_step(s: dict[str, Any], prev_rays_eta: tuple[np.ndarray, np.ndarray]
                  ) -> tuple[np.ndarray, float, float]:
    """The same step as plain numpy: (F, dhat, rhohat) after it."""
    g, goal, state = s["gains"], s["goal"], s["state"]
    R_prev, R, omega = s["R_prev"], s["R"], s["omega"]
    eta = R.T @ E3
    q, Q = _textbook_features(s["rays"], eta)
    q_prev, Q_prev = _textbook_features(*prev_rays_eta)
    # W_A = -(Q_A mid)^-1 dq_A/dt, Q_A = R Q R^T at each frame's attitude (eq. 14, inertial)
    Q_mid = 0.5 * (R_prev @ Q_prev @ R_prev.T + R @ Q @ R.T)
    W_A = -np.linalg.solve(Q_mid, (R @ q - R_prev @ q_prev) / FRAME_DT_S)
    W = R.T @ W_A
    delta = q - R.T @ goal.q_star_A
    Q0i = goal.Q0_inv
    eps = W - g.k * Q0i @ delta
    om_x = np.cross(np.eye(3), omega)  # rows e_i x omega: the matrix omega_x
    commutator = Q0i @ om_x - om_x @ Q0i
    U = (g.sigma * Q @ delta - W * np.dot(W, eta) - g.k * Q0i @ Q @ W - g.c * eps
         - g.k * commutator @ delta)
    F = state.rhohat * MASS_KG * state.dhat * U
    dhat = state.dhat * np.exp(-np.dot(eta, W) * STEP_DT_S)
    rhohat = state.rhohat - g.lam * np.dot(U, eps) * STEP_DT_S
    return F, float(dhat), float(rhohat)


def bench_control_vs_numpy(n_targets: int = 4, repeats: int = 4000) -> dict[str, Any]:
    """Median microseconds of the companion's step and of the textbook one, timed
    interleaved, their ratio (target <= 0.5), and the largest relative difference of F,
    dhat and rhohat between them."""
    s = scene(n_targets)
    prev = previous_features(s)
    prev_rays_eta = (s["rays_prev"], s["R_prev"].T @ E3)
    ours_out, ref_out = companion_step(s, prev), textbook_step(s, prev_rays_eta)
    ours, ref = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        companion_step(s, prev)
        t1 = time.perf_counter()
        textbook_step(s, prev_rays_eta)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        ref.append(t2 - t1)
    ours_us, ref_us = float(np.median(ours)) * 1e6, float(np.median(ref)) * 1e6
    scale = float(np.linalg.norm(ref_out[0]))
    diff = max(float(np.linalg.norm(ours_out[0] - ref_out[0])) / scale,
               abs(ours_out[1] - ref_out[1]) / abs(ref_out[1]),
               abs(ours_out[2] - ref_out[2]) / abs(ref_out[2]))
    return {"companion_median_us": round(ours_us, 2), "numpy_median_us": round(ref_us, 2),
            "ratio": round(ours_us / ref_us, 3) if ref_us > 0 else math.nan,
            "max_relative_difference": diff, "targets": n_targets}


if __name__ == "__main__":  # pragma: no cover - a manual run
    print(bench_control_vs_numpy())
