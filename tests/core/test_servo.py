"""The servo task: pure steps (the given state is never changed, the same step gives the same
result), the first frame's rest assumption, the held thrust vector, engage, faults in words."""

from __future__ import annotations

import copy
import math
import pickle
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR
from companion.core import features as feat
from companion.core import law
from companion.core.actuation import ActuationLimits, thrust_vector_to_attitude
from companion.core.braking import (
    BRAKE_FORCE_RATIO,
    BRAKE_TIME_CONSTANT_S,
    FAILSAFE_THRUST_RATE_PER_S,
    braking_thrust,
)
from companion.core.errors import CoreError
from companion.core.faults import FaultKind
from companion.core.features import true_rays_body
from companion.core.servo import (
    Engage,
    FrameInput,
    ServoTask,
    SetpointMode,
    SetpointTick,
)
from companion.core.thrust_model import GRAVITY, thrust_to_newtons
from companion.service.config import load_companion_config

CFG = load_companion_config(CONFIG_DIR / "companion_default.toml")
PTS = CFG.targets.points_inertial()
HOVER = 0.5


def _task(**changes) -> ServoTask:
    base = dict(gains=law.Gains.from_config(CFG.gains),
                goal=feat.goal_feature(PTS, np.array([0.0, 0.0, -1.0])), mass_kg=1.0,
                limits=ActuationLimits.from_config(CFG.limits), dhat0_m=2.0, rhohat0=1.0,
                rhohat_bounds=(0.1, 10.0))
    return ServoTask(**{**base, **changes})


def _frame(t: float, pos, engaged: bool = True) -> FrameInput:
    return FrameInput(t, true_rays_body(PTS, np.asarray(pos, float), np.eye(3)), np.eye(3),
                      np.zeros(3), engaged, HOVER)


def _tick(t: float, mode: SetpointMode = SetpointMode.CONTROL, landed=False) -> SetpointTick:
    return SetpointTick(t, mode, landed, HOVER, 0.0)


def _engaged(task: ServoTask, t: float = 0.0):
    state, _ = task.step(task.initial_state(), Engage(t, 0.3))
    return state


coord = st.floats(-1.5, 1.5)
height = st.floats(-4.0, -0.8)


@settings(max_examples=40, deadline=None)
@given(x=coord, y=coord, z=height, vx=st.floats(-1, 1), vz=st.floats(-1, 1))
def test_steps_are_pure(x, y, z, vx, vz):
    task = _task(flow_lowpass_hz=3.0)
    state = _engaged(task)
    state, _ = task.step(state, _frame(0.00, [x, y, z]))
    inputs = [_tick(0.01), _frame(0.04, [x + 0.04 * vx, y, z + 0.04 * vz]), _tick(0.05)]
    for x_in in inputs:
        before = copy.deepcopy(state)
        s1, out1 = task.step(state, x_in)
        s2, out2 = task.step(state, x_in)
        # nothing given was changed, arrays included; the same step, the same result (bits)
        assert pickle.dumps(state) == pickle.dumps(before)
        assert pickle.dumps((s1, out1)) == pickle.dumps((s2, out2))
        state = s1


def test_the_first_frame_assumes_rest_and_its_vector_is_held():
    task = _task()
    state, out = task.step(_engaged(task), _frame(0.0, [0.5, 0.2, -2.0]))
    assert out.targets_visible and out.fault is None
    np.testing.assert_array_equal(out.record.W_body, np.zeros(3))  # the paper's start
    assert state.held_thrust_ned is out.record.command.thrust_ned
    state, tick = task.step(state, _tick(0.01))
    # Unsaturated: the frame's own command is what re-deriving the held vector gives.
    derived = thrust_vector_to_attitude(state.held_thrust_ned, state.yaw_ref, 1.0, HOVER,
                                        task.limits)
    np.testing.assert_array_equal(tick.command.q_wxyz, derived.q_wxyz)
    assert tick.command.thrust == derived.thrust


def test_ticks_integrate_dhat_with_the_frame_s_flow_held():
    task = _task()
    state = _engaged(task)
    p0 = np.array([0.5, 0.2, -2.0])
    state, _ = task.step(state, _frame(0.00, p0))
    state, _ = task.step(state, _frame(0.04, p0 + [0.0, 0.0, 0.02]))  # moving down
    dhat0 = state.adaptive.dhat
    for k in range(1, 10):
        state, _ = task.step(state, _tick(0.04 + 0.02 * k))
    assert state.adaptive.dhat < dhat0  # dhat' = -dhat <eta, W> < 0 towards the floor


def test_engage_restarts_the_adaptation_and_sets_the_yaw_reference():
    task = _task()
    state = _engaged(task)
    state, _ = task.step(state, _frame(0.00, [0.5, 0.2, -2.0]))
    state, _ = task.step(state, _frame(0.04, [0.5, 0.2, -1.9]))
    for k in range(5):
        state, _ = task.step(state, _tick(0.05 + 0.02 * k))
    again, _ = task.step(state, Engage(1.0, 0.7))
    assert again.adaptive == law.AdaptiveState(2.0, 1.0)
    assert again.latest is None and again.held_thrust_ned is None and again.yaw_ref == 0.7
    fixed = _task(yaw_mode="fixed", yaw_rad=0.2)
    assert _engaged(fixed).yaw_ref == 0.2


def test_setpoint_modes():
    task = _task()
    state = _engaged(task)
    state, out = task.step(state, _tick(0.00, SetpointMode.NEUTRAL, landed=True))
    assert out.command.thrust == 0.0 and state.yaw_ref == 0.0  # the current yaw (0 here)
    state, out = task.step(state, _tick(0.02, SetpointMode.NONE))
    assert out.command is None and state.last_command is None  # the rate limiter forgets
    state, out = task.step(state, _tick(0.04, SetpointMode.NEUTRAL, landed=False))
    assert out.command.thrust == HOVER and not out.command.rate_limited
    state, out = task.step(state, _tick(0.06, SetpointMode.FAILSAFE_LEVEL))
    assert out.command.thrust == HOVER and out.command.tilt_rad == 0.0
    state, out = task.step(state, _tick(0.08))  # no frame since engaging: level, hover
    assert out.command.thrust == HOVER and out.command.tilt_rad == 0.0
    assert state.last_command is out.command


LIMITS = ActuationLimits.from_config(CFG.limits)


def test_the_failsafe_brakes_a_climb_and_a_descent_in_proportion_to_their_speed():
    # Below saturation the force is the weight less m v / tau: a thrust linear in the command
    # (motor_curve_factor 0) gives hover (1 - v / (g tau)).
    for v in (0.5, -0.5, 1.0, -1.0):
        expected = HOVER * (1.0 - v / (GRAVITY * BRAKE_TIME_CONSTANT_S))
        assert braking_thrust(HOVER, v, LIMITS) == pytest.approx(expected, rel=1e-12)
    assert braking_thrust(HOVER, 0.0, LIMITS) == HOVER  # back to hover as the climb stops
    assert braking_thrust(HOVER, None, LIMITS) == HOVER  # unknown: the level hover
    assert braking_thrust(HOVER, math.nan, LIMITS) == HOVER
    lo, hi = BRAKE_FORCE_RATIO
    assert braking_thrust(HOVER, 8.0, LIMITS) == pytest.approx(lo * HOVER)  # 0.5 g at most
    assert braking_thrust(HOVER, -8.0, LIMITS) == pytest.approx(hi * HOVER)
    # never outside the configured thrust limits
    low = ActuationLimits(min_thrust=0.3)
    assert braking_thrust(HOVER, 8.0, low) == 0.3
    high = ActuationLimits(max_thrust=0.6)
    assert braking_thrust(HOVER, -8.0, high) == 0.6


@settings(max_examples=60, deadline=None)
@given(v=st.floats(-20.0, 20.0), hover=st.floats(0.2, 0.7), curve=st.floats(0.0, 1.0))
def test_the_braking_force_opposes_the_vertical_speed_within_its_bounds(v, hover, curve):
    limits = ActuationLimits(motor_curve_factor=curve)
    u = braking_thrust(hover, v, limits)
    force = thrust_to_newtons(u, 1.0, hover, curve) / GRAVITY  # in weights (1 kg)
    lo, hi = BRAKE_FORCE_RATIO
    assert limits.min_thrust <= u <= limits.max_thrust
    if limits.min_thrust < u < limits.max_thrust:
        assert lo - 1e-9 <= force <= hi + 1e-9
    # climbing: less than the weight; descending: more (it decelerates either way)
    assert (force - 1.0) * v <= 1e-9


def test_the_failsafe_setpoint_is_level_and_cuts_the_thrust_faster_than_the_flight_limit():
    task = _task()
    state = _engaged(task)
    state, _ = task.step(state, _frame(0.0, [0.5, 0.2, -2.0]))
    state, out = task.step(state, _tick(0.01))
    climb = SetpointTick(0.03, SetpointMode.FAILSAFE_LEVEL, False, HOVER, 0.0, 4.0)
    start = out.command.thrust
    state, out = task.step(state, climb)
    # one 20 ms tick: the failsafe's rate (10/s), five times the flight's 2/s
    step = min(FAILSAFE_THRUST_RATE_PER_S * 0.02, start - BRAKE_FORCE_RATIO[0] * HOVER)
    assert out.command.thrust == pytest.approx(start - step)
    assert start - out.command.thrust > task.limits.max_thrust_rate_per_s * 0.02
    for k in range(2, 12):  # then level, at the braking thrust
        state, out = task.step(state, replace(climb, t_s=0.01 + 0.02 * k))
    assert out.command.tilt_rad == 0.0
    assert out.command.thrust == pytest.approx(BRAKE_FORCE_RATIO[0] * HOVER)
    # the climb stopped: back to hover
    for k in range(12, 16):
        state, out = task.step(state, replace(climb, t_s=0.01 + 0.02 * k, climb_rate_m_s=0.0))
    assert out.command.thrust == HOVER


def test_faults_only_when_engaged():
    task = _task(q_min_eigenvalue=1e-2)
    nan = FrameInput(0.0, np.array([[np.nan, 0, 1]] * 4), np.eye(3), np.zeros(3), True, HOVER)
    state = _engaged(task)
    _, out = task.step(state, nan)
    assert out.fault.kind == FaultKind.NON_FINITE_RAYS and not out.targets_visible
    assert "non-finite" in out.fault.text
    _, out = task.step(state, FrameInput(0.0, nan.rays_body, np.eye(3), np.zeros(3), False, HOVER))
    assert out.fault is None
    far_state, out = task.step(state, _frame(0.0, [0.0, 0.0, -12.0]))
    assert out.fault.kind == FaultKind.Q_SINGULAR and out.record.command is None
    assert "singular" in out.fault.text
    assert far_state.latest is out.record  # still the next frame's previous one
    above = FrameInput(0.0, true_rays_body(PTS, np.array([0, 0, 2.0]), np.eye(3)), np.eye(3),
                       np.zeros(3), True, HOVER)
    _, out = task.step(state, above)
    assert out.rejected and out.fault is None and not out.targets_visible


def test_bad_settings_are_refused():
    with pytest.raises(CoreError, match="flow form"):
        _task(flow="sideways")
    with pytest.raises(CoreError, match="cutoff"):
        _task(flow_lowpass_hz=-1.0)
    with pytest.raises(CoreError, match="yaw mode"):
        _task(yaw_mode="spin")
    assert math.isnan(_task().initial_state().frame_hover_u)


# ------------------------------------------------------------------ the approach reference


def _shaped(**changes) -> ServoTask:
    from companion.core.reference import ApproachLimits

    return _task(approach=ApproachLimits(), targets_ned=PTS, **changes)


def test_the_approach_is_planned_from_the_first_engaged_frame_and_reset_by_engaging():
    task = _shaped()
    state = _engaged(task, 1.0)
    assert state.plan is None
    state, out = task.step(state, _frame(1.2, [2.0, 1.5, -3.0]))
    assert out.fault is None and state.plan is not None
    assert state.plan.t0_s == 1.2
    assert np.allclose(state.plan.start_ned, [2.0, 1.5, -3.0], atol=1e-9)
    # the reference starts at the measured feature: the tracking error is zero
    assert np.allclose(out.record.terms.delta, 0.0, atol=1e-12)
    assert not np.allclose(out.record.delta, 0.0)  # the goal error, as logged, is not
    later, _ = task.step(state, _frame(1.24, [2.0, 1.5, -3.0]))
    assert later.plan is state.plan  # planned once per engagement
    again, _ = task.step(later, Engage(5.0, 0.3))
    assert again.plan is None
    again, _ = task.step(again, _frame(5.1, [1.0, 1.0, -2.5]))
    assert again.plan.t0_s == 5.1


def test_the_plan_sets_rhohat_to_the_height_over_dhat():
    task = _shaped(rhohat_from_plan=True)
    state, out = task.step(_engaged(task), _frame(0.0, [2.0, 1.5, -3.0]))
    # dhat0 = 2 m at a 3 m height: a = 2/3, rhohat = 1.5
    assert state.adaptive.rhohat == pytest.approx(1.5, rel=1e-9)
    assert out.input_gain == pytest.approx(2.0 / 3.0, rel=1e-9)


def test_once_the_plan_is_over_the_command_is_the_papers():
    shaped, paper = _shaped(), _task()
    s_state, _ = shaped.step(_engaged(shaped), _frame(0.0, [2.0, 1.5, -3.0]))
    p_state, _ = paper.step(_engaged(paper), _frame(0.0, [2.0, 1.5, -3.0]))
    end = s_state.plan.duration_s + 0.5
    _, s_out = shaped.step(s_state, _frame(end, [0.5, 0.2, -1.5]))
    _, p_out = paper.step(p_state, _frame(end, [0.5, 0.2, -1.5]))
    assert np.array_equal(s_out.record.terms.U, p_out.record.terms.U)
    assert np.array_equal(s_out.record.command.q_wxyz, p_out.record.command.q_wxyz)


def test_the_approach_needs_the_targets():
    from companion.core.reference import ApproachLimits

    with pytest.raises(CoreError, match="targets"):
        _task(approach=ApproachLimits())
