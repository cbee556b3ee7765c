"""Image features of the paper's Section III: q (eq. 9), Q (eq. 11), delta (eq. 12).

All vectors are in the body frame unless a name says otherwise (`_A` / `_ned` for the
inertial frame). `eta_body` is the floor normal in the body frame, R^T e3 (docs/CONVENTIONS.md §1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.errors import (
    DegenerateTargets,
    NonFiniteInput,
    TargetAboveHorizon,
    require_finite,
)

E3 = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)

# det/(trace/3)^3 of the rays' Gram matrix and of Q below which the geometry is degenerate:
# exactly 0 for collinear or coincident targets, while the paper's 0.25 m pattern seen from
# 30 m still gives about 1e-4 (Q's depth eigenvalue ~ 4 n (r/d)^2), far above this floor.
MIN_FLATNESS = 1e-10


def _flatness(M: np.ndarray) -> float:
    (a, b, c), (_, d, e), (_, _, f) = M.tolist()
    trace = a + d + f
    if not trace > 0.0:
        return 0.0
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    return det / (trace / 3.0) ** 3


def _unit_rays_checked(p: np.ndarray, eta: np.ndarray, rays_body: np.ndarray,
                       eta_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays and cos(alpha) for input that may hold a NaN, an infinity, a zero length or
    squares past the float range; a typed error when cos(alpha) is not finite."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        p = p / np.sqrt((p * p).sum(axis=1))[:, None]
        eta = eta / np.sqrt(eta @ eta)
        cos_alpha = p @ eta
    # A NaN, an infinity or a zero-length vector anywhere makes cos_alpha non-finite.
    if not np.isfinite(cos_alpha).all():
        require_finite("target rays", rays_body)
        require_finite("floor normal eta", eta_body)
        raise NonFiniteInput("a target ray or the floor normal has zero length")
    return p, cos_alpha


@dataclass(frozen=True)
class Features:
    q: np.ndarray  # (3,) sum of unit rays, eq. 9
    Q: np.ndarray  # (3, 3) sum cos(alpha_i) (I - p_i p_i^T), eq. 11
    cos_alpha: np.ndarray  # (n,) <p_i, eta>


@dataclass(frozen=True)
class GoalFeature:
    q_star_A: np.ndarray  # (3,) the goal feature in the inertial frame
    Q0: np.ndarray  # (3, 3) Q at the goal (body aligned with the inertial frame)
    Q0_inv: np.ndarray
    position_ned: np.ndarray  # (3,) the Cartesian goal this feature corresponds to


def rays_to_features(rays_body: np.ndarray, eta_body: np.ndarray) -> Features:
    """q and Q from unit rays to the targets. Raises a typed error on degenerate input.

    Needs at least 3 non-collinear targets (then Q > 0), every ray below the horizon
    (cos(alpha_i) > 0: a target on the floor can only be seen looking down).
    """
    p = np.asarray(rays_body, dtype=np.float64).reshape(-1, 3)
    eta = np.asarray(eta_body, dtype=np.float64).reshape(3)
    n = p.shape[0]
    if n < 3:
        raise DegenerateTargets(f"need at least 3 targets, got {n}")
    lengths2 = (p * p).sum(axis=1)  # (past 1e154 numpy warns of the overflow: checked path)
    eta2 = eta @ eta
    # Every squared length finite and positive (a NaN makes the sum NaN): then nothing below
    # can divide by zero or overflow, checked on Python floats (numpy's errstate costs more
    # than the arithmetic here).
    values = lengths2.tolist()
    if math.isfinite(sum(values) + float(eta2)) and min(values) > 0.0 and eta2 > 0.0:
        p = p / np.sqrt(lengths2)[:, None]
        cos_alpha = p @ (eta / np.sqrt(eta2))
    else:
        p, cos_alpha = _unit_rays_checked(p, eta, rays_body, eta_body)
    if cos_alpha.min() <= 0.0:
        bad = np.flatnonzero(cos_alpha <= 0.0).tolist()
        raise TargetAboveHorizon(
            f"target ray(s) {bad} on or above the horizon (cos(alpha) = "
            f"{np.round(cos_alpha[bad], 4).tolist()}), so they cannot be on the floor below"
        )
    q = p.sum(axis=0)
    # sum_i c_i (I - p_i p_i^T) = (sum c_i) I - P^T diag(c) P
    Q = cos_alpha.sum() * _I3 - (p * cos_alpha[:, None]).T @ p
    # Collinear targets put every ray in one plane through the camera, so the rays' Gram
    # matrix loses rank (the paper needs >= 3 non-collinear targets for Q > 0 everywhere);
    # Q itself must be positive definite. Both are symmetric positive semi-definite, so the
    # scale-free det / (trace / 3)^3 (1 for a multiple of I, 0 when singular) tells, at a
    # fraction of an eigen-decomposition's cost on this hot path.
    if _flatness(p.T @ p) <= MIN_FLATNESS:
        raise DegenerateTargets(f"the {n} targets are collinear (or coincident) as seen: need 3 non-collinear")
    flat_Q = _flatness(Q)
    if flat_Q <= MIN_FLATNESS:
        raise DegenerateTargets(f"Q is singular for this view (det/(tr/3)^3 = {flat_Q:.3g})")
    return Features(q=q, Q=Q, cos_alpha=cos_alpha)


def true_rays_body(points_ned: np.ndarray, position_ned: np.ndarray, R_ned_body: np.ndarray) -> np.ndarray:
    """Exact unit rays from the body origin to inertial points (the ideal spherical camera)."""
    rel = (np.asarray(points_ned, float) - np.asarray(position_ned, float)) @ np.asarray(R_ned_body, float)
    return rel / np.linalg.norm(rel, axis=1, keepdims=True)


def features_at(points_ned: np.ndarray, position_ned: np.ndarray, R_ned_body: np.ndarray) -> Features:
    """Features seen by the ideal spherical camera from a pose."""
    R = np.asarray(R_ned_body, float)
    return rays_to_features(true_rays_body(points_ned, position_ned, R), R.T @ E3)


def goal_feature(points_ned: np.ndarray, goal_ned: np.ndarray) -> GoalFeature:
    """q*_A and Q0 at a goal position over the target layout (body level, R = I)."""
    f = features_at(points_ned, goal_ned, np.eye(3))
    return GoalFeature(
        q_star_A=f.q, Q0=f.Q, Q0_inv=np.linalg.inv(f.Q), position_ned=np.asarray(goal_ned, float)
    )


def goal_from_rays(rays_body_at_goal: np.ndarray, goal_ned: np.ndarray) -> GoalFeature:
    """q*_A and Q0 from the rays measured at the goal with the body level (R = I).

    Use the rays of what the vision measures (the area centroids of the projected discs,
    `companion.core.disc_projection.measured_rays_body`) so that q* carries the same bias as
    the features in flight: the centroid of a projected disc is not the projection of its
    centre (about 0.2 px, 3 mm of height, at the default goal).
    """
    f = rays_to_features(rays_body_at_goal, E3)
    return GoalFeature(
        q_star_A=f.q, Q0=f.Q, Q0_inv=np.linalg.inv(f.Q), position_ned=np.asarray(goal_ned, float)
    )


def goal_from_q_star(q_star_A: np.ndarray, points_ned: np.ndarray) -> GoalFeature:
    """A goal given as q*_A: Q0 at the position over the pattern centre that yields |q*|.

    For a symmetric pattern the goal position is straight above its centre, at the height
    whose feature magnitude matches q*_A; found by bisection (|q| grows with height, from 0
    on the floor towards n far above).
    """
    q_star = np.asarray(q_star_A, float).reshape(3)
    require_finite("goal feature q*", q_star)
    pts = np.asarray(points_ned, float)
    n = len(pts)
    target = float(np.linalg.norm(q_star))
    if not 0.0 < target < n:
        raise DegenerateTargets(f"|q*| = {target:.4f} must lie in (0, {n}) for {n} targets")
    centre = pts.mean(axis=0)
    lo, hi = 1e-3, 1e4  # heights, m

    def mag(h: float) -> float:
        rel = pts - (centre - h * E3)
        return float(np.linalg.norm((rel / np.linalg.norm(rel, axis=1, keepdims=True)).sum(axis=0)))

    if not (mag(lo) <= target <= mag(hi)):
        raise DegenerateTargets(f"no height over the pattern gives |q*| = {target:.4f}")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mag(mid) < target:
            lo = mid
        else:
            hi = mid
    height = 0.5 * (lo + hi)
    position = centre - height * E3
    f = features_at(pts, position, np.eye(3))
    return GoalFeature(q_star_A=q_star, Q0=f.Q, Q0_inv=np.linalg.inv(f.Q), position_ned=position)


def image_error(q: np.ndarray, q_star_A: np.ndarray, R_ned_body: np.ndarray) -> np.ndarray:
    """delta = q - R^T q*_A (eq. 12): the goal is fixed in the inertial frame."""
    return np.asarray(q, float) - np.asarray(R_ned_body, float).T @ np.asarray(q_star_A, float)
