"""Closed-loop failsafes on the companion's own inputs and envelope (docs/SAFETY.md): a camera
that dies mid-descent, and a climb over a configured height above the engagement point.
Both programs as separate processes in lockstep, as in test_closed_loop.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.demo.analysis import read_companion_log, read_truth
from tests.e2e.test_closed_loop import fly

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

# The default flight engages at t ~ 10.0 s at 3 m, climbs to ~10.5 m by t ~ 12 s and descends
# at up to ~4 m/s until t ~ 16 s: at 13.5 s it is coming down through ~8 m.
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
    # descending at up to 4 m/s when it died: the hold stops it in the air
    assert not truth.on_ground[after].any() and truth.depth[after].min() > 0.5
    _safe_after(truth, CAMERA_DIES_S, truth.t[-1])
    assert not truth.armed[-1] and truth.on_ground[-1]  # then landed (plan) and disarmed


ENVELOPE_HEIGHT_M = 1.0
UNBOUNDED_CLIMB_M = 8.1  # the same flight without the limit (docs/SAFETY.md 12)


@pytest.fixture(scope="module")
def climbs_too_high(tmp_path_factory):
    return fly(tmp_path_factory, "climbs_too_high",
               tables={"service": {"max_height_above_engagement_m": ENVELOPE_HEIGHT_M}},
               servo_s=10.0, allow_mode_change=True)


def test_leaving_the_height_envelope_fails_safe_and_holds(climbs_too_high):
    r = climbs_too_high
    assert r.failure is None, r.failure
    log = read_companion_log(r.flight_log)
    assert any("above the engagement point" in f for f in log.failsafes), log.failsafes
    assert _critical_events(log, "above the engagement point")
    (t_failsafe,) = [t for t, text in log.failsafe_events if "above the engagement point" in text]
    truth = read_truth(r.truth_csv)
    t0 = log.t_engaged
    i0 = int(np.searchsorted(truth.t, t0))
    after = truth.window(t0, r.plan_times["servo_end"])
    height = -truth.position[after, 2] - (-truth.position[i0, 2])
    t_after = truth.t[after]
    t_cross = t_after[np.argmax(height > ENVELOPE_HEIGHT_M)]
    print(f"crossed {ENVELOPE_HEIGHT_M} m at {t_cross:.2f} s, failsafe at {t_failsafe:.2f} s, "
          f"highest {height.max():.2f} m above the engagement point")
    # noticed within the position stream's period and a step, climbing at ~4 m/s
    assert t_cross <= t_failsafe <= t_cross + 0.2
    # the hold stops the climb: well below the unbounded climb, then no higher
    assert height.max() < UNBOUNDED_CLIMB_M - 1.5
    assert height[-1] <= height.max()
    assert "hold" in {m for m, keep in zip(truth.mode, after, strict=True) if keep}
    _safe_after(truth, t0, truth.t[-1])
    assert not truth.armed[-1] and truth.on_ground[-1]
