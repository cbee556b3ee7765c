"""The image flow W = V/d estimated from the IMU between frames and the features at each frame.

An extension beyond the paper (docs/GAINS.md 7). Differencing two frames' features
(`companion.core.flow`) divides the centroid noise by Q's small depth eigenvalue and the frame
period; this filter instead predicts W from the image dynamics driven by the accelerometer and
corrects it with the features themselves, at the frame's exposure time.

Frames and units. Inertial frame NED with the floor at z = 0 (docs/CONVENTIONS.md), d = -z the
height (m), rho = 1/d (1/m). W_A = R W is the flow in the inertial frame (1/s), q_A = R q and
Q_A = R Q R^T the features of eq. 9 and 11 rotated with the exposure's attitude R (body FRD ->
NED). A = R f_sp + g e3 is the true acceleration in NED (m/s^2) from the accelerometer's
bias-corrected specific force f_sp (body). Times are on the autopilot clock (s).

Model (inertial form, no gyro needed: the rotation is in R; docs/GAINS.md 7 derives it):

    q_A'  = -Q_A W_A                       (the flow equation, d/dt (R q) = -(R Q R^T) R W)
    W_A'  = A rho + W_A W_A,z              (d' = -V_z, so (V/d)' = A/d + (V/d) V_z/d)
    rho'  = rho W_A,z                      ((1/d)' = V_z/d^2)

The state x = (q_A, W_A, rho) is an extended Kalman filter's, propagated through the IMU
samples (trapezoid in A, Heun steps of at most `max_step_s`) and corrected by each frame's
q_A (measurement noise from the rays' noise). rho is observable only through the
acceleration (the same information `input_gain.py` uses for a = dhat/d); without
excitation it keeps its prior, and W is still right since A rho is then ~0.

Latency: the filter keeps its posterior at the newest frame (the anchor) and the IMU samples
since then. A frame (arriving 40-80 ms after its exposure) is applied at its exposure time:
the anchor is propagated through the recorded samples to that time and corrected there;
`predict` replays the samples after it up to any later time, e.g. the newest sample's
(`newest_imu_time`), which gives q_A and W_A as they are when the frame arrives. The IMU record is bounded by
`history_s`: older samples advance the anchor (prediction only), and a frame older than the
anchor is refused (`StaleFrame`).

Degenerate cases: no IMU yet or an IMU dropout longer than `imu_timeout_s` propagates with
A unknown (zero mean, `dropout_accel_m_s2` of uncertainty: a constant-velocity filter on the
frames); a frame gap longer than `max_frame_gap_s` restarts q_A and W_A's uncertainty from the
frame; rho leaving the band of `depth_band_m` is reset to its prior; non-finite input raises
`NonFiniteInput`. Pure: every function returns a new state; no clock, no logging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np

from companion.core.errors import CoreError, NonFiniteInput, require_finite
from companion.core.features import E3
from companion.core.input_gain import acceleration_ned

IQ, IW, IR = slice(0, 3), slice(3, 6), 6  # where q_A, W_A and rho sit in the state


class StaleFrame(CoreError):
    """A frame older than the filter's newest frame or its IMU history: it cannot be applied."""


@dataclass(frozen=True)
class FlowFilterParams:
    history_s: float = 0.5  # IMU kept for replay: frames up to this late can be applied
    max_frame_gap_s: float = 0.5  # a longer gap between frames restarts from the frame
    imu_timeout_s: float = 0.05  # samples further apart leave the acceleration unknown
    max_step_s: float = 0.01  # the longest integration step
    ray_noise_rad: float = 0.004  # per ray and axis (1 px at the default camera's 250 px)
    accel_noise_m_s2: float = 0.5  # A's uncertainty density, m/s^2 sqrt(s) (noise, bias, R)
    flow_walk_per_s2: float = 0.05  # W's model error density, 1/s^2 sqrt(s)
    feature_walk: float = 0.002  # q_A's model error density (Q_A held over a step), 1/sqrt(s)
    dropout_accel_m_s2: float = 5.0  # A's uncertainty density while it is unknown
    rho_walk_per_m: float = 0.01  # rho's random walk density, 1/m / sqrt(s)
    initial_flow_std: float = 0.3  # W's prior std at the first frame (1/s), mean 0 (rest)
    initial_rho_rel_std: float = 1.0  # rho's prior std relative to its prior mean (a 2x guess)
    depth_band_m: tuple[float, float] = (0.1, 150.0)  # an estimate outside is reset

    def __post_init__(self) -> None:
        for name in ("history_s", "max_frame_gap_s", "imu_timeout_s", "max_step_s",
                     "ray_noise_rad", "accel_noise_m_s2", "flow_walk_per_s2", "feature_walk",
                     "dropout_accel_m_s2", "rho_walk_per_m", "initial_flow_std",
                     "initial_rho_rel_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CoreError(f"flow filter {name} must be > 0 and finite, got {value!r}")
        lo, hi = self.depth_band_m
        if not 0 < lo < hi < math.inf:
            raise CoreError(f"flow filter depth band must satisfy 0 < lo < hi, got "
                            f"{self.depth_band_m!r}")


@dataclass(frozen=True)
class ImuRecord:
    t_s: float
    accel_ned: np.ndarray  # (3,) the true acceleration A = R f_sp + g e3


@dataclass(frozen=True)
class Posterior:
    t_s: float
    x: np.ndarray  # (7,) q_A, W_A, rho
    P: np.ndarray  # (7, 7)


@dataclass(frozen=True)
class FlowFilterState:
    rho_prior: float  # 1/m: the prior of rho (1 / the depth guess)
    imu: tuple[ImuRecord, ...] = ()  # from just before the anchor to the newest sample
    anchor: Posterior | None = None  # the estimate at the newest frame (or history start)
    t_frame: float | None = None  # the newest frame's exposure time
    Q_A: np.ndarray | None = None  # the newest frame's Q in NED (held between frames)
    rho_resets: int = 0  # times rho left the depth band and was reset


@dataclass(frozen=True)
class FlowFilterEstimate:
    t_s: float
    W_A: np.ndarray  # (3,) 1/s, NED
    rho: float  # 1/m
    W_std: np.ndarray  # (3,) 1/s, the filter's own standard deviations of W_A
    q_A: np.ndarray  # (3,) the feature q_A at t_s (the frame's, corrected, or predicted)

    def in_body(self, R_ned_body: np.ndarray) -> np.ndarray:
        return np.asarray(R_ned_body, float).T @ self.W_A


def initial_state(depth_guess_m: float) -> FlowFilterState:
    """No frame and no IMU yet; rho's prior from a depth guess (m), e.g. the servo's dhat."""
    if not (math.isfinite(depth_guess_m) and depth_guess_m > 0):
        raise CoreError(f"flow filter depth guess must be > 0 m, got {depth_guess_m!r}")
    return FlowFilterState(rho_prior=1.0 / depth_guess_m)


# ---------------------------------------------------------------------------- IMU input


def add_imu(state: FlowFilterState, params: FlowFilterParams, t_s: float,
            R_ned_body: np.ndarray, specific_force_body: np.ndarray) -> FlowFilterState:
    """One accelerometer sample. Samples must come in time order; a repeat is ignored."""
    require_finite("IMU sample", np.asarray(R_ned_body, float),
                   np.asarray(specific_force_body, float), np.array([t_s], float))
    if state.imu and t_s < state.imu[-1].t_s - params.history_s:
        state = FlowFilterState(rho_prior=state.rho_prior)  # the clock went back: a reboot
    if state.imu and t_s - state.imu[-1].t_s > params.max_frame_gap_s:
        # A stall (nothing arrived): the motion in it is unknown, and carried open-loop the
        # state grows without bound (W' = A rho + W W_z blows up in 1 / W_z). Start afresh.
        state = FlowFilterState(rho_prior=state.rho_prior)
    if state.imu and t_s <= state.imu[-1].t_s:
        return state
    if state.anchor is not None and t_s <= state.anchor.t_s:
        return state  # the anchor is already past it
    imu = state.imu + (ImuRecord(t_s, acceleration_ned(R_ned_body, specific_force_body)),)
    return _bound_history(replace(state, imu=imu), params)


def _bound_history(state: FlowFilterState, params: FlowFilterParams) -> FlowFilterState:
    """Keep the IMU record within history_s of the newest sample: advance the anchor (by
    prediction) past what is dropped, so a frame older than the record is refused."""
    imu = state.imu
    horizon = imu[-1].t_s - params.history_s
    if imu[0].t_s >= horizon:
        return state
    if state.anchor is None or state.Q_A is None:
        keep = [r for r in imu if r.t_s >= horizon]
        return replace(state, imu=tuple(keep))
    if state.t_frame is not None and horizon - state.t_frame > 2.0 * params.max_frame_gap_s:
        # No frame for long: the next one restarts anyway (add_frame), and an open-loop
        # prediction over seconds is worthless and can diverge; forget the anchor.
        keep = [r for r in imu if r.t_s >= horizon]
        return replace(state, imu=tuple(keep), anchor=None, t_frame=None, Q_A=None)
    if state.anchor.t_s >= horizon:
        return _trim_before(state, state.anchor.t_s)
    anchor = _checked(_propagate(state.anchor, imu, horizon, state.Q_A, params), state, params)
    return _trim_before(replace(state, anchor=anchor[0], rho_resets=anchor[1]), horizon)


def _trim_before(state: FlowFilterState, t_s: float) -> FlowFilterState:
    """Drop the samples before t_s except the newest of them (to interpolate at t_s)."""
    imu = state.imu
    start = 0
    while start + 1 < len(imu) and imu[start + 1].t_s <= t_s:
        start += 1
    return replace(state, imu=imu[start:])


# ------------------------------------------------------------------------------- frames


def add_frame(state: FlowFilterState, params: FlowFilterParams, t_s: float, q_body: np.ndarray,
              Q_body: np.ndarray, R_ned_body: np.ndarray, n_targets: int
              ) -> tuple[FlowFilterState, FlowFilterEstimate]:
    """A frame's features at its exposure time t_s: the corrected state and W there."""
    R = np.asarray(R_ned_body, float)
    q_A = R @ np.asarray(q_body, float)
    Q_A = R @ np.asarray(Q_body, float) @ R.T
    require_finite("frame features", q_A, Q_A, np.array([t_s], float))
    if n_targets < 1:
        raise CoreError(f"flow filter needs the number of targets, got {n_targets!r}")
    meas_var = n_targets * params.ray_noise_rad ** 2
    anchor = state.anchor
    if anchor is not None and t_s <= anchor.t_s:
        raise StaleFrame(f"frame at {t_s:.3f} s is not newer than the filter's state at "
                         f"{anchor.t_s:.3f} s (older than the newest frame or the "
                         f"{params.history_s:g} s IMU history)")
    if anchor is None or state.t_frame is None or t_s - state.t_frame > params.max_frame_gap_s:
        prior = _restart(state, params, t_s, q_A, Q_A, meas_var)
        rho_resets = state.rho_resets
    else:
        Q_mid = 0.5 * (state.Q_A + Q_A)  # midpoint Q_A over the step (docs/DECISIONS.md)
        prior = _propagate(anchor, state.imu, t_s, Q_mid, params)
        prior, rho_resets = _checked(prior, state, params)
    post = _correct(prior, q_A, meas_var)
    post, rho_resets = _checked(post, replace(state, rho_resets=rho_resets), params)
    new = _trim_before(replace(state, anchor=post, t_frame=t_s, Q_A=Q_A, rho_resets=rho_resets),
                       t_s)
    return new, _estimate(post)


def newest_imu_time(state: FlowFilterState) -> float | None:
    """The time of the newest IMU sample (s): how far the filter can replay; None: none."""
    return state.imu[-1].t_s if state.imu else None


def predict(state: FlowFilterState, params: FlowFilterParams, t_s: float
            ) -> FlowFilterEstimate | None:
    """W and q_A at a time at or after the newest frame, replaying the IMU since (None: no
    frame)."""
    if state.anchor is None or state.Q_A is None:
        return None
    if t_s < state.anchor.t_s:
        raise StaleFrame(f"{t_s:.3f} s is before the filter's state at {state.anchor.t_s:.3f} s")
    return _estimate(_propagate(state.anchor, state.imu, t_s, state.Q_A, params))


def _restart(state: FlowFilterState, params: FlowFilterParams, t_s: float, q_A: np.ndarray,
             Q_A: np.ndarray, meas_var: float) -> Posterior:
    """The prior at a first frame or after a gap: q_A from the frame, W_A from the IMU's
    prediction if there was a state (else rest), with W's prior uncertainty at least."""
    P = np.zeros((7, 7))
    P[IQ, IQ] = meas_var * np.eye(3)
    rho_std = params.initial_rho_rel_std * state.rho_prior
    W, rho, P_W, var_rho = np.zeros(3), state.rho_prior, np.zeros((3, 3)), rho_std ** 2
    if state.anchor is not None and state.Q_A is not None:
        pred = _propagate(state.anchor, state.imu, t_s, state.Q_A, params)
        W, rho, P_W, var_rho = pred.x[IW], pred.x[IR], pred.P[IW, IW], pred.P[IR, IR]
        if not (np.all(np.isfinite(W)) and _in_band(rho, params)):
            W, rho, P_W, var_rho = np.zeros(3), state.rho_prior, np.zeros((3, 3)), rho_std ** 2
    P[IW, IW] = P_W + params.initial_flow_std ** 2 * np.eye(3)
    P[IR, IR] = var_rho
    return Posterior(t_s, np.concatenate([q_A, W, [rho]]), P)


def _correct(prior: Posterior, q_A: np.ndarray, meas_var: float) -> Posterior:
    """The Kalman update with z = q_A (H = [I 0 0]), Joseph form for a symmetric P."""
    P = prior.P
    S = P[IQ, IQ] + meas_var * np.eye(3)
    K = np.linalg.solve(S, P[IQ, :]).T  # P H^T S^-1 (S symmetric)
    x = prior.x + K @ (q_A - prior.x[IQ])
    IKH = np.eye(7)
    IKH[:, IQ] -= K
    P = IKH @ P @ IKH.T + meas_var * (K @ K.T)
    return Posterior(prior.t_s, x, 0.5 * (P + P.T))


def _checked(post: Posterior, state: FlowFilterState, params: FlowFilterParams
             ) -> tuple[Posterior, int]:
    """(the posterior, rho's reset count): rho back to its prior if it left the band."""
    if not (np.all(np.isfinite(post.x)) and np.all(np.isfinite(post.P))):
        raise NonFiniteInput("flow filter state became non-finite")
    if _in_band(post.x[IR], params):
        return post, state.rho_resets
    x, P = post.x.copy(), post.P.copy()
    x[IR] = state.rho_prior
    P[IR, :] = P[:, IR] = 0.0
    P[IR, IR] = (params.initial_rho_rel_std * state.rho_prior) ** 2
    return Posterior(post.t_s, x, P), state.rho_resets + 1


def _in_band(rho: float, params: FlowFilterParams) -> bool:
    lo, hi = params.depth_band_m
    return 1.0 / hi <= rho <= 1.0 / lo


def _estimate(post: Posterior) -> FlowFilterEstimate:
    return FlowFilterEstimate(post.t_s, post.x[IW].copy(), float(post.x[IR]),
                              np.sqrt(np.diag(post.P)[IW]), post.x[IQ].copy())


# --------------------------------------------------------------------------- propagation


def _accel_at(imu: tuple[ImuRecord, ...], t_s: float, timeout_s: float) -> np.ndarray | None:
    """A at t_s: interpolated between samples, held after the newest for up to timeout_s;
    None where no sample is that close (unknown)."""
    j = len(imu)
    while j > 0 and imu[j - 1].t_s > t_s:
        j -= 1
    if j == 0:
        return None  # before the first sample
    prev = imu[j - 1]
    if j < len(imu):
        nxt = imu[j]
        if nxt.t_s - prev.t_s > timeout_s:
            return None
        w = (t_s - prev.t_s) / (nxt.t_s - prev.t_s)
        return (1.0 - w) * prev.accel_ned + w * nxt.accel_ned
    return prev.accel_ned if t_s - prev.t_s <= timeout_s else None


def _breakpoints(imu: tuple[ImuRecord, ...], t0: float, t1: float, max_step: float
                 ) -> np.ndarray:
    """t0, the sample times inside (t0, t1), t1, with no step longer than max_step."""
    ts = [t0] + [r.t_s for r in imu if t0 < r.t_s < t1] + [t1]
    out = [t0]
    for a, b in pairwise(ts):
        n = max(1, math.ceil((b - a) / max_step - 1e-9))
        out.extend(a + (b - a) * (k + 1) / n for k in range(n))
    return np.array(out)


def _propagate(post: Posterior, imu: tuple[ImuRecord, ...], t1: float, Q_A: np.ndarray,
               params: FlowFilterParams) -> Posterior:
    """The posterior carried from its time to t1 through the IMU samples (no correction)."""
    if t1 <= post.t_s:
        return post
    x, P = post.x, post.P
    grid = _breakpoints(imu, post.t_s, t1, params.max_step_s)
    A_prev = _accel_at(imu, grid[0], params.imu_timeout_s)
    for ta, tb in pairwise(grid.tolist()):
        A_next = _accel_at(imu, tb, params.imu_timeout_s)
        known = A_prev is not None and A_next is not None
        A_a = A_prev if known else np.zeros(3)
        A_b = A_next if known else np.zeros(3)
        x, P = _step(x, P, Q_A, A_a, A_b, tb - ta, params,
                     params.accel_noise_m_s2 if known else params.dropout_accel_m_s2)
        A_prev = A_next
    return Posterior(t1, x, P)


def _deriv(x: np.ndarray, Q_A: np.ndarray, A: np.ndarray) -> np.ndarray:
    W, rho = x[IW], x[IR]
    return np.concatenate([-Q_A @ W, A * rho + W * W[2], [rho * W[2]]])


def _jacobian(x: np.ndarray, Q_A: np.ndarray, A: np.ndarray) -> np.ndarray:
    W, rho = x[IW], x[IR]
    F = np.zeros((7, 7))
    F[IQ, IW] = -Q_A
    F[IW, IW] = W[2] * np.eye(3) + np.outer(W, E3)
    F[IW, IR] = A
    F[IR, IW] = rho * E3
    F[IR, IR] = W[2]
    return F


def _step(x: np.ndarray, P: np.ndarray, Q_A: np.ndarray, A_a: np.ndarray, A_b: np.ndarray,
          h: float, params: FlowFilterParams, accel_density: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """One Heun step of the state and the covariance (second-order transition matrix)."""
    k1 = _deriv(x, Q_A, A_a)
    x_e = x + h * k1
    x_new = x + 0.5 * h * (k1 + _deriv(x_e, Q_A, A_b))
    F = _jacobian(0.5 * (x + x_new), Q_A, 0.5 * (A_a + A_b))
    Phi = np.eye(7) + h * F + 0.5 * h * h * (F @ F)
    rho = x_new[IR]
    w_var = (accel_density * rho) ** 2 + params.flow_walk_per_s2 ** 2
    Qd = np.zeros(7)
    Qd[IQ] = params.feature_walk ** 2 * h
    Qd[IW] = w_var * h
    Qd[IR] = params.rho_walk_per_m ** 2 * h
    P_new = Phi @ P @ Phi.T + np.diag(Qd)
    return x_new, 0.5 * (P_new + P_new.T)
