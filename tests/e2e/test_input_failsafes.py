"""Closed-loop failsafes on the companion's own inputs and envelope (docs/SAFETY.md): a camera
that dies mid-descent, and a flight-away stopped by the default envelope.
Both programs as separate processes in lockstep, as in test_closed_loop.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.demo.analysis import read_companion_log, read_truth
from tests.e2e.test_closed_loop import IDEAL, fly

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

# The default flight engages at t ~ 10.0 s at 3 m and flies its planned approach down to the
# goal 1 m above the pattern, settling within ~4 s: at 13.5 s it is finishing the approach.
CAMERA_DIES_S = 13.5


def _critical_events(log, words: str) -> list[dict]:
    return [rec for rec in log.records if rec.get("kind") == "event"
            and words in rec.get("text", "") and rec.get("severity") == 2]


def _safe_after(truth, t0: float, t1: float) -> None:
    """No crash between t0 and t1: never on the ground fast, never tilted over."""
    w = truth.window(t0, t1)
    vz = np.gradient(truth.position[w, 2], truth.t[w])
    assert vz[truth.on_ground[w]].max(initial=0.0) < 1.0
    assert truth.tilt_deg[w].max() < 40.0


@pytest.fixture(scope="module")
def camera_dies(tmp_path_factory):
    return fly(tmp_path_factory, "camera_dies",
               tables={"faults": {"camera_stop_s": CAMERA_DIES_S}}, servo_s=12.0,
               allow_mode_change=True)


def test_a_camera_that_dies_mid_descent_trips_the_failsafe_within_its_timeout(camera_dies):
    r = camera_dies
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    stale = [f for f in log.failsafes if "camera stream stale" in f]
    assert stale, log.failsafes
    (t_failsafe,) = [t for t, text in log.failsafe_events if "camera stream stale" in text]
    # the last frame exposed before the stop, then frame_timeout_s (0.5 s), then one step
    assert CAMERA_DIES_S < t_failsafe <= CAMERA_DIES_S + 0.5 + 0.06, t_failsafe
    assert log.engagements == 1  # it never re-engages by itself
    # says so: the transition is a critical event, logged and sent as STATUSTEXT (the demo's
    # telemetry keeps the autopilot's texts only; test_service_survival.py sees it arrive)
    assert _critical_events(log, "camera stream stale")


def test_a_camera_that_dies_brings_the_vehicle_to_the_configured_hold_safely(camera_dies):
    r = camera_dies
    truth = read_truth(r.truth_csv)
    after = truth.window(CAMERA_DIES_S, r.plan_times["servo_end"])
    assert "hold" in {m for m, keep in zip(truth.mode, after, strict=True) if keep}
    # the failsafe's brake, then the hold, keep it in the air
    assert not truth.on_ground[after].any() and truth.depth[after].min() > 0.5
    _safe_after(truth, CAMERA_DIES_S, truth.t[-1])
    assert not truth.armed[-1] and truth.on_ground[-1]  # then landed (plan) and disarmed


# A flight-away: the tuned law without its approach reference jumps at the goal and climbs
# 8.6 m above the engagement point at up to 6.4 m/s (7 m/s^2 at first) before it comes down
# (docs/SAFETY.md 12). The companion's default envelope must stop it within 2 m.
FLIGHT_AWAY = {"approach": {"enabled": False}}
STOPPED_WITHIN_M = 2.0  # the requirement (docs/SAFETY.md 12)
CLIMB_LIMIT_M_S = 2.5  # service.max_climb_rate_m_s's default
HOLD = {"px4": "hold", "ardupilot": "brake"}  # what failsafe_action "hold" asks for


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def flies_away(request, tmp_path_factory):
    # the motor strength's run-to-run spread off, so the true hover thrust is known:
    # vehicle.hover_thrust / physics.max_thrust_scale (a linear motor curve)
    tables = {**FLIGHT_AWAY, "physics": {"max_thrust_run_std": 0.0}}
    return request.param, fly(tmp_path_factory, f"flies_away_{request.param}",
                              dialect=request.param, tables=tables, servo_s=10.0,
                              allow_mode_change=True, camera=IDEAL)


def test_the_default_envelope_stops_a_flight_away_within_2_m_and_holds(flies_away):
    dialect, r = flies_away
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    (t_failsafe,) = [t for t, text in log.failsafe_events if "climbing at" in text]
    assert _critical_events(log, "climbing at")
    truth = read_truth(r.truth_csv)
    t0 = log.t_engaged
    i0 = int(np.searchsorted(truth.t, t0))
    after = truth.window(t0, r.plan_times["servo_end"])
    t_after = truth.t[after]
    height = -truth.position[after, 2] - (-truth.position[i0, 2])
    climb = -np.gradient(truth.position[after, 2], t_after)
    t_cross = t_after[np.argmax(climb > CLIMB_LIMIT_M_S)]
    print(f"{dialect}: climbing past {CLIMB_LIMIT_M_S} m/s at {t_cross:.2f} s, failsafe at "
          f"{t_failsafe:.2f} s, fastest climb {climb.max():.2f} m/s, highest "
          f"{height.max():.2f} m above the engagement point")
    # noticed within the position stream's period (25 Hz), a step and the pipelined tick
    # (docs/LOCKSTEP.md), from the truth's speed (its central difference: half a row early)
    assert t_cross - 0.02 <= t_failsafe <= t_cross + 0.04 + 0.02 + 0.02 + 0.02
    assert height.max() <= STOPPED_WITHIN_M
    # then the autopilot's hold: in the air, and still by the end of the servo window
    modes = [m for m, keep in zip(truth.mode, after, strict=True) if keep]
    held = np.array([m == HOLD[dialect] for m in modes])
    assert held.any(), set(modes)
    assert abs(climb[held][-10:]).max() < 0.3
    assert not truth.on_ground[after].any()
    _safe_after(truth, t0, truth.t[-1])
    assert not truth.armed[-1] and truth.on_ground[-1]


def test_the_hover_estimate_stays_within_2_percent_through_the_saturated_climb(flies_away):
    """docs/GAINS.md 6.1: the estimate learns only where its thrust model holds, so the
    climb on the thrust limit and the brake after it leave it within 2 % of the truth."""
    from sim.physics.config import PhysicsConfig

    dialect, r = flies_away
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    steps = [rec for rec in log.records if rec.get("kind") == "step"]
    true_hover = (log.records[0]["config"]["vehicle"]["hover_thrust"]
                  / PhysicsConfig().max_thrust_scale)
    engaged = [s for s in steps if s["t"] >= log.t_engaged]
    # the climb sat on the limits (the thrust's and the tilt's, or their rate limits)
    assert sum(1 for s in engaged if s["saturated"] or s["rate_limited"]) >= 5
    err = np.array([s["hover"] / true_hover - 1.0 for s in engaged])
    print(f"{dialect}: hover estimate error {err.min() * 100:.2f}..{err.max() * 100:.2f} % "
          f"of the true {true_hover:.4f} from the engagement on")
    assert np.abs(err).max() <= 0.02
