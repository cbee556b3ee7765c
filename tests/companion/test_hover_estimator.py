"""Hover-thrust estimator: converges on a heavier vehicle, ignores the ground and spikes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.hover_estimator import (
    GRAVITY,
    HoverEstimatorParams,
    initial_estimate,
    update,
)

PARAMS = HoverEstimatorParams()
IMU_RATE_HZ = 100.0


def fly_vertical(true_hover: float, assumed_hover: float, seconds: float, use_estimate: bool,
                 params: HoverEstimatorParams = PARAMS, noise: float = 0.8, seed: int = 3):
    """1-D vertical flight at 100 Hz: a PD altitude hold (a stand-in for the law, no integral
    action) commands thrust with the current hover value; truth accel = g u/u_true - g."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / IMU_RATE_HZ
    est = initial_estimate(assumed_hover, params)
    z, vz, applied = -2.0, 0.0, assumed_hover  # NED, start at the goal height
    tau = params.motor_time_constant_s
    u_cmd = assumed_hover
    for i in range(int(seconds * IMU_RATE_HZ)):
        t = i * dt
        hover = est.hover_thrust if use_estimate else assumed_hover
        a_up_wanted = -1.0 * (-z - 2.0) - 1.5 * (-vz)
        u_cmd = min(max(hover * (1.0 + a_up_wanted / GRAVITY), 0.0), 1.0)
        applied += (u_cmd - applied) * (1.0 - math.exp(-dt / tau))
        thrust_acc = GRAVITY * applied / true_hover
        az = GRAVITY - thrust_acc  # NED
        vz += az * dt
        z += vz * dt
        f_z = -thrust_acc + noise * rng.standard_normal()
        est = update(est, params, t, u_cmd, f_z)
    return est, z


def test_heavier_vehicle_converges():
    true_hover = 0.5 * 1.15  # 15 % heavier than configured, linear thrust model
    est, z = fly_vertical(true_hover, 0.5, 20.0, use_estimate=True)
    assert est.hover_thrust == pytest.approx(true_hover, rel=0.01)
    assert -z == pytest.approx(2.0, abs=0.05)  # no steady sag once the estimate is right
    assert est.hover_std < 0.01


def test_without_estimate_the_heavier_vehicle_sags():
    # The same PD loop with a fixed, wrong hover value settles g*(1-1/1.15) / kp ~ 1.3 m low.
    _, z = fly_vertical(0.575, 0.5, 20.0, use_estimate=False)
    assert -z < 1.0


def test_lighter_vehicle_and_curve_model():
    params = HoverEstimatorParams(motor_curve_factor=0.4)
    # With a curve, truth must use the same curve: emulate by a linear truth near hover and
    # check only that the estimate moves the right way and stays within bounds.
    est, _ = fly_vertical(0.45, 0.5, 10.0, use_estimate=True, params=params)
    assert 0.4 < est.hover_thrust < 0.5


def test_ground_and_low_thrust_samples_are_ignored():
    est = initial_estimate(0.5, PARAMS)
    est = update(est, PARAMS, 0.0, 0.0, -9.81)
    for i in range(1, 200):
        est = update(est, PARAMS, i * 0.01, 0.05, -9.81)  # landed, thrust near zero
    assert est.updates == 0
    assert est.hover_thrust == pytest.approx(0.5)
    for i in range(200, 400):
        est = update(est, PARAMS, i * 0.01, 0.5, -9.81, airborne=False)
    assert est.updates == 0


def test_spike_is_clipped_and_nan_ignored():
    est = initial_estimate(0.5, PARAMS)
    est = update(est, PARAMS, 0.0, 0.5, -GRAVITY)
    for i in range(1, 500):
        est = update(est, PARAMS, i * 0.01, 0.5, -GRAVITY)
    before = est.hover_thrust
    est = update(est, PARAMS, 5.0, 0.5, -200.0)  # a landing-gear bump
    assert abs(est.hover_thrust - before) < 0.01
    est = update(est, PARAMS, 5.01, 0.5, float("nan"))
    assert math.isfinite(est.hover_thrust)


def test_time_going_backwards_restarts_without_update():
    est = initial_estimate(0.5, PARAMS)
    est = update(est, PARAMS, 10.0, 0.5, -GRAVITY)
    est2 = update(est, PARAMS, 9.0, 0.5, -5.0)
    assert est2.updates == est.updates
    assert est2.t_s == 9.0


def test_bounds_hold():
    est = initial_estimate(0.5, PARAMS)
    est = update(est, PARAMS, 0.0, 0.9, -GRAVITY)
    for i in range(1, 3000):
        est = update(est, PARAMS, i * 0.01, 0.9, -1.0)  # absurdly weak motors
    lo, hi = PARAMS.hover_bounds
    assert lo - 1e-9 <= est.hover_thrust <= hi + 1e-9


def fly_saturated_climb(params: HoverEstimatorParams, gated: bool, true_hover: float = 0.37,
                        seed: int = 5):
    """Hover, a 5 s climb at a command clipped to 0.9, then a PD brings it back to hover.

    The motors are not the linear model near the top: their thrust flattens above 0.7 (the
    mixer's attitude headroom and the motors' limit) and falls with the climb speed (rotor
    inflow, as ArduCopter SITL's motor model has, 1/20 per m/s): what inflates an estimate
    learning everywhere from 0.37 to 0.42 on ArduCopter SITL. Returns the largest relative error of the
    estimate from 0.5 s before the climb on (before it, the filter converges from its
    initial uncertainty, `initial_std`)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / IMU_RATE_HZ
    est = initial_estimate(true_hover, params)
    vz, applied, worst = 0.0, true_hover, 0.0
    for i in range(int(20.0 * IMU_RATE_HZ)):
        t = i * dt
        climbing = 3.0 <= t < 8.0
        if climbing:
            u_cmd, limited = 0.9, True  # the demand sat on limits.max_thrust
        else:
            a_up_wanted = -1.5 * (-vz) if t >= 8.0 else 0.0
            u_cmd = min(max(est.hover_thrust * (1.0 + a_up_wanted / GRAVITY), 0.05), 0.9)
            limited = False
        applied += (u_cmd - applied) * (1.0 - math.exp(-dt / params.motor_time_constant_s))
        delivered = applied if applied <= 0.7 else 0.7 + 0.3 * (applied - 0.7)
        inflow = max(0.0, 1.0 - max(-vz, 0.0) / 20.0)
        thrust_acc = GRAVITY * delivered * inflow / true_hover
        vz += (GRAVITY - thrust_acc) * dt
        f_z = -thrust_acc + 0.5 * rng.standard_normal()
        if gated:
            est = update(est, params, t, u_cmd, f_z, command_limited=limited,
                         vertical_speed_m_s=vz)
        else:
            est = update(est, params, t, u_cmd, f_z)
        if t >= 2.5:
            worst = max(worst, abs(est.hover_thrust / true_hover - 1.0))
    return worst


def test_the_estimate_stays_within_2_percent_through_a_saturated_climb():
    """The requirement: within 2 % of the true hover thrust through saturated transients."""
    worst = fly_saturated_climb(PARAMS, gated=True)
    print(f"worst hover-estimate error through a saturated climb: {worst * 100:.2f} %")
    assert worst <= 0.02


def test_learning_from_the_saturated_climb_would_inflate_the_estimate():
    # The same flight learning from every airborne sample (the model trusted everywhere):
    # the estimate inflates out of the 2 % band, as on ArduCopter SITL: the gate is what
    # keeps it right.
    everywhere = HoverEstimatorParams(max_offset_from_hover=1.0, max_vertical_speed_m_s=1e9,
                                      settle_s=0.0)
    worst = fly_saturated_climb(everywhere, gated=False)
    print(f"learning everywhere: {worst * 100:.2f} %")
    assert worst > 0.02
