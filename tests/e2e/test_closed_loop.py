"""Closed-loop flights: `ibvs sim --lockstep` and `ibvs run` as separate processes, real
MAVLink over loopback, the flight plan of `ibvs demo` (sim/demo/plan.py), both dialects.

Deterministic (lockstep, seeded faults) and faster than real time. Each flight is flown once
per module (module-scoped fixtures) and shared by its assertions; every flight has a
simulated-time and a wall-time limit. Tolerances come from docs/SCORING.md §7
and its scoring rules (sim/scoring.py).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.demo.analysis import read_companion_log, read_truth, trajectory_error
from sim.demo.flight import FlightResult, FlightSpec, PlanEvent, run_flight

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

WALL_LIMIT_S = 240.0  # per flight; a healthy one takes 10-30 s here
# Flights whose fault is not in the picture fly the stand-in's ideal camera, which costs it
# less than half the realistic one's CPU per simulated second (docs/STANDIN.md); the camera's
# own faults (dropped frames, latency, occlusion, a dead camera) fly the realistic camera.
IDEAL = "ideal"
FAULT_CAMERA = {"packet_loss": IDEAL, "heavier": IDEAL, "gusts_2m_s": IDEAL}


def fly(tmp_path_factory, name: str, **kwargs) -> FlightResult:
    out = tmp_path_factory.mktemp(name)
    spec = FlightSpec(out_dir=out, prefer_default_ports=False, wall_limit_s=WALL_LIMIT_S,
                      sim_limit_s=kwargs.pop("sim_limit_s", 150.0), **kwargs)
    result = run_flight(spec)
    print(f"{name}: ok={result.ok} failure={result.failure} sim {result.sim_s:.1f} s "
          f"wall {result.wall_s:.1f} s; summary {result.summary}")
    return result


def scores(result: FlightResult) -> dict:
    assert result.summary is not None, result.failure
    return result.summary


def assert_tuned_flight(s: dict) -> None:
    assert s["converged"], s
    assert s["final_position_error_m"] <= 0.02
    assert s["min_depth_m"] >= 0.5
    assert not s["ground_contact"]
    assert s["failsafes"] == []
    lo, hi = s["dhat_over_d_range"]
    ratio0 = s["dhat_over_d_initial"]
    assert 0.9 * ratio0 <= lo and hi <= 1.1 * ratio0, (ratio0, lo, hi)


# ------------------------------------------------------------------ tuned gains, both dialects


@pytest.fixture(scope="module")
def px4_tuned(tmp_path_factory):
    return fly(tmp_path_factory, "px4_tuned", dialect="px4")


@pytest.fixture(scope="module")
def ardupilot_tuned(tmp_path_factory):
    return fly(tmp_path_factory, "ap_tuned", dialect="ardupilot", land=False)


def test_px4_tuned_flight_converges_lands_and_disarms(px4_tuned):
    assert px4_tuned.ok, px4_tuned.failure
    assert_tuned_flight(scores(px4_tuned))
    truth = read_truth(px4_tuned.truth_csv)
    assert not truth.armed[-1] and truth.on_ground[-1]  # landed and disarmed at the end
    assert {"arm", "takeoff", "offboard", "engage", "land", "landing"} <= set(
        px4_tuned.plan_times)


def test_px4_tuned_meets_the_gain_targets(px4_tuned):
    """docs/SCORING.md §6: 5 % band in <= 10 s, <= 10 % overshoot, <= 2 cm final error."""
    s = scores(px4_tuned)
    assert s["settling_time_s"] is not None and s["settling_time_s"] <= 10.0
    assert s["overshoot_xy_percent"] <= 10.0
    assert s["final_position_error_m"] <= 0.02


def assert_in_the_pilots_envelope(s: dict) -> None:
    """docs/SCORING.md §9 with its default limits, over the whole scored window: no climb
    over 0.5 m above the engagement point, a path at most 1.3 x the straight line, 1.5 m/s
    vertical, 2 m/s horizontal, 20 degrees of tilt."""
    assert s["envelope_ok"], s["envelope_violations"]
    assert s["height_excursion_m"] <= 0.5
    assert s["path_ratio"] <= 1.3
    assert s["peak_vertical_speed_m_s"] <= 1.5 and s["peak_horizontal_speed_m_s"] <= 2.0
    assert s["max_tilt_deg"] <= 20.0


def test_px4_tuned_flies_a_path_a_pilot_accepts(px4_tuned):
    """The shaped approach (docs/SHAPING.md): inside the envelope, and faster than the
    unshaped law's 9 s: the 5 % band within 8 s, x-y overshoot <= 5 %, <= 1 cm at the end."""
    s = scores(px4_tuned)
    assert_in_the_pilots_envelope(s)
    assert s["settling_time_s"] <= 8.0 and s["overshoot_xy_percent"] <= 5.0
    assert s["final_position_error_m"] <= 0.01


def test_ardupilot_tuned_flies_a_path_a_pilot_accepts(ardupilot_tuned):
    s = scores(ardupilot_tuned)
    assert_in_the_pilots_envelope(s)
    assert s["settling_time_s"] <= 8.0 and s["overshoot_xy_percent"] <= 5.0
    assert s["final_position_error_m"] <= 0.01


def test_px4_engages_at_the_papers_initial_position(px4_tuned):
    s = scores(px4_tuned)
    assert np.allclose(s["initial_position_m"], [2.0, 1.5, -3.0], atol=0.15)
    assert s["dhat_over_d_initial"] == pytest.approx(2.0 / 3.0, abs=0.03)  # dhat(0) = 2


def test_ardupilot_tuned_flight_converges(ardupilot_tuned):
    assert ardupilot_tuned.ok, ardupilot_tuned.failure
    assert_tuned_flight(scores(ardupilot_tuned))
    assert "guided" in ardupilot_tuned.plan_times  # GUIDED for the takeoff, then GUIDED_NOGPS


# ------------------------------------------------------------------ the paper's gains


# The paper's assumptions in the full loop: no drag, no trim bias, exact hover thrust, no
# camera noise or latency, and no extension beyond the paper (hover estimate, trim
# compensation). The paper's camera is ideal; a pixel camera is not: with 6 cm discs at
# 640x480 the centroids are 1-2 px wide above 10 m, and the noise of W they cause is rectified
# by the law's -W <W, eta> into a climbing force (docs/GAINS.md 5). So this configuration uses
# 10 cm discs, a 1280x960 camera and a 1 Hz W low-pass (the ideal camera's W is noise-free).
_PAPER_DISCS = [
    {"name": name, "x_m": x, "y_m": y, "radius_m": 0.1, "rgb": rgb}
    for name, x, y, rgb in (("red", 0.25, 0.0, [220, 40, 40]), ("green", 0.0, 0.25, [40, 190, 60]),
                            ("blue", -0.25, 0.0, [40, 70, 220]),
                            ("yellow", 0.0, -0.25, [230, 210, 40]))
]
PAPER_LIKE = {
    "vehicle": {"rotor_drag_per_s": 0.0},
    "physics": {"rotor_drag_per_s": 0.0, "vertical_drag_per_s": 0.0, "max_thrust_scale": 1.0,
                "max_thrust_run_std": 0.0, "trim_bias_m_s2": [0.0, 0.0],
                # the vehicle table's motors, not a real autopilot's SITL (docs/STANDIN.md)
                "motor_time_constant_ms": 30.0},
    # nor its attitude pipeline: the setpoint's attitude at once, unshaped
    "flight_control": {"attitude_input_tc_s": 0.0, "setpoint_delay_ms": 0.0},
    # the paper's ideal camera: no sensor noise, and the rendered pixels themselves (no JPEG)
    "frames": {"noise_std": 0.0, "encoding": "raw"},
    "targets": {"blobs": _PAPER_DISCS},
    "camera": {"latency_ms": 0.0, "width_px": 1280, "height_px": 960, "fx_px": 500.0,
               "fy_px": 500.0, "cx_px": 639.5, "cy_px": 479.5},
    "estimator": {"flow_lowpass_hz": 1.0},
    "service": {"hover_estimator": {"enabled": False}, "hover_thrust_source": "config",
                "trim_compensation": False,
                # the paper's loop has no delay at all: no camera latency, and no tick of
                # processing time either (a classic lockstep peer, docs/LOCKSTEP.md)
                "lockstep_pipelined": False},
}


@pytest.fixture(scope="module")
def paper_gains(tmp_path_factory):
    # the paper's ideal camera: none of the realistic camera's defects (docs/CAMERA.md)
    return fly(tmp_path_factory, "paper", gains="paper", tables=PAPER_LIKE, servo_s=60.0,
               land=False, allow_mode_change=True, camera="ideal")


def _paper_reference_error(paper_gains, horizon_s: float) -> np.ndarray:
    """max |stand-in - `ibvs paper`| per axis over the first `horizon_s` after engagement, the
    reference (sim.paper.scenario.simulate) started from the engagement state."""
    from dataclasses import replace

    from companion.config import CONFIG_DIR, load
    from sim.paper.command import PaperConfig, scenario_from
    from sim.paper.scenario import simulate

    assert paper_gains.failure is None, paper_gains.failure
    truth = read_truth(paper_gains.truth_csv)
    log = read_companion_log(paper_gains.flight_log)
    t0 = log.t_engaged
    i0 = int(np.searchsorted(truth.t, t0))
    v0 = (truth.position[i0 + 1] - truth.position[i0 - 1]) / (truth.t[i0 + 1] - truth.t[i0 - 1])
    sc = replace(scenario_from(load(PaperConfig, CONFIG_DIR / "paper.toml")),
                 initial_position_m=truth.position[i0].copy(), initial_velocity_m_s=v0,
                 duration_s=horizon_s)
    ref = simulate(sc)
    err = trajectory_error(truth, ref.t, ref.position, t0, horizon_s)
    print(f"paper gains vs ibvs paper, max |error| x y z over {horizon_s:g} s: "
          f"{np.round(err, 3)}")
    return err


def test_paper_gains_follow_the_paper_run_for_25_s(paper_gains):
    """What holds in the full loop: docs/SCORING.md §7 (x, y within 0.2 m, z within 0.5 m), 25 s."""
    err = _paper_reference_error(paper_gains, 25.0)
    assert err[0] <= 0.2 and err[1] <= 0.2 and err[2] <= 0.5, err


def test_paper_gains_follow_the_paper_run_for_60_s(paper_gains):
    """docs/SCORING.md §7: over the first 60 s, x and y within 0.2 m and z within 0.5 m."""
    err = _paper_reference_error(paper_gains, 60.0)
    assert err[0] <= 0.2 and err[1] <= 0.2 and err[2] <= 0.5, err


# ------------------------------------------------------------------ failsafes


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    # engagement is at t ~ 9 s: the red disc vanishes 4 s later, in the middle of the servo
    faults = {"occlude_blobs": ["red"], "occlude_start_s": 13.0, "occlude_end_s": 16.0}
    return fly(tmp_path_factory, "occluded", tables={"faults": faults}, servo_s=20.0,
               allow_mode_change=True)


def test_occluded_blob_triggers_the_configured_failsafe_and_lands_safely(occluded):
    assert occluded.failure is None or "not settled" in occluded.failure, occluded.failure
    log = read_companion_log(occluded.flight_log)
    assert any("targets lost" in f for f in log.failsafes), log.failsafes
    truth = read_truth(occluded.truth_csv)
    after = truth.window(13.0, truth.t[-1])
    modes_after = {m for m, keep in zip(truth.mode, after, strict=True) if keep}
    assert "hold" in modes_after  # failsafe_action = "hold" (companion_default.toml)
    assert log.engagements == 1  # it never re-engages by itself
    flying = truth.window(log.t_engaged, occluded.plan_times["land"])
    assert not truth.on_ground[flying].any() and truth.depth[flying].min() > 0.5
    assert not truth.armed[-1] and truth.on_ground[-1]  # then landed and disarmed


@pytest.fixture(scope="module")
def pilot_takes_over(tmp_path_factory):
    events = [PlanEvent(6.0, "pilot_mode", "hold"), PlanEvent(9.0, "pilot_mode", "offboard")]
    return fly(tmp_path_factory, "pilot", events=events, servo_s=12.0, camera=IDEAL)


def test_pilot_mode_switch_disengages_within_one_setpoint_period(pilot_takes_over):
    r = pilot_takes_over
    assert r.failure is None, r.failure
    truth = read_truth(r.truth_csv)
    log = read_companion_log(r.flight_log)
    t_event = r.plan_times["event_pilot_mode"]
    i = next(i for i in range(len(truth.t)) if truth.t[i] >= t_event and truth.mode[i] == "hold")
    t_switch = truth.t[i]
    # The autopilot reports its mode in the 1 Hz HEARTBEAT: the companion cannot know before
    # the first one that shows HOLD (the ground-station link gets it at the same tick; our
    # clock may still read the tick before). Then: within one setpoint period (50 Hz).
    t_seen = next(t for t, mode in r.mode_log if t >= t_switch and mode == "hold")
    assert log.t_disengaged is not None
    assert t_switch <= log.t_disengaged <= t_seen + 0.02 + 0.02 + 1e-6, (t_switch, t_seen,
                                                                   log.t_disengaged)
    print(f"pilot switch at {t_switch:.2f} s, HEARTBEAT {t_seen:.2f} s, companion "
          f"disengaged {log.t_disengaged:.2f} s")
    assert log.engagements == 1  # back in OFFBOARD by the pilot: it never re-engages itself
    steps_after = [rec for rec in log.records if rec.get("kind") == "step"
                   and rec["t"] > log.t_disengaged + 0.02]
    assert steps_after and all(rec["setpoint"] != "control" for rec in steps_after)


@pytest.fixture(scope="module")
def companion_killed(tmp_path_factory):
    return fly(tmp_path_factory, "killed", events=[PlanEvent(8.0, "kill_companion")],
               observe_after_event_s=20.0, camera=IDEAL)


def test_killed_companion_hands_over_to_the_offboard_loss_failsafe(companion_killed):
    r = companion_killed
    assert r.failure is None, r.failure
    truth = read_truth(r.truth_csv)
    t_kill = r.plan_times["event_kill_companion"]
    after = np.flatnonzero(truth.t >= t_kill)
    assert truth.failsafe[after].any()  # the stand-in's offboard-loss failsafe
    assert truth.mode[-1] != "offboard"
    assert any("dropped" in text for _t, text in r.statustexts)  # the lockstep peer
    # safe: no crash while the failsafe flies (airborne or settled on the floor, slowly)
    moving = truth.window(t_kill, truth.t[-1])
    assert truth.tilt_deg[moving].max() < 40.0
    vz = np.gradient(truth.position[moving, 2], truth.t[moving])
    assert vz[truth.on_ground[moving]].max(initial=0.0) < 1.0


def test_a_crashed_stand_in_fails_the_flight_and_stops_the_companion(tmp_path_factory):
    r = fly(tmp_path_factory, "standin_crash", events=[PlanEvent(1.0, "kill_standin")],
            sim_limit_s=60.0, camera=IDEAL)
    assert not r.ok
    assert "stand-in exited" in r.failure
    assert r.exit_codes["stand-in"] == -9  # our SIGKILL
    assert r.exit_codes["companion"] is not None  # stopped by the demo, not left running


# ------------------------------------------------------------------ faults from the stand-in


FAULTS = {
    "packet_loss": {"faults": {"mavlink_loss": 0.1}},
    "frame_drops": {"faults": {"frame_drop": 0.1}},
    "heavier": {"physics": {"mass_scale": 1.15}},
}


# Under 10 % loss the plan's commands (arm, takeoff, mode) retry on the wall clock: the demo
# runs the lockstep at wall-clock pace while one is in flight (sim/demo/orchestrator.py), so the
# flight before engagement is the same every run.
@pytest.fixture(scope="module", params=sorted(FAULTS))
def faulty(request, tmp_path_factory):
    return request.param, fly(tmp_path_factory, request.param, tables=FAULTS[request.param],
                              land=False, camera=FAULT_CAMERA.get(request.param, "realistic"))


def test_converges_despite_the_fault(faulty):
    name, r = faulty
    s = scores(r)
    assert r.failure is None, r.failure
    assert s["settling_time_s"] is not None and s["settling_time_s"] <= 20.0, s
    assert s["final_position_error_m"] <= 0.05
    assert not s["ground_contact"] and s["failsafes"] == []


STRESS = {
    "latency_80ms": {"camera": {"latency_ms": 80.0}},
    # Gauss-Markov gusts (2 s time constant) of 1 m/s standard deviation per axis: gusts of
    # 2 m/s (2 sigma) every few seconds. A 2 m/s *standard deviation* blows the vehicle away
    # (README "Closed-loop flights": the climb saturates the thrust, vertical priority then
    # leaves no tilt to fight the wind).
    "gusts_2m_s": {"physics": {"gust_std_m_s": 1.0}},
}


@pytest.fixture(scope="module", params=sorted(STRESS))
def stressed(request, tmp_path_factory):
    return request.param, fly(tmp_path_factory, request.param, tables=STRESS[request.param],
                              land=False, servo_s=30.0,
                              camera=FAULT_CAMERA.get(request.param, "realistic"))


def test_stays_stable_under_stress(stressed):
    name, r = stressed
    assert r.failure is None, r.failure
    s = scores(r)
    assert not s["ground_contact"] and s["failsafes"] == []
    assert s["min_depth_m"] > 0.5
    truth = read_truth(r.truth_csv)
    last = truth.window(truth.t[-1] - 5.0, truth.t[-1])
    err = np.linalg.norm(truth.position[last] - np.array([0.0, 0.0, -1.0]), axis=1)
    print(f"{name}: error over the last 5 s: mean {err.mean():.3f} m, max {err.max():.3f} m")
    # bounded near the goal: stable (measured: latency 1-2 cm; gusts 0.19-0.26 m at worst)
    assert err.max() < 0.5


def test_a_signed_flight_converges_and_every_frame_both_ways_is_signed(tmp_path_factory):
    """`ibvs demo --signing`: the stand-in requires signatures (MAV_SIGN_CFG 1), the
    companion refuses unsigned frames; the .tlog holds the frames both ways."""
    result = fly(tmp_path_factory, "signed", signing_passphrase="correct horse battery")
    assert_tuned_flight(scores(result))
    assert result.flight_log is not None
    data = result.flight_log.with_suffix(".tlog").read_bytes()
    frames = signed = 0
    pos = 0
    while pos + 8 + 12 <= len(data):  # each record: 8-byte time, then one frame
        frame = data[pos + 8:]
        assert frame[0] == 0xFD, "a MAVLink 1 frame cannot be signed"
        size = 12 + frame[1] + (13 if frame[2] & 0x01 else 0)
        frames += 1
        signed += frame[2] & 0x01
        pos += 8 + size
    assert frames > 1000 and signed == frames


# ------------------------------------------------------------ strangers on the MAVLink port

HOSTILE = Path(__file__).resolve().parents[1] / "companion" / "hostile_peer.py"


def _truth_until(path: Path, t_end: float) -> list[bytes]:
    lines = path.read_bytes().split(b"\n")
    return [lines[0]] + [ln for ln in lines[1:] if ln and float(ln.split(b",", 1)[0]) <= t_end]


def test_strangers_on_the_companions_port_change_nothing(tmp_path_factory, px4_tuned):
    """Three processes pose as the autopilot on the real `ibvs run`'s UDP port for the whole
    flight, from take-off on (before the companion has heard its autopilot): tilted
    ATTITUDE_QUATERNION, a HEARTBEAT in HOLD, NaN attitudes, with the autopilot's ids. The
    companion pins the stand-in's address, so the flight is the unattacked one, row for row
    of the ground truth up to the end of the servo, and its plan at the same ticks."""
    from sim.demo.ports import choose_ports

    ports, _ = choose_ports(prefer_defaults=False)
    attackers = [subprocess.Popen([sys.executable, str(HOSTILE), str(ports.companion), mode,
                                   "--seconds", "120", "--rate-hz", "50"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
                 for mode in ("attq", "hold", "nan")]
    try:
        attacked = fly(tmp_path_factory, "px4_attacked", dialect="px4", ports=ports)
    finally:
        for proc in attackers:  # ours, by PID
            proc.terminate()
        for proc in attackers:
            proc.wait(timeout=10)
    assert all(proc.returncode is not None for proc in attackers)
    assert_tuned_flight(scores(attacked))
    # the attack reached the companion, which refused it (and said so)
    said = (attacked.out_dir / "companion.out").read_text(errors="replace")
    assert "refused messages carrying the autopilot's ids" in said
    assert max(attacked.plan_times.values()) == max(px4_tuned.plan_times.values())
    # Row for row through the servo, as tests/e2e/test_wire_attacks.py compares: after the
    # landing, the tick at which the vehicle disarms was seen to differ by a few ticks
    # between two unattacked-equivalent runs on a loaded host (its cause not yet found).
    end = px4_tuned.plan_times["servo_end"] - 0.2
    assert attacked.plan_times["servo_end"] == px4_tuned.plan_times["servo_end"]
    assert _truth_until(attacked.truth_csv, end) == _truth_until(px4_tuned.truth_csv, end)
