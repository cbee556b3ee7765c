"""The paper's Section V simulation: translational dynamics only, ideal 25 Hz spherical camera.

R = I and Omega = 0 throughout; m xi'' = F with F the law's total force (eq. 22). The camera
is a discrete block: at each frame it samples q and Q from the true position and computes W by
differencing q with the previous frame (or, with `flow="exact"`, the camera is bypassed and the
law sees the continuous q, Q and exact W = V/d). Between frames the law runs "continuously"
on the held camera outputs: U and eps are then constant, dhat follows its exact exponential,
rhohat is linear in time, and the vehicle's acceleration rhohat(t) dhat(t) U is integrated on a
1 ms grid (cumulative trapezoid: its error is orders below anything plotted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from companion.core.errors import CoreError, NonFiniteInput
from companion.core.features import E3, features_at, image_error
from companion.core.flow import flow_body
from companion.core.law import AdaptiveState, Gains, LawTerms, compute_law, lyapunov
from sim.scoring import overshoot_percent, settling_time

FLOWS = ("sampled", "literal", "exact")


@dataclass(frozen=True)
class PaperScenario:
    points_ned: np.ndarray  # (n, 3) target positions
    q_star_A: np.ndarray
    Q0_inv: np.ndarray
    gains: Gains
    initial_position_m: np.ndarray
    initial_velocity_m_s: np.ndarray
    dhat0_m: float
    rhohat0: float = 1.0
    mass_kg: float = 1.0
    duration_s: float = 400.0
    camera_rate_hz: float = 25.0
    flow: str = "sampled"
    output_period_s: float = 0.1
    substep_s: float = 0.001


@dataclass(frozen=True)
class PaperRun:
    t: np.ndarray
    position: np.ndarray  # (N, 3)
    velocity: np.ndarray  # (N, 3)
    d: np.ndarray
    dhat: np.ndarray
    rhohat: np.ndarray
    L: np.ndarray
    scenario: PaperScenario
    stop_reason: str | None = None  # why the run ended early (None: it ran its duration)


def _law_at_true_state(sc: PaperScenario, xi: np.ndarray, v: np.ndarray) -> LawTerms:
    """Law terms from the exact continuous measurements (q, Q, W = V/d) at a state."""
    f = features_at(sc.points_ned, xi, np.eye(3))
    d = -xi[2]
    W = v / d
    return compute_law(sc.gains, image_error(f.q, sc.q_star_A, np.eye(3)), W, f.Q, E3, None, sc.Q0_inv)


def _lyapunov_row(sc: PaperScenario, xi: np.ndarray, v: np.ndarray, dhat: float, rhohat: float) -> float:
    terms = _law_at_true_state(sc, xi, v)
    return lyapunov(sc.gains, terms, rhohat, dhat / (-xi[2]))


def simulate(sc: PaperScenario) -> PaperRun:
    if sc.flow not in FLOWS:
        raise ValueError(f"flow must be one of {FLOWS}, got {sc.flow!r}")
    if sc.flow == "exact":
        return _simulate_continuous(sc)
    return _simulate_sampled(sc)


def _simulate_sampled(sc: PaperScenario) -> PaperRun:
    frame_dt = 1.0 / sc.camera_rate_hz
    sub = max(1, round(frame_dt / sc.substep_s))
    h = frame_dt / sub
    out_every = sc.output_period_s
    n_frames = int(np.ceil(sc.duration_s / frame_dt - 1e-9))

    xi = np.asarray(sc.initial_position_m, float).copy()
    v = np.asarray(sc.initial_velocity_m_s, float).copy()
    state = AdaptiveState(dhat=sc.dhat0_m, rhohat=sc.rhohat0)
    prev = None
    # Rows are recorded at multiples of the output period that fall inside each frame.
    rows_t, rows_x, rows_v, rows_dh, rows_rh = [], [], [], [], []
    next_out = 0.0
    tau = np.arange(sub + 1) * h
    stop_reason = None
    for k in range(n_frames):
        t_k = k * frame_dt
        try:
            f, pos_t, vel_t, dhat_t, rhohat_t = _advance_frame(sc, prev, xi, v, state, tau, h, frame_dt)
        except CoreError as exc:
            # The loop has left the region where the law is defined (targets coalescing far
            # away, a non-finite state after divergence): end the run and say why.
            stop_reason = f"t = {t_k:.2f} s: {exc}"
            break
        prev = f
        # record outputs inside [t_k, t_k + frame_dt)
        while next_out < t_k + frame_dt - 1e-12 and next_out <= sc.duration_s + 1e-9:
            j = int(round((next_out - t_k) / h))
            rows_t.append(next_out)
            rows_x.append(pos_t[j])
            rows_v.append(vel_t[j])
            rows_dh.append(dhat_t[j])
            rows_rh.append(rhohat_t[j])
            next_out = round(next_out + out_every, 9)
        xi, v = pos_t[-1].copy(), vel_t[-1].copy()
        state = AdaptiveState(dhat=float(dhat_t[-1]), rhohat=float(rhohat_t[-1]))
        if xi[2] >= 0:
            stop_reason = f"t = {t_k:.2f} s: the vehicle reached the target plane"
            break
    if stop_reason is None and next_out <= sc.duration_s + 1e-9:
        rows_t.append(next_out)
        rows_x.append(xi)
        rows_v.append(v)
        rows_dh.append(state.dhat)
        rows_rh.append(state.rhohat)
    return _finish(sc, rows_t, rows_x, rows_v, rows_dh, rows_rh, stop_reason)


def _advance_frame(sc: PaperScenario, prev, xi, v, state: AdaptiveState, tau, h, frame_dt):
    """One camera period: sample the camera, hold its outputs, integrate the continuous law."""
    f = features_at(sc.points_ned, xi, np.eye(3))
    if prev is None:
        # Before a second frame there is nothing to difference: the vehicle starts at rest
        # in the paper's run, so the held flow is the exact initial W.
        W = v / (-xi[2])
    else:
        W = flow_body(prev.q, prev.Q, f.q, f.Q, np.zeros(3), frame_dt, literal=sc.flow == "literal").W_body
    terms = compute_law(sc.gains, image_error(f.q, sc.q_star_A, np.eye(3)), W, f.Q, E3, None, sc.Q0_inv)
    U = terms.U
    r1 = -sc.gains.lam * float(U @ terms.eps)
    with np.errstate(over="ignore", invalid="ignore"):
        dhat_t = state.dhat * np.exp(-float(W @ E3) * tau)
        rhohat_t = state.rhohat + r1 * tau
        g = rhohat_t * dhat_t  # acceleration = g(t) U  (F/m)
        G1 = np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * h)])
        G2 = np.concatenate([[0.0], np.cumsum(0.5 * (G1[1:] + G1[:-1]) * h)])
        vel_t = v[None, :] + G1[:, None] * U[None, :]
        pos_t = xi[None, :] + tau[:, None] * v[None, :] + G2[:, None] * U[None, :]
    if not (np.isfinite(pos_t).all() and np.isfinite(vel_t).all() and np.isfinite(g).all()):
        raise NonFiniteInput("the closed loop diverged: the state is no longer finite")
    return f, pos_t, vel_t, dhat_t, rhohat_t


def _simulate_continuous(sc: PaperScenario) -> PaperRun:
    """Exact continuous W: the closed loop as one ODE, integrated by scipy's RK45."""

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        xi, v, dhat, rhohat = y[0:3], y[3:6], y[6], y[7]
        terms = _law_at_true_state(sc, xi, v)
        W = v / (-xi[2])
        acc = rhohat * dhat * terms.U
        return np.concatenate([v, acc, [-dhat * float(W @ E3)], [-sc.gains.lam * float(terms.U @ terms.eps)]])

    y0 = np.concatenate([sc.initial_position_m, sc.initial_velocity_m_s, [sc.dhat0_m, sc.rhohat0]])
    n_out = int(np.floor(sc.duration_s / sc.output_period_s + 1e-9)) + 1
    t_eval = np.arange(n_out) * sc.output_period_s
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), y0, t_eval=t_eval, rtol=1e-9, atol=1e-11, max_step=0.05)
    if not sol.success:
        raise RuntimeError(f"integration failed: {sol.message}")
    y = sol.y.T
    return _finish(sc, list(sol.t), list(y[:, 0:3]), list(y[:, 3:6]), list(y[:, 6]), list(y[:, 7]))


def _finish(sc, ts, xs, vs, dhs, rhs_, stop_reason: str | None = None) -> PaperRun:
    t = np.asarray(ts, float)
    pos = np.asarray(xs, float)
    vel = np.asarray(vs, float)
    dhat = np.asarray(dhs, float)
    rhohat = np.asarray(rhs_, float)
    L = np.array([_lyapunov_row(sc, pos[i], vel[i], dhat[i], rhohat[i]) for i in range(len(t))])
    return PaperRun(
        t=t, position=pos, velocity=vel, d=-pos[:, 2], dhat=dhat, rhohat=rhohat, L=L,
        scenario=sc, stop_reason=stop_reason,
    )


# ------------------------------------------------------------------------------ scoring


def summarize(run: PaperRun, goal_ned: np.ndarray) -> dict:
    e = run.position - np.asarray(goal_ned, float)[None, :]
    axes = "xyz"
    summary: dict = {
        "duration_s": float(run.t[-1]),
        "flow": run.scenario.flow,
        "law": run.scenario.gains.law,
        "completed": run.stop_reason is None,
        "stop_reason": run.stop_reason,
    }
    for i, ax in enumerate(axes):
        summary[f"settling_time_{ax}_2pct_s"] = settling_time(run.t, e[:, i], 0.02)
        summary[f"settling_time_{ax}_5pct_s"] = settling_time(run.t, e[:, i], 0.05)
    norm = np.linalg.norm(e, axis=1)
    summary["settling_time_5pct_s"] = settling_time(run.t, norm, 0.05)
    summary["overshoot_x_percent"] = overshoot_percent(e[:, 0])
    summary["overshoot_y_percent"] = overshoot_percent(e[:, 1])
    dz0 = e[0, 2]
    toward = -np.sign(dz0) * (run.position[:, 2] - run.position[0, 2])  # > 0: towards the goal
    summary["initial_z_excursion_away_m"] = float(max(0.0, -np.min(toward)) if dz0 != 0 else 0.0)
    summary["rhohat_final"] = float(run.rhohat[-1])
    summary["rho_true"] = float(run.d[0] / run.dhat[0])
    summary["dhat_over_d_start"] = float(run.dhat[0] / run.d[0])
    summary["dhat_over_d_end"] = float(run.dhat[-1] / run.d[-1])
    dL = np.diff(run.L)
    scale = max(float(np.max(np.abs(run.L))), 1e-12)
    summary["L_initial"] = float(run.L[0])
    summary["L_final"] = float(run.L[-1])
    summary["L_max_increase"] = float(max(0.0, np.max(dL))) if len(dL) else 0.0
    summary["L_non_increasing"] = bool(np.all(dL <= 1e-9 * scale))
    summary["min_depth_m"] = float(np.min(run.d))
    summary["max_depth_m"] = float(np.max(run.d))
    summary["final_position_error_m"] = float(norm[-1])
    return summary
