"""The identification's fits recover known parameters from synthetic data, and the analysis
reads a synthetic recording (sim/identification/, docs/STANDIN.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.identification.analysis import RecordingError, analyse
from sim.identification.fitting import (
    FitError,
    first_order_step,
    fit_step,
    fit_thrust_curve,
    report_latency,
    stream_timing,
    thrust_curve_model,
)
from sim.identification.plan import experiment, thrust_levels
from sim.identification.truth import euler_from_quat, truth_from_message


@settings(max_examples=30, deadline=None)
@given(gain=st.floats(0.05, 1.0), tau=st.floats(0.03, 0.4), delay=st.floats(0.0, 0.15))
def test_step_fit_recovers_a_first_order_response(gain, tau, delay):
    t = np.arange(-0.3, 1.5, 0.01)  # 100 Hz, as the streams
    y = first_order_step(t, 0.0, 0.02, gain, tau, delay)
    fit = fit_step(t, y, 0.0)
    # Noise-free samples at 10 ms: the fit is exact up to the solver's tolerance; the
    # delay and time constant trade off only within a fraction of a sample.
    assert fit.gain == pytest.approx(gain, rel=1e-3)
    assert fit.tau_s == pytest.approx(tau, abs=2e-3)
    assert fit.delay_s == pytest.approx(delay, abs=2e-3)
    assert fit.overshoot_pct == pytest.approx(0.0, abs=0.1)
    # 10-90 % of a first-order lag: tau ln 9, read off 10 ms samples (one sample each end)
    assert fit.rise_10_90_s == pytest.approx(tau * math.log(9), abs=0.021)


def test_step_fit_with_noise_and_overshoot():
    rng = np.random.default_rng(0)
    t = np.arange(-0.3, 1.5, 0.01)
    wn, zeta = 12.0, 0.5  # a second-order response: 16 % overshoot
    lag = np.clip(t - 0.05, 0, None)
    wd = wn * math.sqrt(1 - zeta ** 2)
    y = 0.2 * (1 - np.exp(-zeta * wn * lag) * (np.cos(wd * lag) + zeta / math.sqrt(
        1 - zeta ** 2) * np.sin(wd * lag))) + rng.normal(0, 0.002, t.size)
    fit = fit_step(t, y, 0.0)
    assert fit.gain == pytest.approx(0.2, rel=0.05)
    # 100 exp(-zeta pi / sqrt(1 - zeta^2)) = 16.3 %, plus the noise's 1 % of the step
    assert fit.overshoot_pct == pytest.approx(16.3, abs=2.5)
    # The model's dead time holds the 50 ms delay plus the second order's slow start; the
    # first motion (5 % of the step) 26 ms after the delay (wn^2 t^2 / 2 = 0.05), read off
    # 10 ms samples: 0.076 s, up to one sample later.
    assert 0.05 <= fit.delay_s <= 0.12
    assert 0.07 <= fit.onset_s <= 0.086


def test_step_fit_refuses_a_flat_response():
    t = np.arange(-0.3, 1.0, 0.01)
    with pytest.raises(FitError, match="does not move"):
        fit_step(t, np.zeros_like(t), 0.0)
    with pytest.raises(FitError, match="at least 8"):
        fit_step(t[:5], np.zeros(5), 0.0)


@settings(max_examples=15, deadline=None)
@given(hover=st.floats(0.3, 0.6), f=st.floats(0.0, 0.8), t_max=st.floats(0.8, 1.0))
def test_thrust_curve_fit_recovers_hover_curve_and_limit(hover, f, t_max):
    thrust = np.array([0.12, 0.2, hover, 0.55, 0.7, 0.85, 0.95, 1.0])
    accel = thrust_curve_model(thrust, hover, f, t_max)
    fit = fit_thrust_curve(thrust, accel)
    assert fit.hover_thrust == pytest.approx(hover, abs=1e-3)
    # the limit's kink leaves the solver a residual of order 1e-3 m/s^2, well below the
    # 0.05-0.1 m/s^2 of the real SITLs' fits
    assert fit.rms_residual_m_s2 < 1e-2
    if t_max < 0.95:  # a limit between two samples is found between them
        below = thrust[thrust <= t_max].max()
        above = thrust[thrust > t_max].min()
        assert below - 1e-6 <= fit.max_effective_thrust <= above + 1e-6


def test_thrust_curve_needs_points():
    with pytest.raises(FitError, match="at least 4"):
        fit_thrust_curve(np.array([0.5, 0.6]), np.array([9.8, 11.0]))


def test_stream_timing_and_report_latency():
    t = np.arange(0, 10, 0.01) + np.tile([0.0, 0.002], 500)
    timing = stream_timing(t)
    assert timing.rate_hz == pytest.approx(100.0, rel=1e-3)
    assert timing.interval_std_ms == pytest.approx(2.0, abs=0.01)  # +-2 ms alternating
    hb_t = np.arange(0.0, 5.0, 1.0)
    hb_mode = np.array([0, 0, 4, 4, 4])
    assert report_latency(1.2, hb_t, hb_mode, 4) == pytest.approx(0.8)
    assert math.isnan(report_latency(1.2, hb_t, hb_mode, 20))


def test_truth_messages_of_both_sitls():
    q = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)  # 0.2 rad of roll
    ap = truth_from_message({"mavpackettype": "SIM_STATE", "q1": q[0], "q2": q[1], "q3": 0.0,
                             "q4": 0.0, "roll": 0.2, "pitch": 0.0, "yaw": 0.0, "alt": 587.0,
                             "vd": -0.5, "vn": 1.0, "ve": -2.0})
    px4 = truth_from_message({"mavpackettype": "HIL_STATE_QUATERNION",
                              "attitude_quaternion": list(q), "alt": 587000, "vz": -50,
                              "vx": 100, "vy": -200})
    for s in (ap, px4):
        assert s.roll == pytest.approx(0.2)
        assert s.alt_m == pytest.approx(587.0)
        assert s.climb_m_s == pytest.approx(0.5)
        assert (s.north_m_s, s.east_m_s) == pytest.approx((1.0, -2.0))
    assert euler_from_quat(*q)[0] == pytest.approx(0.2)
    assert truth_from_message({"mavpackettype": "ATTITUDE"}) is None


def test_thrust_pulses_come_back_to_height():
    """Each pulse's brake cancels its vertical speed: the impulses above and below the
    hover's specific thrust are equal for a linear curve."""
    hover = 0.4
    segs = thrust_levels(hover)
    for pulse, brake in zip(segs[1::3], segs[2::3], strict=True):
        up = (pulse.thrust - hover) * pulse.duration_s
        down = (hover - brake.thrust) * brake.duration_s
        assert up == pytest.approx(down)
        assert brake.thrust >= 0.12
    assert sum(s.duration_s for s in experiment(hover)) < 90  # a short flight


def _synthetic_recording(tau: float, delay: float, hover: float) -> list[dict]:
    """A recorder's log of a vehicle whose attitude lags first-order after a delay."""
    records: list[dict] = [{"event": "link", "system": 1, "t": 0.0}]
    t = 0.0
    dt = 0.01
    roll = 0.0
    sp_roll = 0.0
    history: list[tuple[float, float]] = []
    segments = [("hover_probe", 2.0, 0.0, None), ("roll_step_+10", 1.5, 0.1745, None),
                ("roll_back_+10", 1.5, 0.0, None)]
    for name, duration, target, thrust in segments:
        records.append({"event": "segment", "name": name, "duration_s": duration,
                        "roll_deg": math.degrees(target), "pitch_deg": 0.0,
                        "thrust": thrust, "t": t})
        end = t + duration
        while t < end - 1e-9:
            sp_roll = target
            records.append({"sent": "SET_ATTITUDE_TARGET", "roll": sp_roll, "pitch": 0.0,
                            "yaw": 0.0, "thrust": hover, "t": t})
            history.append((t, sp_roll))
            delayed = [r for (ts, r) in history if ts <= t - delay]
            cmd = delayed[-1] if delayed else 0.0
            roll += (cmd - roll) * (1 - math.exp(-dt / tau))
            q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
            records.append({"msg": {"mavpackettype": "SIM_STATE", "q1": q[0], "q2": q[1],
                                    "q3": 0.0, "q4": 0.0, "roll": roll, "pitch": 0.0,
                                    "yaw": 0.0, "alt": 587.0, "vd": 0.0, "vn": 0.0,
                                    "ve": 0.0}, "t": t + 0.001})
            records.append({"msg": {"mavpackettype": "HIGHRES_IMU", "zacc": -9.80665},
                            "t": t + 0.001})
            records.append({"msg": {"mavpackettype": "HEARTBEAT", "custom_mode": 20,
                                    "base_mode": 209}, "t": t + 0.002})
            t += dt
    return records


def test_analysis_identifies_a_synthetic_attitude_lag():
    result = analyse(_synthetic_recording(tau=0.12, delay=0.04, hover=0.37))
    step = result["attitude_steps"]["roll_step_+10"]
    # The simulated lag is discrete at 10 ms: tau and delay within about one sample.
    assert step["tau_s"] == pytest.approx(0.12, abs=0.012)
    assert step["delay_s"] == pytest.approx(0.04, abs=0.012)
    assert step["commanded_deg"] == pytest.approx(10.0, abs=0.01)
    assert result["thrust"]["hover_thrust_held"] == pytest.approx(0.37)
    assert result["streams"]["HEARTBEAT"]["rate_hz"] == pytest.approx(100.0, rel=1e-3)


def test_analysis_refuses_a_recording_without_truth():
    with pytest.raises(RecordingError, match="true state"):
        analyse([{"event": "link", "t": 0.0}])


def test_score_comparison_holds_each_score_to_its_tolerance():
    from sim.identification.overlay import compare_scores

    real = {"settling_time_s": 4.0, "overshoot_xy_percent": 1.0, "final_position_error_m": 0.010}
    close = {"settling_time_s": 4.4, "overshoot_xy_percent": 3.9, "final_position_error_m": 0.014}
    far = {"settling_time_s": 4.6, "overshoot_xy_percent": 4.1, "final_position_error_m": 0.016}
    assert all(v["within"] for v in compare_scores(real, close).values())
    assert not any(v["within"] for v in compare_scores(real, far).values())
    # a flight that never settled cannot be within
    assert not compare_scores(real, {**close, "settling_time_s": None})["settling_time_s"][
        "within"]
