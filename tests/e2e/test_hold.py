"""Closed loop, both dialects, lockstep (docs/SAFETY.md 13): the companion's hold after the
mode is handed back, the hover-thrust estimate through a saturated climb, and the failsafe's
hold mode. Both programs as separate processes, as in test_closed_loop.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.demo.analysis import read_companion_log, read_truth
from sim.demo.spec import PlanEvent
from tests.e2e.test_closed_loop import fly
from tests.e2e.test_input_failsafes import FLIGHT_AWAY

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

DRIFT_M, WINDOW_S = 0.2, 10.0  # the requirement: no more than 0.2 m in 10 s
AWAY = {"px4": ("hold", "offboard"), "ardupilot": ("brake", "guided_nogps")}
AWAY_AT_S, BACK_AT_S = 8.0, 10.0  # after engagement: converged by then (settling ~9 s)


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def handed_back(request, tmp_path_factory):
    away, back = AWAY[request.param]
    return request.param, fly(
        tmp_path_factory, f"handed_back_{request.param}", dialect=request.param,
        servo_s=BACK_AT_S + 2.0 + WINDOW_S + 1.0, allow_mode_change=True, land=False,
        events=[PlanEvent(AWAY_AT_S, "pilot_mode", away), PlanEvent(BACK_AT_S, "pilot_mode", back)])


def test_after_the_mode_is_handed_back_the_companion_holds_within_0_2_m(handed_back):
    dialect, r = handed_back
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    assert log.engagements == 1  # the hand-back never re-engages
    steps = [rec for rec in log.records if rec.get("kind") == "step"]
    t_back = log.t_engaged + BACK_AT_S
    held = [s for s in steps if s["t"] > t_back + 0.1 and s["state"] == "ready"]
    assert held and all(s["setpoint"] == "hold" for s in held), {s["setpoint"] for s in held}
    truth = read_truth(r.truth_csv)
    # from the hand-back on (the vehicle is at rest then: it converged, the autopilot held)
    w = truth.window(t_back, t_back + WINDOW_S)
    p = truth.position[w]
    drift = float(np.linalg.norm(p - p[0], axis=1).max())
    print(f"{dialect}: the hold after the hand-back drifts {drift:.3f} m in {WINDOW_S:g} s")
    assert drift <= DRIFT_M


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def saturated_climb(request, tmp_path_factory):
    # The flight-away of test_input_failsafes.py (a climb at up to 6.4 m/s, the thrust on its
    # limit) with the motor strength's run-to-run spread off, so the true hover thrust is
    # known: vehicle.hover_thrust / physics.max_thrust_scale (a linear motor curve).
    tables = {**FLIGHT_AWAY, "physics": {"max_thrust_run_std": 0.0}}
    return request.param, fly(tmp_path_factory, f"saturated_{request.param}",
                              dialect=request.param, tables=tables, servo_s=10.0,
                              allow_mode_change=True)


def test_the_hover_estimate_stays_within_2_percent_through_a_saturated_climb(saturated_climb):
    from sim.physics.config import PhysicsConfig

    dialect, r = saturated_climb
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    steps = [rec for rec in log.records if rec.get("kind") == "step"]
    hover_cfg = log.records[0]["config"]["vehicle"]["hover_thrust"]
    true_hover = hover_cfg / PhysicsConfig().max_thrust_scale
    engaged = [s for s in steps if s["t"] >= log.t_engaged]
    assert any(s["saturated"] for s in engaged)  # the climb did sit on the limits
    err = np.array([s["hover"] / true_hover - 1.0 for s in engaged])
    print(f"{dialect}: hover estimate {min(s['hover'] for s in engaged):.4f}.."
          f"{max(s['hover'] for s in engaged):.4f}, true {true_hover:.4f}: error "
          f"{err.min() * 100:.2f}..{err.max() * 100:.2f} %")
    assert np.abs(err).max() <= 0.02


def test_the_failsafe_asks_for_a_hold_that_reads_no_stick_and_it_holds(saturated_climb):
    dialect, r = saturated_climb
    truth = read_truth(r.truth_csv)
    log = read_companion_log(r.flight_log)
    hold_mode = {"px4": "hold", "ardupilot": "brake"}[dialect]
    after = truth.window(log.t_engaged, r.plan_times["servo_end"])
    modes = np.array([m for m, keep in zip(truth.mode, after, strict=True) if keep])
    assert hold_mode in set(modes) and "loiter" not in set(modes), set(modes)
    t = truth.t[after][modes == hold_mode]
    held = truth.window(t[0] + 3.0, t[-1])  # stopped by then (docs/SAFETY.md 12)
    climb = -np.gradient(truth.position[held, 2], truth.t[held])
    assert abs(climb).max() < 0.3 and not truth.on_ground[after].any()
