"""The servo's `flow_estimator` option: "differenced" leaves the servo as it was (no filter
state, IMU samples change nothing without the identification), "imu" feeds the flow filter
from the IMU samples and flies the law on its W at each frame's exposure time."""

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


def _flight_errors(task: ServoTask, duration_s: float = 12.0, latency_s: float = 0.08,
                   noise_px: float = 1.0, seed: int = 0) -> np.ndarray:
    """The frames' W_body minus the exact body-frame V/d, from 3 s on."""
    rng = np.random.default_rng(seed)
    state, _ = task.step(task.initial_state(), Engage(0.0, 0.0))
    n = round(duration_s / 0.01)
    events = [(k * 0.01, 0, k * 0.01) for k in range(n)]
    events += [(k * 0.01 + latency_s, 1, k * 0.01) for k in range(4, n, 4)]
    errors = []
    for _, kind, t in sorted(events):
        R = MOVING.attitude(t)
        if kind == 0:
            state, _ = task.step(state, ImuSample(t, R, MOVING.specific_force_body(t)))
            continue
        rays = noisy_rays(MOVING.rays(t), noise_px * PIXEL_RAD, rng)
        state, out = task.step(state, FrameInput(t, rays, R, np.zeros(3), True, 0.5))
        if t >= 3.0:
            errors.append(out.record.W_body - R.T @ MOVING.flow_ned(t))
    return np.array(errors)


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
