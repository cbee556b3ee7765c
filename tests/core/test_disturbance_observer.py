"""The disturbance observer (companion/core/disturbance_observer.py, docs/SHAPING.md 7): the
unmodelled acceleration from the accelerometer's body x and y, in the inertial frame whatever
the attitude, independent of the thrust, bounded, and a closed loop that cancels it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import disturbance_observer as dob
from companion.core import law
from companion.core.errors import CoreError
from companion.core.features import E3, features_at, goal_feature, image_error
from companion.core.quaternion import quat_from_euler, quat_to_matrix

PARAMS = dob.DisturbanceParams(time_constant_s=0.3, max_m_s2=3.0)
DT = 0.02  # HIGHRES_IMU at 50 Hz


def _reading_xy(R: np.ndarray, accel_ned: np.ndarray, thrust_m_s2: float) -> np.ndarray:
    """What an accelerometer reads in body x, y: the thrust pushes along body -z only."""
    return (np.array([0.0, 0.0, -thrust_m_s2]) + R.T @ accel_ned)[:2]


def _run(est: dob.DisturbanceEstimate, R_of_t, accel_of_t, seconds: float, thrust=11.0,
         t0=0.0) -> dob.DisturbanceEstimate:
    for i in range(int(round(seconds / DT))):
        t = t0 + (i + 1) * DT
        R = R_of_t(t)
        est = dob.update(est, PARAMS, t, R, _reading_xy(R, accel_of_t(t), thrust))
    return est


angles = st.floats(-0.5, 0.5)


@settings(max_examples=60, deadline=None)
@given(roll=angles, pitch=angles, yaw=st.floats(-math.pi, math.pi),
       a=st.lists(st.floats(-1.5, 1.5), min_size=2, max_size=2),
       thrust=st.floats(2.0, 20.0))
def test_a_horizontal_disturbance_is_found_in_the_inertial_frame_whatever_the_thrust(
        roll, pitch, yaw, a, thrust):
    R = quat_to_matrix(quat_from_euler(roll, pitch, yaw))
    accel = np.array([a[0], a[1], 0.0])
    est = _run(dob.DisturbanceEstimate(), lambda t: R, lambda t: accel, 3.0, thrust=thrust)
    # Of the force only its body-x/y part is seen: R [ (R^T a)_x, (R^T a)_y, 0 ]. After 10
    # time constants the first-order low-pass is within e^-10 of its input.
    seen = R @ np.array([*(R.T @ accel)[:2], 0.0])
    assert np.allclose(est.accel_ned, seen, atol=1e-3 * max(1.0, np.linalg.norm(accel)))
    # level flight sees it whole; tilted by at most 0.5 rad, at least cos^2 of it
    assert float(seen @ accel) >= math.cos(0.71) ** 2 * float(accel @ accel) - 1e-12


def test_level_it_is_exact_and_the_thrust_alone_is_never_a_disturbance():
    R = quat_to_matrix(quat_from_euler(0.0, 0.0, 1.0))
    accel = np.array([0.5, -0.2, 0.0])
    assert np.allclose(_run(dob.DisturbanceEstimate(), lambda t: R, lambda t: accel, 3.0).accel_ned,
                       accel, atol=1e-4)
    tilted = quat_to_matrix(quat_from_euler(0.3, -0.2, 1.0))
    est = _run(dob.DisturbanceEstimate(), lambda t: tilted, lambda t: np.zeros(3), 2.0, thrust=18.0)
    assert np.allclose(est.accel_ned, 0.0, atol=1e-12)


def test_a_turning_body_keeps_a_steady_wind_steady():
    """A steady wind is steady in NED: yawing through it must not modulate the estimate."""
    accel = np.array([0.5, -0.2, 0.0])
    est = _run(dob.DisturbanceEstimate(), lambda t: quat_to_matrix(quat_from_euler(0.0, 0.0, t)),
               lambda t: accel, 3.0)
    assert np.allclose(est.accel_ned, accel, atol=1e-3)


def test_the_estimate_is_bounded():
    est = _run(dob.DisturbanceEstimate(), lambda t: np.eye(3), lambda t: np.array([30.0, 0, 0]), 2.0)
    assert np.linalg.norm(est.accel_ned) == pytest.approx(PARAMS.max_m_s2)


def test_a_gap_restarts_from_zero_and_a_bad_sample_changes_nothing():
    est = _run(dob.DisturbanceEstimate(), lambda t: np.eye(3), lambda t: np.array([1.0, 0, 0]), 2.0)
    assert est.accel_ned[0] > 0.9
    bad = dob.update(est, PARAMS, est.t_s + DT, np.eye(3), np.array([np.nan, 0.0]))
    assert bad == est
    later = dob.update(est, PARAMS, est.t_s + 2 * dob.MAX_SAMPLE_GAP_S, np.eye(3),
                       np.array([1.0, 0.0]))
    assert np.all(later.accel_ned == 0.0)


def test_params_are_checked():
    with pytest.raises(CoreError, match="time constant"):
        dob.DisturbanceParams(time_constant_s=0.0)
    with pytest.raises(CoreError, match="bound"):
        dob.DisturbanceParams(max_m_s2=float("nan"))


@settings(max_examples=40, deadline=None)
@given(roll=angles, pitch=angles, yaw=st.floats(-math.pi, math.pi),
       F=st.lists(st.floats(-20, 20), min_size=3, max_size=3),
       a=st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_the_compensated_command_gives_the_net_force_the_law_asked_for(roll, pitch, yaw, F, a):
    """R (F - m R^T a_d) + m a_d = R F: the vehicle feels the law's force (identity)."""
    R = quat_to_matrix(quat_from_euler(roll, pitch, yaw))
    est = dob.DisturbanceEstimate(np.array(a), 0.0)
    m = 1.3
    commanded = np.array(F) - dob.compensation_body(est, R, m)
    assert np.allclose(R @ commanded + m * np.array(a), R @ np.array(F), atol=1e-9)


# ------------------------------------------------------------------ in the ideal loop

POINTS = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]])
GOAL = goal_feature(POINTS, np.array([0.0, 0.0, -1.0]))
TUNED = law.Gains(k=0.9, sigma=0.03, c=3.0, lam=0.0)


def _gusty_hover_error(observe: bool, seconds: float = 30.0, h: float = 0.004) -> float:
    """RMS position error of the ideal translational dynamics held at the goal in a steady
    wind plus a 0.5 Hz gust (0.5 m/s^2 and 0.2 m/s^2 along x and y: 2 m/s of wind and
    0.8 m/s of gust through 0.25/s of rotor drag), the accelerometer sampled at 50 Hz."""
    xi, V = GOAL.position_ned.copy(), np.zeros(3)
    adaptive = law.AdaptiveState(1.0, 1.0)
    R = np.eye(3)
    est = dob.DisturbanceEstimate()
    errors = []
    every = int(round(DT / h))
    for i in range(int(seconds / h)):
        t = i * h
        d = np.array([0.5 + 0.2 * math.sin(math.pi * t), 0.2 * math.cos(math.pi * t), 0.0])
        f = features_at(POINTS, xi, R)
        W = V / -xi[2]
        delta = image_error(f.q, GOAL.q_star_A, R)
        terms = law.compute_law(TUNED, delta, W, f.Q, E3, np.zeros(3), GOAL.Q0_inv, None, None)
        F = law.force(adaptive, terms, 1.0)
        if observe:
            F = F - dob.compensation_body(est, R, 1.0)
        if observe and i % every == 0:
            # The harness keeps the body level and lets the thrust point anywhere; a real
            # vehicle tilts instead, its thrust on body z, and its accelerometer's x and y read
            # the unmodelled force alone (the first test above).
            est = dob.update(est, PARAMS, t, R, d[:2])
        V = V + h * (F + d)
        xi = xi + h * V
        if t > seconds / 2:
            errors.append(np.linalg.norm(xi - GOAL.position_ned))
    return float(np.sqrt(np.mean(np.square(errors))))


def test_in_the_loop_the_observer_cancels_wind_and_gusts():
    without, with_observer = _gusty_hover_error(False), _gusty_hover_error(True)
    assert without > 0.05  # the law alone: centimetres per 0.1 m/s^2 (docs/SHAPING.md 5)
    # the residual is the observer's lag on the gust: 2 pi 0.5 Hz x 0.3 s ~ 0.9 of it at
    # worst, so at least a factor of 3 better than the law alone
    assert with_observer < without / 3


def _ramp_response(params: dob.DisturbanceParams, rate: float, seconds: float
                   ) -> dob.DisturbanceEstimate:
    est = dob.DisturbanceEstimate()
    for i in range(int(round(seconds / DT)) + 1):
        t = i * DT
        x = rate * t
        est = dob.update(est, params, t, np.eye(3), np.array([x, x]), vertical_residual=x)
    return est


def test_the_lead_puts_the_horizontal_estimate_ahead_by_the_lead_time():
    tau, lead, fast = 0.15, 0.28, 0.03
    plain = dob.DisturbanceParams(time_constant_s=tau, max_m_s2=50.0, vertical=True)
    leading = dob.DisturbanceParams(time_constant_s=tau, max_m_s2=50.0, vertical=True,
                                    lead_s=lead, lead_filter_s=fast)
    rate, seconds = 0.5, 3.0  # a ramp of 0.5 m/s^2 per second, 20 time constants long
    x_end = rate * seconds
    lag_plain = x_end - _ramp_response(plain, rate, seconds).accel_ned
    lag_lead = x_end - _ramp_response(leading, rate, seconds).accel_ned
    # On a ramp the low-pass lags by tau; (1 + T s) / (1 + tau s), its fast part low-passed by
    # tau_f, by tau - T + (T / tau) tau_f, negative here (ahead). The 50 Hz sampling of the
    # exact exponential discretisation shifts each by under DT / 2 (the ramp held between
    # samples), whence the tolerance.
    ahead = tau - lead + lead / tau * fast
    np.testing.assert_allclose(lag_plain, rate * tau, atol=rate * DT)
    np.testing.assert_allclose(lag_lead[:2], rate * ahead, atol=rate * DT * (1 + lead / tau))
    assert lag_lead[2] == pytest.approx(lag_plain[2])  # the thrust axis has no lead


def test_without_a_lead_the_estimate_is_the_low_pass_itself():
    params = dob.DisturbanceParams(time_constant_s=0.15, max_m_s2=3.0, vertical=True)
    rng = np.random.default_rng(3)
    est, y = dob.DisturbanceEstimate(), np.zeros(3)
    for i in range(200):
        t = i * DT
        x = rng.normal(0.0, 0.3, 3)
        est = dob.update(est, params, t, np.eye(3), x[:2], vertical_residual=x[2])
        if i > 0:  # the first sample restarts the observer at zero
            y = y + (1.0 - math.exp(-DT / 0.15)) * (x - y)
        np.testing.assert_array_equal(est.accel_ned, est.lowpass_ned)
        np.testing.assert_allclose(est.accel_ned, y, atol=1e-12)


def test_a_negative_lead_is_refused():
    with pytest.raises(CoreError, match="lead"):
        dob.DisturbanceParams(lead_s=-0.1)
