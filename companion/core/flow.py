"""The visual velocity W = V/d (eq. 14) from two time-stamped features.

Formally W = -Q^-1 (qdot + Omega x q). A camera gives q at discrete times, so qdot is a finite
difference over one frame period. That difference is, to second order, the derivative at the
*midpoint* of the two frames, so Q (and q in the Omega term) are taken at the midpoint as
well: the mean of the two frames' values. The most literal reading of the paper (newest
frame's Q) is kept as `literal`; it leaves a first-order error that Q's near-singular depth
direction amplifies (docs/DECISIONS.md).

Two forms:
- `flow_body`: the paper's body-frame form with the gyro's Omega.
- `flow_inertial`: rotate each frame's q and Q into the inertial frame with that frame's own
  attitude, difference there (no Omega needed: the rotation is in R), and hand back W in the
  inertial frame (docs/GAINS.md §6.5: this kept dhat/d constant to 2-3 % in a real loop
  where the gyro form biased it by 24 %).

Each estimate carries the time it belongs to (the midpoint of the two exposures).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.errors import CoreError, NonFiniteInput, require_finite
from companion.core.linalg3 import cross3, solve3


@dataclass(frozen=True)
class FlowEstimate:
    W_A: np.ndarray  # (3,) W in the inertial frame (for the inertial form)
    W_body: np.ndarray  # (3,) W in the body frame of the newer frame
    t_s: float  # the time this estimate belongs to: midpoint of the two exposures

    def in_body(self, R_ned_body: np.ndarray) -> np.ndarray:
        """W expressed in a body frame with attitude R (e.g. the attitude at use time)."""
        return np.asarray(R_ned_body, float).T @ self.W_A


def _check_dt(dt: float) -> None:
    if not math.isfinite(dt) or dt <= 0.0:
        raise CoreError(f"frame interval must be positive and finite, got {dt!r}")


def flow_body(
    q_prev: np.ndarray,
    Q_prev: np.ndarray,
    q_curr: np.ndarray,
    Q_curr: np.ndarray,
    omega_body: np.ndarray,
    dt: float,
    *,
    literal: bool = False,
    R_ned_body: np.ndarray | None = None,
    t_curr: float = 0.0,
) -> FlowEstimate:
    """W = -Q^-1 ((q_k - q_{k-1})/dt + Omega x q), body frame.

    `literal` uses the newest frame's Q and q (first-order in dt); the default uses their
    midpoint values, consistent with the central difference.
    """
    _check_dt(dt)
    require_finite("flow inputs", q_prev, Q_prev, q_curr, Q_curr, omega_body)
    qdot = (np.asarray(q_curr, float) - np.asarray(q_prev, float)) / dt
    if literal:
        q_use, Q_use = np.asarray(q_curr, float), np.asarray(Q_curr, float)
    else:
        q_use = 0.5 * (np.asarray(q_prev, float) + np.asarray(q_curr, float))
        Q_use = 0.5 * (np.asarray(Q_prev, float) + np.asarray(Q_curr, float))
    W = -solve3(Q_use, qdot + cross3(np.asarray(omega_body, float), q_use))
    R = np.eye(3) if R_ned_body is None else np.asarray(R_ned_body, float)
    return FlowEstimate(W_A=R @ W, W_body=W, t_s=t_curr - 0.5 * dt)


def flow_inertial(
    q_prev: np.ndarray,
    R_prev: np.ndarray,
    Q_prev: np.ndarray,
    q_curr: np.ndarray,
    R_curr: np.ndarray,
    Q_curr: np.ndarray,
    dt: float,
    *,
    t_curr: float = 0.0,
) -> FlowEstimate:
    """W from features differenced in the inertial frame with each frame's own attitude.

    In the inertial frame, d/dt (R q) = R (qdot + Omega x q) = -(R Q R^T)(R W), so the gyro
    drops out and only the attitudes at the two exposure times matter.
    """
    _check_dt(dt)
    Rp, Rc = np.asarray(R_prev, float), np.asarray(R_curr, float)
    # W_A = -QA_mid^-1 (qA_k - qA_k-1)/dt with QA_mid = (QA_k-1 + QA_k)/2; the scalar factors
    # are folded into one. solve3 rejects a NaN or infinity from any input.
    qA_diff = Rc @ np.asarray(q_curr, float) - Rp @ np.asarray(q_prev, float)
    QA_sum = Rp @ np.asarray(Q_prev, float) @ Rp.T + Rc @ np.asarray(Q_curr, float) @ Rc.T
    W_A = solve3(QA_sum, qA_diff) * (-2.0 / dt)
    return FlowEstimate(W_A=W_A, W_body=Rc.T @ W_A, t_s=t_curr - 0.5 * dt)


def check_cutoff(cutoff_hz: float) -> None:
    """Refuse a low-pass cutoff that is negative or not finite (0 passes the input through)."""
    if not math.isfinite(cutoff_hz) or cutoff_hz < 0:
        raise CoreError(f"low-pass cutoff must be >= 0 Hz, got {cutoff_hz!r}")


@dataclass(frozen=True)
class LowPassState:
    """A first-order low-pass's memory: its output and the time stamp it belongs to."""

    value: np.ndarray | None = None
    t_s: float | None = None


def low_pass(state: LowPassState, cutoff_hz: float, value: np.ndarray, t_s: float
             ) -> tuple[LowPassState, np.ndarray]:
    """One sample through a first-order low-pass driven by time stamps (autopilot clock).

    cutoff_hz = 0 passes the input through. The first sample, or a non-monotonic time stamp,
    restarts the filter at the sample instead of producing a negative step.
    """
    value = np.asarray(value, float)
    if not np.all(np.isfinite(value)):
        raise NonFiniteInput(f"low-pass input is not finite: {value!r}")
    if cutoff_hz == 0 or state.value is None or state.t_s is None or t_s <= state.t_s:
        return LowPassState(value.copy(), t_s), value
    alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * (t_s - state.t_s))
    filtered = state.value + alpha * (value - state.value)
    return LowPassState(filtered, t_s), filtered.copy()


class LowPassFilter:
    """`low_pass` with its memory kept: for callers that filter one stream in place."""

    def __init__(self, cutoff_hz: float) -> None:
        check_cutoff(cutoff_hz)
        self.cutoff_hz = cutoff_hz
        self._state = LowPassState()

    def reset(self) -> None:
        self._state = LowPassState()

    def update(self, value: np.ndarray, t_s: float) -> np.ndarray:
        self._state, out = low_pass(self._state, self.cutoff_hz, value, t_s)
        return out
