"""The servo's `flow_estimator` option: "differenced" leaves the servo as it was (no filter
state, IMU samples change nothing without the identification), "imu" feeds the flow filter
from the IMU samples and flies the law on its W at each frame's exposure time, or, with
`predict_to_arrival`, on the feature and W replayed to the frame's arrival."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from companion.config import CONFIG_DIR
from companion.core import features as feat
from companion.core import law
from companion.core.actuation import ActuationLimits
from companion.core.errors import CoreError
from companion.core.servo import Engage, FrameInput, ImuSample, ServoTask
from companion.service.config import load_companion_config
from companion.service.state_machine import SetpointKind
from tests.core.flow_trajectory import PIXEL_RAD, POINTS, Sinusoids, noisy_rays

CFG = load_companion_config(CONFIG_DIR / "companion_default.toml")
MOVING = Sinusoids()


def _task(**changes) -> ServoTask:
    base = dict(gains=law.Gains.from_config(CFG.gains),
                goal=feat.goal_feature(POINTS, np.array([0.0, 0.0, -1.0])), mass_kg=1.0,
                limits=ActuationLimits.from_config(CFG.limits),
                dhat0_m=-MOVING.position(0.0)[2], rhohat0=1.0, rhohat_bounds=(0.1, 10.0))
    return ServoTask(**{**base, **changes})


def _frames(task: ServoTask, duration_s: float, latency_s: float, noise_px: float, seed: int):
    """Fly the servo along MOVING (IMU at 100 Hz, frames at 25 Hz arriving latency_s after
    their exposure): per frame, (its arrival time, its exposure time, R there, the servo's
    state after it, its outcome)."""
    rng = np.random.default_rng(seed)
    state, _ = task.step(task.initial_state(), Engage(0.0, 0.0))
    n = round(duration_s / 0.01)
    events = [(k * 0.01, 0, k * 0.01) for k in range(n)]
    events += [(k * 0.01 + latency_s, 1, k * 0.01) for k in range(4, n, 4)]
    for t_event, kind, t in sorted(events):
        R = MOVING.attitude(t)
        if kind == 0:
            state, _ = task.step(state, ImuSample(t, R, MOVING.specific_force_body(t)))
            continue
        rays = noisy_rays(MOVING.rays(t), noise_px * PIXEL_RAD, rng)
        state, out = task.step(state, FrameInput(t, rays, R, np.zeros(3), True, 0.5))
        yield t_event, t, R, state, out


def _flight_errors(task: ServoTask, duration_s: float = 12.0, latency_s: float = 0.08,
                   noise_px: float = 1.0, seed: int = 0) -> np.ndarray:
    """The frames' W_body minus the exact body-frame V/d, from 3 s on."""
    return np.array([out.record.W_body - R.T @ MOVING.flow_ned(t)
                     for _, t, R, _, out in _frames(task, duration_s, latency_s, noise_px, seed)
                     if t >= 3.0])


def test_an_unknown_flow_estimator_is_refused():
    with pytest.raises(CoreError, match="flow estimator"):
        _task(flow_estimator="kalman")


def test_the_differenced_default_keeps_no_filter_and_ignores_imu_samples():
    task = _task(flow_lowpass_hz=5.0)
    assert not task.needs_imu
    state = task.initial_state()
    assert state.flow_filter is None
    after, _ = task.step(state, ImuSample(0.1, np.eye(3), np.array([0.0, 0.0, -9.8])))
    assert pickle.dumps(after) == pickle.dumps(state)


@pytest.mark.parametrize("lowpass_hz", [0.0, 5.0])
def test_the_imu_estimator_gives_the_law_a_better_w_under_noise_and_latency(lowpass_hz):
    imu = _task(flow_estimator="imu", flow_lowpass_hz=lowpass_hz)  # the low-pass filters it too
    rms_imu = np.sqrt(np.mean(np.sum(_flight_errors(imu) ** 2, 1)))
    rms_diff = np.sqrt(np.mean(np.sum(_flight_errors(_task(flow_lowpass_hz=5.0)) ** 2, 1)))
    # 1 px centroid noise, 80 ms latency (measured 0.049 and, low-passed, 0.037 against 0.46
    # 1/s, as the filter's own tests on the same trajectory): "well below" is a third at most.
    assert rms_imu < rms_diff / 3.0, (rms_imu, rms_diff)


def test_a_bad_imu_sample_is_left_out_and_engaging_restarts_the_filter():
    task = _task(flow_estimator="imu")
    state, _ = task.step(task.initial_state(), Engage(0.0, 0.0))
    f_hover = np.array([0.0, 0.0, -9.80665])
    state, _ = task.step(state, ImuSample(0.01, np.eye(3), f_hover))
    bad, _ = task.step(state, ImuSample(0.02, np.eye(3), np.array([np.nan, 0.0, -9.8])))
    assert pickle.dumps(bad.flow_filter) == pickle.dumps(state.flow_filter)
    rays = MOVING.rays(0.02)
    state, out = task.step(state, FrameInput(0.02, rays, MOVING.attitude(0.02), np.zeros(3),
                                             True, 0.5))
    assert state.flow_filter.t_frame == 0.02 and out.record.W_body is not None
    state, _ = task.step(state, Engage(0.03, 0.0))
    assert state.flow_filter.anchor is None  # no frame since engaging
    assert [r.t_s for r in state.flow_filter.imu] == [0.01]  # the IMU record is kept


def test_the_companion_feeds_the_filter_every_airborne_imu_sample():
    from dataclasses import replace

    from companion.service.control_loop import ControlLoop, LoopSettings

    cfg = CFG.model_copy(update={"estimator": CFG.estimator.model_copy(
        update={"flow_estimator": "imu", "flow_filter_ray_noise_rad": 0.002})})
    settings = replace(LoopSettings.from_config(cfg), hover_estimator=None)
    loop = ControlLoop(settings)
    assert loop.task.needs_imu and loop.task.flow_filter.ray_noise_rad == 0.002
    loop.on_attitude(0.0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    loop.on_attitude(1.0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    loop.tick(0.1, SetpointKind.NEUTRAL, landed=False)  # a thrust in effect
    # airborne, not engaged: the filter's record must cover the exposure before engaging
    loop.on_imu(0.5, -9.8, airborne=True, engaged=False, specific_force_xy=(0.0, 0.0))
    assert [r.t_s for r in loop.state.flow_filter.imu] == [0.5]
    loop.on_imu(0.6, -9.8, airborne=False, engaged=False, specific_force_xy=(0.0, 0.0))
    assert [r.t_s for r in loop.state.flow_filter.imu] == [0.5]  # on the ground: not


def _arrival_errors(task: ServoTask, latency_s: float = 0.08, noise_px: float = 0.0,
                    duration_s: float = 8.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(W_body minus the exact flow, the law's delta minus the exact image error), both at
    the time each frame arrives (its exposure + latency, the newest IMU sample then), in the
    exposure's body frame, from 3 s on, while the IMU still runs."""
    w_err, d_err = [], []
    last_imu = round(duration_s / 0.01) * 0.01 - 0.01
    for t_event, t, R, state, out in _frames(task, duration_s, latency_s, noise_px, seed):
        if t < 3.0 or t_event > last_imu:
            continue
        t_now = state.flow_filter.imu[-1].t_s
        assert t_now == pytest.approx(t_event, abs=1e-9)
        q_A_now = MOVING.attitude(t_now) @ MOVING.rays(t_now).sum(axis=0)
        w_err.append(out.record.W_body - R.T @ MOVING.flow_ned(t_now))
        d_err.append(out.record.terms.delta - R.T @ (q_A_now - task.goal.q_star_A))
    return np.array(w_err), np.array(d_err)


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))))


def test_replayed_to_arrival_the_law_sees_the_flow_and_the_feature_as_they_are_now():
    replayed = _task(flow_estimator="imu", predict_to_arrival=True)
    at_exposure = _task(flow_estimator="imu")
    w_now, d_now = _arrival_errors(replayed)
    w_then, d_then = _arrival_errors(at_exposure)
    # Without noise the replay is exact up to the filter's Q_A held over the 80 ms (q' =
    # -Q_A W with Q_A of the frame) and its own W error: the feature moves |q'| ~ 1 /s on
    # this trajectory, so the exposure's delta lags by ~0.09 (measured 0.092); the replay
    # must remove nine tenths of it at least (measured 0.0016).
    assert _rms(d_now) < _rms(d_then) / 10.0, (_rms(d_now), _rms(d_then))
    # W changes by W' * 80 ms (|W'| ~ 0.5 /s^2 here, measured 0.038 1/s of lag): replayed
    # through the accelerometer that lag is gone to the filter's own error (measured 0.003);
    # a fifth at most.
    assert _rms(w_now) < _rms(w_then) / 5.0, (_rms(w_now), _rms(w_then))


def test_replaying_to_arrival_keeps_the_filter_accurate_under_noise():
    replayed = _task(flow_estimator="imu", predict_to_arrival=True, flow_lowpass_hz=5.0)
    at_exposure = _task(flow_estimator="imu", flow_lowpass_hz=5.0)
    w_now, d_now = _arrival_errors(replayed, noise_px=1.0)
    w_then, d_then = _arrival_errors(at_exposure, noise_px=1.0)
    # 1 px of noise on 4 rays is 0.008 on q; the replay adds the 80 ms prediction's spread,
    # small because the filter's W drives it (measured: delta 0.019 against the exposure's
    # 0.094, W 0.031 against 0.055 1/s): the latency's lag, not the noise, dominates the
    # exposure's error, so the replay must at least halve delta's and cut W's by a fifth.
    assert _rms(d_now) < _rms(d_then) / 2.0, (_rms(d_now), _rms(d_then))
    assert _rms(w_now) < 0.8 * _rms(w_then), (_rms(w_now), _rms(w_then))


def test_without_a_newer_imu_sample_the_law_acts_on_the_frame_as_exposed():
    task = _task(flow_estimator="imu", predict_to_arrival=True)
    plain = _task(flow_estimator="imu")
    outs = []
    for t in (task, plain):
        state, _ = t.step(t.initial_state(), Engage(0.0, 0.0))
        for k in range(1, 6):  # IMU only up to each frame's exposure: nothing to replay
            tk = 0.04 * k
            state, _ = t.step(state, ImuSample(tk, MOVING.attitude(tk),
                                               MOVING.specific_force_body(tk)))
            state, out = t.step(state, FrameInput(tk, MOVING.rays(tk), MOVING.attitude(tk),
                                                  np.zeros(3), True, 0.5))
        outs.append(out.record)
    np.testing.assert_array_equal(outs[0].terms.delta, outs[1].terms.delta)
    np.testing.assert_array_equal(outs[0].W_body, outs[1].W_body)
