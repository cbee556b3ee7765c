"""Closed loop, both dialects, lockstep (docs/SAFETY.md 13): the companion's hold after the
mode is handed back. (The hover estimate through a saturated climb and the failsafe's hold
mode: test_input_failsafes.py's flight-away.) Both programs as separate processes, as in
test_closed_loop.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.demo.analysis import read_companion_log, read_truth
from sim.demo.spec import PlanEvent
from tests.e2e.test_closed_loop import IDEAL, fly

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
        camera=IDEAL,
        events=[PlanEvent(AWAY_AT_S, "pilot_mode", away), PlanEvent(BACK_AT_S, "pilot_mode", back)])


def test_after_the_mode_is_handed_back_the_companion_holds_within_0_2_m(handed_back):
    dialect, r = handed_back
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    assert log.engagements == 1  # the hand-back never re-engages
    steps = [rec for rec in log.records if rec.get("kind") == "step"]
    back = [s for s in steps if s["t"] > log.t_engaged + BACK_AT_S]
    # from the first step whose HEARTBEAT shows the control mode again (ArduPilot's come at
    # 1 Hz), every step holds in closed loop
    i0 = next(i for i, s in enumerate(back) if s["setpoint"] != "none")
    assert {s["setpoint"] for s in back[i0:]} == {"hold"}
    assert {s["state"] for s in back[i0:]} == {"ready"}
    t_hold = back[i0]["t"]
    truth = read_truth(r.truth_csv)
    # from there on (the vehicle was at rest: it had converged, the autopilot held it)
    w = truth.window(t_hold, t_hold + WINDOW_S)
    assert truth.t[w][-1] - truth.t[w][0] >= WINDOW_S - 0.1
    p = truth.position[w]
    drift = float(np.linalg.norm(p - p[0], axis=1).max())
    print(f"{dialect}: the hold after the hand-back drifts {drift:.3f} m in {WINDOW_S:g} s")
    assert drift <= DRIFT_M
