"""The IMU-driven flow filter against the exact W = V/d of closed-form trajectories: noise-free
convergence, 1 px of centroid noise with 80 ms of latency against the differenced and
low-passed W, late frames replayed exactly, and the degenerate cases (frame gaps, IMU
dropouts, no IMU, hover without excitation, stale frames, the depth band, bad numbers)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import flow_estimator as fe
from companion.core.errors import CoreError, NonFiniteInput
from companion.core.features import E3, rays_to_features
from companion.core.flow import LowPassState, flow_inertial, low_pass
from companion.core.quaternion import quat_from_euler, quat_to_matrix
from tests.core.flow_trajectory import GRAVITY, PIXEL_RAD, Sinusoids, hover, noisy_rays

IMU_DT = 0.01  # HIGHRES_IMU at 100 Hz
FRAME_EVERY = 4  # a frame every 4th IMU sample: 25 Hz, as the default camera
PARAMS = fe.FlowFilterParams()
MOVING = Sinusoids()  # |W| up to ~0.45 1/s, d between 1.1 and 2.9 m
PEAK_W = 0.45


@dataclass(frozen=True)
class Run:
    t_frames: np.ndarray  # exposure times of the frames that gave an estimate
    W_filter: np.ndarray  # (n, 3) the filter's W_A at each exposure
    W_diff: np.ndarray  # (n, 3) differenced (inertial form) and low-passed, NaN on the first
    W_true: np.ndarray  # (n, 3)
    state: fe.FlowFilterState

    def rms(self, which: np.ndarray, after_s: float) -> float:
        keep = self.t_frames >= after_s
        return float(np.sqrt(np.mean(np.sum((which[keep] - self.W_true[keep]) ** 2, axis=1))))


def fly(traj, duration_s: float = 12.0, noise_px: float = 0.0, latency_s: float = 0.0,
        seed: int = 0, params: fe.FlowFilterParams = PARAMS, depth_guess_m: float | None = None,
        imu_ok=lambda t: True, frame_ok=lambda t: True, lowpass_hz: float = 5.0,
        rotate_world: np.ndarray | None = None) -> Run:
    """Feed IMU samples and frames in arrival order (a frame arrives latency_s after its
    exposure); rotate_world turns the inertial frame about e3 (R -> Rz R)."""
    rng = np.random.default_rng(seed)
    Rz = np.eye(3) if rotate_world is None else rotate_world
    state = fe.initial_state(depth_guess_m or -traj.position(0.0)[2])
    n = round(duration_s / IMU_DT)
    imu_times = [k * IMU_DT for k in range(n)]
    events = [(t, 0, t) for t in imu_times if imu_ok(t)]
    events += [(t + latency_s, 1, t) for t in imu_times[FRAME_EVERY::FRAME_EVERY]
               if frame_ok(t) and t + latency_s < duration_s]
    events.sort()
    out_t, out_f, out_d, out_true = [], [], [], []
    prev, lp = None, LowPassState()
    for _, kind, t in events:
        R = Rz @ traj.attitude(t)
        if kind == 0:
            state = fe.add_imu(state, params, t, R, traj.specific_force_body(t))
            continue
        rays = traj.rays(t)
        if noise_px:
            rays = noisy_rays(rays, noise_px * PIXEL_RAD, rng)
        f = rays_to_features(rays, R.T @ E3)
        state, est = fe.add_frame(state, params, t, f.q, f.Q, R, len(rays))
        W_d = np.full(3, np.nan)
        if prev is not None and t - prev[3] <= 0.5:
            d = flow_inertial(prev[0], prev[1], prev[2], f.q, R, f.Q, t - prev[3], t_curr=t)
            lp, W_d = low_pass(lp, lowpass_hz, d.W_A, d.t_s)
        prev = (f.q, R, f.Q, t)
        out_t.append(t)
        out_f.append(est.W_A)
        out_d.append(W_d)
        out_true.append(Rz @ traj.flow_ned(t))
    return Run(np.array(out_t), np.array(out_f), np.array(out_d), np.array(out_true), state)


def rho_of(state: fe.FlowFilterState) -> float:
    return float(state.anchor.x[fe.IR])


# ---------------------------------------------------------------------- accuracy


def test_noise_free_it_converges_to_the_exact_flow():
    # From rest (W prior 0 while the truth moves) with the right depth guess.
    run = fly(MOVING)
    keep = run.t_frames >= 2.0
    # The model is exact but for Q_A taken at the midpoint of each 40 ms step (second order
    # in the frame period) and the filter's process noise: within 2 % of the peak flow
    # (measured 1 %).
    assert np.abs(run.W_filter[keep] - run.W_true[keep]).max() < 0.02 * PEAK_W


def test_noise_free_it_finds_the_depth_from_the_acceleration():
    # A depth guess 50 % high: d is observable only through A rho, so it is learnt over the
    # flight (the filter assumes 1 px of noise, hence not at once) and W with it.
    run = fly(MOVING, duration_s=20.0, depth_guess_m=1.5 * -MOVING.position(0.0)[2])
    d_true = -MOVING.position(run.t_frames[-1])[2]
    assert rho_of(run.state) * d_true == pytest.approx(1.0, abs=0.05)  # measured 3 %
    err = np.abs(run.W_filter - run.W_true).max(axis=1)
    early, late = err[(run.t_frames >= 2) & (run.t_frames < 6)], err[run.t_frames >= 16]
    assert late.max() < 0.5 * early.max()  # measured 0.26 1/s -> 0.009 1/s
    assert late.max() < 0.03 * PEAK_W


def test_with_one_pixel_of_noise_and_80_ms_latency_it_beats_differencing():
    run = fly(MOVING, duration_s=20.0, noise_px=1.0, latency_s=0.08, seed=3)
    filt, diff = run.rms(run.W_filter, 3.0), run.rms(run.W_diff, 3.0)
    # Measured: filter 0.04 1/s, differenced + 5 Hz low-pass 0.46 1/s (its depth component
    # divides the noise by Q's small depth eigenvalue). "Well below": a third at most.
    assert filt < diff / 3.0, (filt, diff)
    assert filt < 0.15 * PEAK_W


def test_a_late_frame_is_applied_at_its_exposure_time_exactly():
    # The IMU samples that arrived between the exposure and the frame are replayed, so the
    # estimate is the same, to rounding, as with a camera without latency.
    on_time = fly(MOVING, duration_s=4.0, noise_px=1.0, seed=1)
    late = fly(MOVING, duration_s=4.0, noise_px=1.0, seed=1, latency_s=0.08)
    n = len(late.t_frames)
    np.testing.assert_allclose(late.W_filter, on_time.W_filter[:n], rtol=0, atol=1e-12)


def test_the_prediction_replays_the_imu_up_to_now():
    t_now = 6.0
    run = fly(MOVING, duration_s=t_now + IMU_DT, latency_s=0.08)
    est = fe.predict(run.state, PARAMS, t_now)
    assert est.t_s == t_now and run.t_frames[-1] < t_now - 0.05
    np.testing.assert_allclose(est.W_A, MOVING.flow_ned(t_now), atol=0.02 * PEAK_W)
    with pytest.raises(fe.StaleFrame):
        fe.predict(run.state, PARAMS, run.t_frames[-1] - 0.01)


# ------------------------------------------------------------------- degenerate cases


def test_a_frame_gap_longer_than_allowed_restarts_from_the_next_frame():
    def frame_ok(t):
        return not 5.0 <= t < 6.0

    run = fly(MOVING, frame_ok=frame_ok)
    after = run.t_frames >= 7.0  # a second to converge again
    assert np.abs(run.W_filter[after] - run.W_true[after]).max() < 0.02 * PEAK_W
    assert np.all(np.isfinite(run.W_filter))


def test_an_imu_dropout_degrades_to_the_frames_and_recovers():
    def imu_ok(t):
        return not 5.0 <= t < 5.3

    run = fly(MOVING, imu_ok=imu_ok)
    during = (run.t_frames >= 5.0) & (run.t_frames < 5.3)
    after = run.t_frames >= 6.5
    # Without A the flow's change over 0.3 s (A rho up to ~0.9 1/s^2, so up to ~0.27 1/s)
    # is left to the frames alone (measured 0.066 1/s at worst).
    assert np.abs(run.W_filter[during] - run.W_true[during]).max() < 0.2 * PEAK_W
    assert np.abs(run.W_filter[after] - run.W_true[after]).max() < 0.02 * PEAK_W


def test_without_any_imu_it_is_a_frame_only_filter():
    run = fly(MOVING, imu_ok=lambda t: False, noise_px=1.0, latency_s=0.08, seed=5)
    # Worse than with the IMU, still better than differencing the same noisy frames.
    assert run.rms(run.W_filter, 3.0) < run.rms(run.W_diff, 3.0)


def test_hovering_without_excitation_stays_at_rest_with_the_prior_depth():
    run = fly(hover(2.0), duration_s=10.0, noise_px=1.0, latency_s=0.08, seed=2)
    # 1 px of noise: the filter's W stays near rest, well below the differenced W's noise
    # (measured 0.04 against 0.5 1/s).
    assert run.rms(run.W_filter, 1.0) < run.rms(run.W_diff, 1.0) / 3.0
    # No acceleration, no information on d: rho stays near its prior (1/2 m).
    assert rho_of(run.state) * 2.0 == pytest.approx(1.0, abs=0.1)
    assert run.state.rho_resets == 0


def test_a_frame_older_than_the_history_or_the_newest_frame_is_refused():
    run = fly(MOVING, duration_s=2.0)
    state, t_last = run.state, run.t_frames[-1]
    f = MOVING.features(t_last)
    with pytest.raises(fe.StaleFrame, match="not newer"):
        fe.add_frame(state, PARAMS, t_last, f.q, f.Q, MOVING.attitude(t_last), 4)
    # A second of IMU without frames: the record keeps history_s; the anchor moves with it.
    for k in range(1, 101):
        t = t_last + k * IMU_DT
        state = fe.add_imu(state, PARAMS, t, MOVING.attitude(t), MOVING.specific_force_body(t))
    assert state.imu[-1].t_s - state.imu[0].t_s <= PARAMS.history_s + IMU_DT
    t_old = t_last + 0.3  # newer than the last frame, older than the record
    f = MOVING.features(t_old)
    with pytest.raises(fe.StaleFrame):
        fe.add_frame(state, PARAMS, t_old, f.q, f.Q, MOVING.attitude(t_old), 4)


def test_a_depth_estimate_outside_the_band_is_reset_to_the_prior():
    narrow = replace(PARAMS, depth_band_m=(1.9, 2.1))  # the flight spans 1.1-2.9 m
    run = fly(MOVING, params=narrow, depth_guess_m=2.0)
    assert run.state.rho_resets > 0
    assert 1 / 2.1 <= rho_of(run.state) <= 1 / 1.9


def test_bad_numbers_are_refused_in_words():
    state = fe.initial_state(2.0)
    with pytest.raises(NonFiniteInput, match="IMU sample"):
        fe.add_imu(state, PARAMS, 0.0, np.eye(3), np.array([0.0, np.nan, -9.8]))
    with pytest.raises(NonFiniteInput, match="frame features"), np.errstate(invalid="ignore"):
        fe.add_frame(state, PARAMS, 0.0, np.array([0, 0, np.inf]), np.eye(3), np.eye(3), 4)
    with pytest.raises(CoreError, match="depth guess"):
        fe.initial_state(0.0)
    with pytest.raises(CoreError, match="ray_noise_rad"):
        fe.FlowFilterParams(ray_noise_rad=-1.0)
    with pytest.raises(CoreError, match="depth band"):
        fe.FlowFilterParams(depth_band_m=(2.0, 1.0))


def test_the_clock_going_back_restarts_the_imu_record():
    state = fe.initial_state(2.0)
    f_hover = np.array([0.0, 0.0, -GRAVITY])
    for k in range(100):
        state = fe.add_imu(state, PARAMS, 100.0 + k * IMU_DT, np.eye(3), f_hover)
    state = fe.add_imu(state, PARAMS, 1.0, np.eye(3), f_hover)  # an autopilot reboot
    assert [r.t_s for r in state.imu] == [1.0]


# ----------------------------------------------------------------------- identities


@settings(max_examples=15, deadline=None)
@given(height=st.floats(0.8, 6.0), yaw=st.floats(-3.0, 3.0), roll=st.floats(-0.2, 0.2),
       pitch=st.floats(-0.2, 0.2))
def test_no_motion_stays_exactly_at_rest(height, yaw, roll, pitch):
    R = quat_to_matrix(quat_from_euler(roll, pitch, yaw))
    f_sp = R.T @ (-GRAVITY * E3)  # at rest the accelerometer reads -g along the floor normal
    traj = hover(height, yaw)
    rays = traj.rays(0.0) @ traj.attitude(0.0) @ R  # the same targets seen with this tilt
    feats = rays_to_features(rays, R.T @ E3)
    state = fe.initial_state(height)
    for k in range(60):
        t = k * IMU_DT
        state = fe.add_imu(state, PARAMS, t, R, f_sp)
        if k % FRAME_EVERY == 2:
            state, est = fe.add_frame(state, PARAMS, t, feats.q, feats.Q, R, 4)
            # rounding only: R f + g e3 is zero to ~1e-15 m/s^2
            assert np.abs(est.W_A).max() < 1e-9
            assert est.rho == pytest.approx(1.0 / height, rel=1e-9)


@settings(max_examples=10, deadline=None)
@given(psi=st.floats(-np.pi, np.pi))
def test_turning_the_world_about_the_vertical_turns_the_estimate(psi):
    # The model is invariant under rotations about e3 (the floor stays the floor) and the
    # filter's noise is isotropic in x-y: W_A turns with the world, rho does not change.
    c, s = np.cos(psi), np.sin(psi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    base = fly(MOVING, duration_s=1.0, noise_px=1.0, seed=4)
    turned = fly(MOVING, duration_s=1.0, noise_px=1.0, seed=4, rotate_world=Rz)
    np.testing.assert_allclose(turned.W_filter, base.W_filter @ Rz.T, atol=1e-9)
    assert rho_of(turned.state) == pytest.approx(rho_of(base.state), rel=1e-9)


def test_a_stall_of_seconds_with_neither_imu_nor_frames_restarts_cleanly():
    """A process stalled for 4 s (nothing arrives, then everything resumes): the last state
    must not be carried open-loop across the stall. W' = A rho + W W_z grows without bound
    in finite time (1 / W_z: hitting the floor at the last descent rate), so carrying it
    overflowed; the filter restarts from the next frame instead, finite and converging."""
    def alive(t):
        return not 9.8 <= t < 13.8  # stalls descending fastest (W_z 0.45 1/s at 10 s)

    with np.errstate(over="raise", invalid="raise"):
        run = fly(MOVING, duration_s=18.0, imu_ok=alive, frame_ok=alive)
    assert np.all(np.isfinite(run.W_filter))
    # A fresh start, its depth prior the first guess (the depth has since changed): within
    # the tolerance of a start with a wrong depth guess 2 s on (measured 0.011 1/s at worst)
    after = run.t_frames >= 15.8
    assert np.abs(run.W_filter[after] - run.W_true[after]).max() < 0.03 * PEAK_W
