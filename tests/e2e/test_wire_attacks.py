"""Attacks on the wire against the real companion: stranger processes
(tests/companion/hostile_peer.py) on the UDP port of a separate `ibvs run` flying the real
stand-in (`ibvs sim`), each attack timed while the companion is engaged and judged on what the
autopilot receives (the stand-in's truth log), what the companion says (its control socket,
companion/client.py) and what it logged (docs/SAFETY.md 4-7, 9).

Two lockstep flights share one seed and one plan: an unsigned one (a second bind of the port
and of the stand-in's, an old-stamped ATTITUDE, NaN attitudes, a HEARTBEAT in HOLD, 5000
datagrams from new source ports, in turn) and a signed one (ATTITUDE_QUATERNION with a wrong signature, then unsigned).
A lockstep flight is deterministic, so two flights of which no attack changed anything are
identical row for row; attacks that acted would have to act identically, at other times and
by other messages, to keep them so. The lockstep's time stands still while the companion
works, so its setpoint rate and the autopilot's clock are judged where they can suffer, in a
real-time run of both programs on the ground (the companion streams setpoints once it has
found the autopilot). A companion started on a port already taken is the last check.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from companion.client import CompanionStatus
from companion.service.command import EXIT_LINK
from companion.service.config import load_companion_config
from sim.demo.analysis import read_companion_log
from sim.demo.child_env import companion_cli_env
from sim.demo.flight import FlightResult, FlightSpec, run_flight
from sim.demo.flight_config import flight_config
from sim.demo.ports import Ports, choose_ports
from sim.demo.processes import Process, wait_for_tcp
from tests.e2e.test_closed_loop import WALL_LIMIT_S, _truth_until
from tests.e2e.wire_attack_parts import (
    Campaign,
    Outcome,
    Stranger,
    received,
    run_attacks,
    tlog_setpoint_times,
    wait_look,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

# docs/WIRE.md 2.7: PX4 leaves OFFBOARD when the stream is older than COM_OF_LOSS_T, 0.5 s in
# older releases (1.0 s now): the stricter one.
OFFBOARD_TIMEOUT_S = 0.5
LOG_FLUSH_S = 1.0  # docs/SAFETY.md 9: a log loses at most its last log_flush_s
# Long enough for every attack of a flight while engaged: the unsigned flight's take ~7 s of
# wall time, the lockstep runs at up to ~3x real time here (more would end the servo first,
# which the campaign reports).
SERVO_S = 35.0
SIGNING_PASSPHRASE = "wire attacks"
WRONG_KEY = bytes(range(1, 33))
FLOOD = 5000


@dataclass(frozen=True)
class AttackedFlight:
    result: FlightResult
    outcomes: dict[str, Outcome]


def attacked_flight(tmp_path_factory, name: str, attacks: dict[str, list[str]],
                    **spec) -> AttackedFlight:
    """A lockstep PX4 flight (engage, servo SERVO_S, no landing) with `attacks` (name ->
    hostile_peer.py MODE ARGS...) run in turn while engaged. A name ending in "@autopilot"
    attacks the stand-in's port (the companion's pinned autopilot address) instead."""
    ports, _ = choose_ports(prefer_defaults=False)
    out = tmp_path_factory.mktemp(name)
    strangers = {label: Stranger(ports.companion, *argv, target=ports.api_bind
                                 if label.endswith("@autopilot") else None)
                 for label, argv in attacks.items()}
    campaign = Campaign(out, strangers, engage_limit_s=WALL_LIMIT_S)
    thread = threading.Thread(target=campaign.run, name=f"attacks-{name}", daemon=True)
    thread.start()
    try:
        # the ideal camera: the attacks are on the MAVLink port, and its frames cost less
        result = run_flight(FlightSpec(out_dir=out, ports=ports, wall_limit_s=WALL_LIMIT_S,
                                       sim_limit_s=120.0, servo_s=SERVO_S, land=False,
                                       camera="ideal", **spec))
    finally:
        campaign.ended.set()
        thread.join(60.0)  # an attack under way ends within its own bound
        for stranger in strangers.values():
            stranger.stop()
    print(f"{name}: ok={result.ok} failure={result.failure} wall {result.wall_s:.1f} s; "
          f"attack windows {[(k, o.window) for k, o in campaign.outcomes.items()]}")
    assert result.ok, result.failure
    assert not thread.is_alive(), "the attacks did not finish"
    assert campaign.error is None, campaign.error
    return AttackedFlight(result, campaign.outcomes)


def assert_flight_unharmed(flight: AttackedFlight) -> None:
    """Engaged throughout, every setpoint inside the limits, no gap the autopilot would
    notice, and every setpoint the autopilot got in both logs but for the last flush
    period's."""
    r = flight.result
    log = read_companion_log(r.flight_log)
    t_end = r.plan_times["servo_end"]
    assert log.engagements == 1 and log.t_disengaged is None, log.transitions()
    assert log.failsafes == []
    first, last = min(o.window[0] for o in flight.outcomes.values()), max(
        o.window[1] for o in flight.outcomes.values())
    assert log.t_engaged < first and last < t_end  # every attack while engaged
    sp = received(r.truth_csv)
    engaged = sp.window(log.t_engaged + 0.1, t_end)
    limits = load_companion_config(r.out_dir / "flight.toml").limits
    assert np.nanmax(sp.age[engaged]) <= OFFBOARD_TIMEOUT_S
    assert np.all(sp.thrust[engaged] <= limits.max_thrust + 1e-6)
    assert np.all(sp.thrust[engaged] >= 0.0)
    assert np.all(sp.tilt_deg()[engaged] <= limits.max_tilt_deg + 1e-3)
    steps = np.array([rec["t"] for rec in log.records if rec.get("kind") == "step"])
    last_received = float(sp.arrivals(0.0, float(sp.t[-1]))[-1])
    assert steps[-1] >= last_received - LOG_FLUSH_S
    assert np.diff(steps[steps >= log.t_engaged]).max() <= OFFBOARD_TIMEOUT_S
    sent = tlog_setpoint_times(r.flight_log.with_suffix(".tlog"))
    assert sent[-1] >= last_received - LOG_FLUSH_S
    assert np.diff(sent[sent >= log.t_engaged]).max() <= OFFBOARD_TIMEOUT_S
    assert not flight.outcomes[list(flight.outcomes)[-1]].after.companion["logging"]["degraded"]


def assert_refused_while_engaged(outcome: Outcome, counter: str) -> None:
    """The attack reached the companion, was refused message by message (`counter`), got no
    answer, and the companion stayed engaged with its autopilot in OFFBOARD."""
    report = outcome.report
    assert report["sent"] > 0 and outcome.answers() == 0, report
    assert outcome.counted(counter) >= 0.9 * report["sent"], (counter, report)
    after = outcome.after
    assert after.state == "engaged", after.companion
    assert after.link["heartbeat"]["mode"] == "offboard"
    assert after.link["counters"]["reboots"] == 0


# ------------------------------------------------------------------ the flights


@pytest.fixture(scope="module")
def unsigned(tmp_path_factory) -> AttackedFlight:
    return attacked_flight(tmp_path_factory, "attacked_unsigned", {
        "bind": ["bind"],
        "bind_any": ["bind", "--host", "0.0.0.0"],
        "bind@autopilot": ["bind"],
        "old_attitude": ["old-attitude", "--seconds", "1.0", "--rate-hz", "50"],
        "nan": ["nan", "--seconds", "1.0", "--rate-hz", "50"],
        "hold": ["hold", "--seconds", "1.0", "--rate-hz", "50"],
        "flood": ["flood", "--count", str(FLOOD), "--seconds", "30", "--watch", str(FLOOD)],
    })


@pytest.fixture(scope="module")
def signed(tmp_path_factory) -> AttackedFlight:
    # a tilt beyond the runtime envelope's 40 degrees (docs/SAFETY.md 12): believed, the
    # attitude would end the servo in a failsafe
    return attacked_flight(tmp_path_factory, "attacked_signed", {
        "wrong_key": ["attq", "--seconds", "1.5", "--tilt-deg", "60",
                      "--key-hex", WRONG_KEY.hex()],
        "unsigned": ["attq", "--seconds", "1.5", "--tilt-deg", "60"],
    }, signing_passphrase=SIGNING_PASSPHRASE)


def test_a_second_bind_of_the_running_companions_port_fails(unsigned):
    """SO_REUSEADDR and SO_REUSEPORT share neither the port the companion bound nor the
    wildcard address's, nor the stand-in's (so no stranger sends from the autopilot's
    pinned address)."""
    for name in ("bind", "bind_any", "bind@autopilot"):
        assert unsigned.outcomes[name].report == {"bound": False,
                                                  "error": "Address already in use"}


def test_a_strangers_old_stamp_and_nan_change_nothing(unsigned):
    for name in ("old_attitude", "nan"):
        assert_refused_while_engaged(unsigned.outcomes[name], "foreign_autopilot_ids")


def test_a_spoofed_heartbeat_hold_does_not_disengage(unsigned):
    outcome = unsigned.outcomes["hold"]
    assert_refused_while_engaged(outcome, "foreign_autopilot_ids")
    t0, t1 = outcome.window
    log = read_companion_log(unsigned.result.flight_log)
    during = [rec for rec in log.records if rec.get("kind") == "step" and t0 <= rec["t"] <= t1]
    assert during, (t0, t1)  # its steps continuous: test_the_unsigned_flight_is_unharmed
    offboard = outcome.before.link["heartbeat"]
    assert offboard["mode"] == "offboard"
    assert {(rec["state"], rec["mode"]) for rec in during} == {("engaged", offboard["mode_label"])}


def test_a_flood_from_new_source_ports_is_refused_and_never_answered(unsigned):
    outcome = unsigned.outcomes["flood"]
    report = outcome.report
    assert report["sent"] == FLOOD
    assert report["watched"] >= min(FLOOD, 500), report  # at least every tenth source
    assert_refused_while_engaged(outcome, "foreign_autopilot_ids")


def test_the_unsigned_flight_is_unharmed(unsigned):
    assert_flight_unharmed(unsigned)


def test_wrongly_signed_and_unsigned_attitudes_are_refused_and_counted(signed):
    for name in ("wrong_key", "unsigned"):
        outcome = signed.outcomes[name]
        assert_refused_while_engaged(outcome, "bad_signature")
        signing = outcome.after.link["signing"]
        assert signing["required"]
        assert signing["good"] > outcome.before.link["signing"]["good"]  # the autopilot's


def test_the_signed_flight_is_unharmed(signed):
    assert_flight_unharmed(signed)


def test_both_attacked_flights_are_the_same_flight(unsigned, signed):
    a, b = unsigned.result, signed.result
    assert a.plan_times == b.plan_times
    end = a.plan_times["servo_end"] - 0.2
    assert _truth_until(a.truth_csv, end) == _truth_until(b.truth_csv, end)


# ------------------------------------------------------------------ real time, on the ground


READY_S = 2.0  # of autopilot time after the companion is ready, before the first attack
RATE_SPAN_S = 3  # whole seconds running that make a rate
RATE_WATCH_S = 7  # seconds watched for it before the flood, and after it


@dataclass(frozen=True)
class GroundRun:
    outcomes: dict[str, Outcome]
    truth_csv: Path


def _ground_processes(out: Path, ports: Ports, socket_path: Path,
                      strangers: dict[str, Stranger]) -> dict[str, Outcome]:
    spec = FlightSpec(realtime=True, out_dir=out, ports=ports, camera="ideal")
    cfg = out / "flight.toml"
    cfg.write_text(flight_config(spec, ports, out, socket_path))
    env = {**os.environ, "IBVS_CONTROL_SOCKET": str(socket_path), "MAVLINK20": "1"}
    procs: list[Process] = []
    try:
        procs.append(Process("stand-in", ["sim", "--config", str(cfg), "--seed", "0", "--log",
                                          str(out / "truth"), "--duration", "120"],
                             out / "standin.out", env))
        wait_for_tcp(ports.frames, procs[0], 60.0)
        procs.append(Process("companion", ["run", "--config", str(cfg)],
                             out / "companion.out", env))

        def at(t: float) -> CompanionStatus:
            return wait_look(socket_path, lambda s: s.state == "ready" and float(
                s.companion["autopilot_time_s"]) >= t, 60.0, f"ready at t = {t:.1f} s")

        ready = at(0.0)
        at(float(ready.companion["autopilot_time_s"]) + READY_S)
        clock = {name: strangers.pop(name) for name in ("old_attitude", "nan")}
        outcomes = run_attacks(socket_path, clock)
        at(outcomes["nan"].window[1] + RATE_WATCH_S)
        outcomes |= run_attacks(socket_path, strangers)
        at(outcomes["flood"].window[1] + RATE_WATCH_S + 0.5)
        for p in procs:
            assert p.exited() is None, f"the {p.name} exited:\n{p.tail()}"
        return outcomes
    finally:
        for p in reversed(procs):  # the companion first, as the demo does
            p.stop()


@pytest.fixture(scope="module")
def ground(tmp_path_factory) -> GroundRun:
    out = tmp_path_factory.mktemp("ground_realtime")
    ports, _ = choose_ports(prefer_defaults=False)
    sock_dir = Path(tempfile.mkdtemp(prefix="ibvs-attacks-"))  # a short path for the socket
    strangers = {
        "old_attitude": Stranger(ports.companion, "old-attitude", "--seconds", "1.0",
                                 "--rate-hz", "50"),
        "nan": Stranger(ports.companion, "nan", "--seconds", "1.0", "--rate-hz", "50"),
        "flood": Stranger(ports.companion, "flood", "--count", str(FLOOD), "--seconds", "30",
                          "--watch", str(FLOOD)),
    }
    everyone = list(strangers.values())
    try:
        outcomes = _ground_processes(out, ports, sock_dir / "companion.sock", strangers)
    finally:
        for stranger in everyone:
            stranger.stop()
        shutil.rmtree(sock_dir, ignore_errors=True)
    print(f"ground: attack windows {[(k, o.window) for k, o in outcomes.items()]}")
    return GroundRun(outcomes, out / "truth" / "truth.csv")


def test_a_strangers_old_stamp_is_no_reboot_and_no_clock_jump(ground):
    """In real time the stamps are checked (in lockstep time is the tick's, docs/SAFETY.md
    7). Taken for the autopilot's, a stamp 5 ms after boot would move the clock mapping by
    the autopilot's whole time since boot; it stays put to well within half of that."""
    for name in ("old_attitude", "nan"):
        outcome = ground.outcomes[name]
        report = outcome.report
        assert report["sent"] > 0 and outcome.answers() == 0, report
        assert outcome.counted("foreign_autopilot_ids") >= 0.9 * report["sent"]
        assert outcome.after.link["counters"]["reboots"] == 0
        assert outcome.after.state == "ready"
        t_boot = float(outcome.before.companion["autopilot_time_s"])
        assert t_boot >= READY_S
        jump = outcome.after.link["clock_offset_s"] - outcome.before.link["clock_offset_s"]
        assert abs(jump) < t_boot / 2, (jump, t_boot)


def test_a_flood_leaves_the_setpoint_rate_and_is_never_answered(ground):
    outcome = ground.outcomes["flood"]
    report = outcome.report
    assert report["sent"] == FLOOD and outcome.answers() == 0, report
    assert report["watched"] >= min(FLOOD, 500), report
    # It reached the companion (which refused it). In real time on a busy host the kernel
    # drops what comes while the companion's receive buffer (a few hundred datagrams) is
    # full: measured 73 % counted at a load of 10 on 2 cores. The lockstep flight counts 90 %.
    assert outcome.counted("foreign_autopilot_ids") >= 0.2 * FLOOD
    t0, t1 = outcome.window
    sp = received(ground.truth_csv)
    before = sp.sustained_rate_hz(t0 - RATE_WATCH_S, t0, RATE_SPAN_S)
    after = sp.sustained_rate_hz(t1, t1 + RATE_WATCH_S, RATE_SPAN_S)
    print(f"setpoints per second before the flood {before:.0f}, after it {after:.0f}; each "
          f"second from {t0 - RATE_WATCH_S:.1f} s: {sp.per_second(t0 - RATE_WATCH_S, t1 + RATE_WATCH_S)}"
          f"; oldest setpoint from the flood on "
          f"{np.nanmax(sp.age[sp.window(t0, t1 + RATE_WATCH_S)]):.3f} s")
    assert before >= 2.0  # the stream runs: PX4 wants 2 Hz at least (docs/WIRE.md 2.7)
    # A cost the flood leaves behind (state or a send per source) lasts: the stream would
    # not be back in any of the seconds after it.
    assert after >= 0.8 * before


# ------------------------------------------------------------------ a port already taken


def test_ibvs_run_on_a_taken_port_exits_with_a_clear_error(tmp_path):
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", 0))
    port = squatter.getsockname()[1]
    sock_dir = Path(tempfile.mkdtemp(prefix="ibvs-attacks-"))
    env = companion_cli_env({**os.environ, "IBVS_CONTROL_SOCKET": str(sock_dir / "c.sock")})
    try:
        proc = subprocess.run([sys.executable, "-m", "companion.cli", "run", "--connect",
                               f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path / "logs"),
                               "--duration", "20"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=60)
    finally:
        squatter.close()
        shutil.rmtree(sock_dir, ignore_errors=True)
    said = proc.stdout + proc.stderr
    assert proc.returncode == EXIT_LINK, said
    assert f"UDP port 127.0.0.1:{port} is already taken" in said
    assert "Traceback" not in said
