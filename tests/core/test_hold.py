"""The companion's closed-loop hold (companion/core/hold.py) through the servo task's
SetpointMode.HOLD ticks: it brakes, then holds where it stopped within 0.2 m over 10 s
(docs/SAFETY.md 13) despite a wrong hover thrust and a trim, within the limits always."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR
from companion.core import features as feat
from companion.core import hold, law
from companion.core.actuation import ActuationLimits
from companion.core.errors import CoreError
from companion.core.quaternion import quat_to_matrix
from companion.core.servo import ServoTask, SetpointMode, SetpointTick
from companion.core.thrust_model import GRAVITY, thrust_to_newtons
from companion.service.config import load_companion_config

CFG = load_companion_config(CONFIG_DIR / "companion_default.toml")
LIMITS = ActuationLimits.from_config(CFG.limits)
DT = 0.02  # the setpoint period (50 Hz)
E3 = np.array([0.0, 0.0, 1.0])


def _task() -> ServoTask:
    pts = CFG.targets.points_inertial()
    return ServoTask(gains=law.Gains.from_config(CFG.gains),
                     goal=feat.goal_feature(pts, np.array([0.0, 0.0, -1.0])), mass_kg=1.0,
                     limits=LIMITS, dhat0_m=2.0, rhohat0=1.0)


def fly_hold(v0, seconds: float, true_hover: float = 0.5, believed_hover: float = 0.5,
             trim_m_s2=(0.0, 0.0), position_delay_s: float = 0.04, mode_until_s=None):
    """A point mass under the hold's setpoints: the attitude and thrust reach the command
    through first-order lags (50 ms, 30 ms: both autopilots' inner loops are about this
    fast), the position the hold sees is `position_delay_s` old (25 Hz stream). Returns
    the times and true positions."""
    task = _task()
    state = task.initial_state()
    p, v = np.array([0.0, 0.0, -3.0]), np.asarray(v0, float)
    R, thrust = np.eye(3), believed_hover
    history: list[tuple[float, np.ndarray, np.ndarray]] = []
    ts, ps = [], []
    for i in range(int(seconds / DT)):
        t = i * DT
        history.append((t, p.copy(), v.copy()))
        seen = [h for h in history if h[0] <= t - position_delay_s + 1e-9] or history[:1]
        _, p_seen, v_seen = seen[-1]
        mode = (SetpointMode.NEUTRAL if mode_until_s is not None and t < mode_until_s
                else SetpointMode.HOLD)
        tick = SetpointTick(t, mode, False, believed_hover, 0.0,
                            position=hold.LocalPosition(t, p_seen, v_seen))
        state, out = task.step(state, tick)
        cmd = out.command
        R_cmd = quat_to_matrix(cmd.q_wxyz)
        R = R + (R_cmd - R) * (1.0 - math.exp(-DT / 0.05))
        U, _, Vt = np.linalg.svd(R)  # back onto a rotation
        R = U @ Vt
        thrust += (cmd.thrust - thrust) * (1.0 - math.exp(-DT / 0.03))
        force = thrust_to_newtons(thrust, 1.0, true_hover)
        a = -force * R[:, 2] + GRAVITY * E3 + np.array([*trim_m_s2, 0.0]) - 0.25 * v * np.array(
            [1.0, 1.0, 0.2])
        v = v + a * DT
        p = p + v * DT
        ts.append(t + DT)
        ps.append(p.copy())
    return np.array(ts), np.array(ps)


def _stopped_at(ts, ps, after_s: float) -> float:
    """The first time after `after_s` the speed is under 0.15 m/s."""
    speed = np.linalg.norm(np.diff(ps, axis=0), axis=1) / DT
    return float(ts[1:][(ts[1:] > after_s) & (speed < 0.15)][0])


def _drift_after_stop(ts, ps, stop_s: float, window_s: float = 10.0) -> float:
    w = (ts >= stop_s) & (ts <= stop_s + window_s)
    return float(np.linalg.norm(ps[w] - ps[w][0], axis=1).max())


def test_at_rest_it_holds_within_0_2_m_in_10_s_despite_a_wrong_hover_thrust_and_a_trim():
    # 5 % hover error (the band the estimate may start in) and the stand-in's largest trim:
    # open loop at level hover they move ~23 m vertically and ~1 m sideways in 10 s
    ts, ps = fly_hold((0, 0, 0), 12.0, true_hover=0.525, trim_m_s2=(0.015, -0.012))
    drift = _drift_after_stop(ts, ps, 0.0)
    print(f"drift over 10 s at rest: {drift:.3f} m")
    assert drift <= 0.2  # docs/SAFETY.md 13's requirement


def test_a_moving_vehicle_brakes_first_then_holds_where_it_stopped():
    # handed over climbing at 1 m/s and drifting 1 m/s sideways (a pilot's takeover)
    v0 = (1.0, 0.0, -1.0)
    ts, ps = fly_hold(v0, 16.0, true_hover=0.51)
    stopped = _stopped_at(ts, ps, 0.0)
    travel = np.linalg.norm(ps - np.array([0.0, 0.0, -3.0]), axis=1).max()
    # the target is where braking at 1.5 m/s^2 stops it: 0.67 m from 1.41 m/s
    print(f"stopped at {stopped:.2f} s after {travel:.2f} m")
    assert stopped < 2.0 and travel < 1.0
    assert _drift_after_stop(ts, ps, stopped + 1.0) <= 0.2


def test_a_new_hold_starts_where_the_vehicle_is_when_the_ticks_switch_to_hold():
    # 3 s of open-loop neutral first (climbing on a 5 % hover error), then the hold
    ts, ps = fly_hold((0, 0, 0), 18.0, true_hover=0.475, mode_until_s=3.0)
    i = int(np.searchsorted(ts, 3.0))
    assert ps[i, 2] < -4.5  # it did climb open loop: 2.3 m in 3 s, at 1.5 m/s
    stopped = _stopped_at(ts, ps, 3.0)
    print(f"climbing at 1.5 m/s: stopped {stopped - 3.0:.2f} s after the hold began")
    assert stopped < 5.0
    assert _drift_after_stop(ts, ps, stopped + 1.0, window_s=10.0) <= 0.2
    # held near where braking from 1.5 m/s at 1.5 m/s^2 stops it (0.75 m on), not at -3 m
    assert abs(ps[-1, 2] - ps[i, 2]) < 1.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=3, max_size=3),
       st.lists(st.floats(-10, 10), min_size=3, max_size=3), st.floats(0.0, 3.0))
def test_the_hold_command_is_within_the_limits_and_never_upside_down(p, v, t):
    task = _task()
    state = task.initial_state()
    for k in range(3):  # braking, then (with a small speed) holding
        tick = SetpointTick(t + k * DT, SetpointMode.HOLD, False, 0.5, 0.3,
                            position=hold.LocalPosition(t, np.array(p), np.array(v) * 0.01 ** k))
        state, out = task.step(state, tick)
        cmd = out.command
        assert LIMITS.min_thrust - 1e-9 <= cmd.thrust <= LIMITS.max_thrust + 1e-9
        tilt_limit = min(LIMITS.max_tilt_rad, math.radians(hold.HoldParams().max_tilt_deg))
        assert cmd.tilt_rad <= tilt_limit + 1e-6
        assert quat_to_matrix(cmd.q_wxyz)[2, 2] > 0.0  # body z points down: never flipped


def test_a_hold_without_a_finite_position_is_refused_in_words():
    with pytest.raises(CoreError, match="not finite"):
        hold.start(hold.HoldParams(),
                   hold.LocalPosition(0.0, np.array([0.0, math.nan, 0.0]), np.zeros(3)))
    with pytest.raises(CoreError, match="positive"):
        hold.HoldParams(vertical_omega_rad_s=0.0)
