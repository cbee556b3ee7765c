"""The adaptive IBVS law: Theorem 4.1 (eqs. 20, 22, 23) and the modified law of Section V.

Body-frame quantities throughout; `eta` is the floor normal in the body frame (R^T e3).

Theorem 4.1:  eps = W - k delta
              U   = sigma Q delta - W <W, eta> - k Q W - c eps
Modified:     eps = W - k Q0^-1 delta
              U   = sigma Q delta - W <W, eta> - k Q0^-1 Q W - c eps - k [Q0^-1, Omega_x] delta
Both:         F = rhohat m dhat U,   dhat' = -dhat <eta, W>,   rhohat' = -lambda <U, eps>

Tracking a moving reference q_r(t) instead of the fixed q* (an extension, docs/SHAPING.md):
delta = q - R^T q_r, the planned image flow w_r enters the velocity reference, and U gains
the reference's feed-forward (K = k for Theorem 4.1, k Q0^-1 for the modified law):
              eps = W - K delta - w_r
              U  += - K R^T q_r' + R^T w_r'     (everything else as above)
With q_r constant (w_r = 0, q_r' = 0) both laws are exactly the paper's.

In the modified law the eps inside U and inside the adaptation is eps_mod: only then do the
terms of dL/dt cancel (docs/DECISIONS.md derives it). Its Lyapunov function is the paper's
with eps_mod, and its derivative is -k sigma delta^T Q Q0^-1 delta - c |eps_mod|^2, which is
negative near the goal where Q ~ Q0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from companion.core.errors import CoreError, InvalidDepth, NonFiniteInput
from companion.core.linalg3 import cross3

LAWS = ("modified", "theorem41")


def skew(v: np.ndarray) -> np.ndarray:
    """The matrix v_x with v_x u = v x u."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass(frozen=True)
class Gains:
    k: float
    sigma: float
    c: float
    lam: float
    law: str = "modified"

    def __post_init__(self) -> None:
        for name in ("k", "sigma", "c"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise CoreError(f"gain {name} must be positive and finite, got {value!r}")
        if not math.isfinite(self.lam) or self.lam < 0:
            raise CoreError(f"gain lambda must be >= 0 and finite, got {self.lam!r}")
        if self.law not in LAWS:
            raise CoreError(f"law must be one of {LAWS}, got {self.law!r}")

    @classmethod
    def from_config(cls, gains) -> Gains:  # gains: companion.config.GainsConfig
        return cls(k=gains.k, sigma=gains.sigma, c=gains.c, lam=gains.lambda_, law=gains.law)


@dataclass(frozen=True)
class AdaptiveState:
    dhat: float  # the depth estimate, m (eq. 20)
    rhohat: float  # the input-gain estimate (eq. 23), starts at 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dhat) and math.isfinite(self.rhohat)):
            raise NonFiniteInput(f"adaptive state is not finite: dhat={self.dhat}, rhohat={self.rhohat}")
        if self.dhat <= 0:
            raise InvalidDepth(f"depth estimate dhat must be positive, got {self.dhat}")


@dataclass(frozen=True)
class ReferenceRates:
    """A moving reference's rates in the body frame: R^T q_r', R^T w_r and R^T w_r'."""

    feature_rate: np.ndarray  # R^T dq_r/dt
    flow: np.ndarray  # R^T w_r, the planned W
    flow_rate: np.ndarray  # R^T dw_r/dt


@dataclass(frozen=True)
class LawTerms:
    U: np.ndarray  # the control direction; F = rhohat m dhat U
    eps: np.ndarray  # the velocity error (eps or eps_mod)
    delta: np.ndarray
    W: np.ndarray


def compute_law(
    gains: Gains,
    delta: np.ndarray,
    W: np.ndarray,
    Q: np.ndarray,
    eta_body: np.ndarray,
    omega_body: np.ndarray | None = None,
    Q0_inv: np.ndarray | None = None,
    reference: ReferenceRates | None = None,
    integral: np.ndarray | None = None,
) -> LawTerms:
    """U and eps of the selected law. Omega matters only for the modified law's commutator;
    `reference` adds a moving reference's feed-forward (None: the fixed goal of the paper);
    `integral` is added to U (companion/core/integral_action.py; None: none)."""
    delta = np.asarray(delta, float)
    W = np.asarray(W, float)
    Q = np.asarray(Q, float)
    eta = np.asarray(eta_body, float)
    WWeta = W * float(W @ eta)
    if gains.law == "theorem41":
        eps = W - gains.k * delta
        if reference is not None:
            eps = eps - reference.flow
        U = gains.sigma * (Q @ delta) - WWeta - gains.k * (Q @ W) - gains.c * eps
        if reference is not None:
            U = U - gains.k * reference.feature_rate + reference.flow_rate
    else:
        if Q0_inv is None:
            raise CoreError("the modified law needs Q0^-1 (the goal's Q)")
        Q0i = np.asarray(Q0_inv, float)
        Q0i_delta = Q0i @ delta
        eps = W - gains.k * Q0i_delta
        if reference is not None:
            eps = eps - reference.flow
        # k Q0^-1 Q W + k [Q0^-1, Omega_x] delta, with the commutator expanded as
        # Q0^-1 (Omega x delta) - Omega x (Q0^-1 delta), grouped to save a product
        inner = Q @ W
        if omega_body is not None:
            om = np.asarray(omega_body, float)
            inner = inner + cross3(om, delta)
            U = gains.sigma * (Q @ delta) - WWeta - gains.c * eps - gains.k * (Q0i @ inner - cross3(om, Q0i_delta))
        else:
            U = gains.sigma * (Q @ delta) - WWeta - gains.c * eps - gains.k * (Q0i @ inner)
        if reference is not None:
            U = U - gains.k * (Q0i @ reference.feature_rate) + reference.flow_rate
    if integral is not None:
        U = U + integral
    # Every input enters U (0 * inf is NaN too), so checking the outputs catches any bad input.
    if not all(map(math.isfinite, U.tolist() + eps.tolist())):  # cheaper than np.isfinite here
        raise NonFiniteInput(f"law inputs are not finite: delta={delta}, W={W}, Q={Q.tolist()}")
    return LawTerms(U=U, eps=eps, delta=delta, W=W)


def force(state: AdaptiveState, terms: LawTerms, mass_kg: float) -> np.ndarray:
    """F = rhohat m dhat U (eq. 22): the total force in the body frame, gravity included."""
    return state.rhohat * mass_kg * state.dhat * terms.U


def dhat_rate(dhat: float, W: np.ndarray, eta_body: np.ndarray) -> float:
    return -dhat * float(np.dot(eta_body, W))


def rhohat_rate(gains: Gains, terms: LawTerms) -> float:
    return -gains.lam * float(np.dot(terms.U, terms.eps))


def integrate_adaptation(
    state: AdaptiveState,
    gains: Gains,
    W: np.ndarray,
    eta_body: np.ndarray,
    terms: LawTerms,
    dt: float,
    *,
    freeze_rhohat: bool = False,
    rhohat_bounds: tuple[float, float] | None = None,
) -> AdaptiveState:
    """Advance dhat and rhohat by dt with W, eta and U held (their sample-and-hold values).

    dhat' = -dhat <eta, W> is linear in dhat, so with W held its exact solution is an
    exponential: it stays positive whatever the step. rhohat is integrated explicitly;
    `freeze_rhohat` (anti-wind-up while the command saturates) and `rhohat_bounds`
    (projection) are extensions beyond the paper, off unless asked for.
    """
    if not math.isfinite(dt) or dt < 0:
        raise CoreError(f"integration step must be >= 0 and finite, got {dt!r}")
    rate = float(np.dot(eta_body, W))
    dhat = state.dhat * math.exp(-rate * dt)
    rhohat = state.rhohat
    if not freeze_rhohat:
        rhohat = rhohat + rhohat_rate(gains, terms) * dt
    if rhohat_bounds is not None:
        rhohat = min(max(rhohat, rhohat_bounds[0]), rhohat_bounds[1])
    return replace(state, dhat=dhat, rhohat=rhohat)


def lyapunov(gains: Gains, terms: LawTerms, rhohat: float, a: float) -> float:
    """L = sigma/2 |delta|^2 + 1/2 |eps|^2 + a/(2 lambda) (rho - rhohat)^2, rho = 1/a.

    a = dhat/d is unknown in flight (the true depth is); offline it comes from ground truth.
    With lambda = 0 rhohat is constant and its term is dropped.
    """
    value = lyapunov_measurable(gains, terms)
    if gains.lam > 0:
        rho_tilde = 1.0 / a - rhohat
        value += a / (2.0 * gains.lam) * rho_tilde**2
    return value


def lyapunov_measurable(gains: Gains, terms: LawTerms) -> float:
    """The part of L that needs no ground truth: sigma/2 |delta|^2 + 1/2 |eps|^2."""
    return 0.5 * gains.sigma * float(terms.delta @ terms.delta) + 0.5 * float(terms.eps @ terms.eps)


def lyapunov_rate(gains: Gains, terms: LawTerms, Q: np.ndarray, Q0_inv: np.ndarray | None = None) -> float:
    """What dL/dt must equal along the exact dynamics (Theorem 4.1, or its modified form)."""
    d, e = terms.delta, terms.eps
    if gains.law == "theorem41":
        kinetic = float(d @ Q @ d)
    else:
        kinetic = float(d @ Q @ (np.asarray(Q0_inv, float) @ d))
    return -gains.k * gains.sigma * kinetic - gains.c * float(e @ e)
