"""One closed-loop flight: `ibvs sim` and `ibvs run` as separate processes, real MAVLink.

`run_flight(FlightSpec) -> FlightResult` composes the parts: the ports (ports.py), the one
config file both processes read (flight_config.py), the two processes (processes.py), the
orchestrator that joins the stand-in's lockstep (orchestrator.py) and the flight plan it
runs (plan.py), then the scores (analysis.py).

Time: by default the stand-in runs in lockstep (docs/LOCKSTEP.md) and the orchestrator joins
it as a second peer on the stand-in's GCS link. Each plan action happens while the stand-in
waits for our acknowledgement of a tick, so it takes effect at that tick whatever the host's
load: the same seed gives the same flight. With `realtime` the stand-in runs at wall-clock
speed (live camera views on :8090 and :8091) and the plan follows the telemetry.
Under a MAVLink loss or delay fault, time runs at wall-clock pace while a plan command is
under way (`Orchestrator.ack`): the companion's command retries are timed on the wall clock.

Every failure (a process exits, the stand-in falls silent, a step of the plan is refused, the
time limits) ends both processes by their PIDs and is reported in `FlightResult.failure`.

A spec for a real SITL (`FlightSpec.autopilot`) is flown by sim/sitl/flight.py instead, with
the same plan, and scored by the same `finish_flight`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from sim.demo.flight_config import flight_config
from sim.demo.orchestrator import Orchestrator
from sim.demo.plan import Plan
from sim.demo.ports import Ports, choose_ports
from sim.demo.probe import CompanionProbe
from sim.demo.processes import Process, wait_for_tcp
from sim.demo.spec import (
    FlightFailed,
    FlightResult,
    FlightSpec,
    PlanEvent,
    gains_file,
)
from sim.demo.telemetry import Telemetry
from sim.scoring import Envelope

# the names callers import from here (tests, the sweep, `ibvs demo`)
__all__ = ["FlightResult", "FlightSpec", "PlanEvent", "gains_file", "run_flight"]


def run_flight(spec: FlightSpec) -> FlightResult:
    """Fly `spec`: start both processes, run the plan, stop both, score. Never raises for a
    failed flight (FlightResult.failure says what happened); raises ValueError for bad specs."""
    if spec.autopilot != "standin":
        from sim.sitl.flight import run_sitl_flight

        return run_sitl_flight(spec)
    say = spec.say or (lambda _text: None)
    out_dir = Path(spec.out_dir).resolve()  # the processes run in this folder
    spec.check()  # a clear error before anything starts
    for sub in ("truth", "companion"):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    ports, defaults = ((spec.ports, True) if spec.ports is not None
                       else choose_ports(spec.prefer_default_ports))
    if not defaults:
        say(f"default ports busy (a SITL or ground station?): using {ports.describe()}")
    sock_dir = Path(tempfile.mkdtemp(prefix="ibvs-demo-"))
    socket_path = sock_dir / "companion.sock"
    cfg_path = out_dir / "flight.toml"
    cfg_path.write_text(flight_config(spec, ports, out_dir, socket_path))
    env = {**os.environ, "IBVS_CONTROL_SOCKET": str(socket_path), "MAVLINK20": "1"}
    wall0 = time.monotonic()
    orch = Orchestrator(spec, ports, say)
    orch.probe = CompanionProbe(socket_path)
    tel = orch.telemetry
    plan = Plan(spec, socket_path, orch)
    sim = companion = None
    failure: str | None = None
    loop_wall = loop_sim = 0.0
    sim_argv = ["sim", "--config", str(cfg_path), "--seed", str(spec.seed), "--log",
                str(out_dir / "truth"), "--duration", f"{spec.sim_limit_s:g}"]
    if not spec.realtime:
        sim_argv += ["--lockstep", "--lockstep-peers", "2"]
    try:
        sim = Process("stand-in", sim_argv, out_dir / "standin.out", env)
        say(f"stand-in (pid {sim.pid}): ibvs sim --dialect {spec.dialect} "
            f"{'--lockstep' if not spec.realtime else '(real time)'} --seed {spec.seed}")
        orch.standin = sim
        wait_for_tcp(ports.frames, sim, 60.0)
        companion = Process("companion", ["run", "--config", str(cfg_path)],
                            out_dir / "companion.out", env)
        orch.companion = companion
        say(f"companion (pid {companion.pid}): ibvs run, gains {spec.gains}")
        say(f"ports: {ports.describe()}")
        if spec.realtime:
            say(f"live views: http://127.0.0.1:{ports.mjpeg}/ (camera), "
                f"http://127.0.0.1:{ports.debug_view}/ (companion)")

        def alive() -> None:
            for p in (sim, companion):
                if p.exited() is not None and not (p is companion and plan.companion_killed):
                    raise FlightFailed(f"the {p.name} exited (code {p.exited()}):\n{p.tail()}")
            if time.monotonic() - wall0 > spec.wall_limit_s:
                raise FlightFailed(f"wall-time limit of {spec.wall_limit_s:g} s reached in "
                                   f"phase {plan.phase}")

        lockstep = orch.join(60.0, alive)
        if lockstep == spec.realtime:
            raise FlightFailed("the stand-in's pacing is not the one asked for")
        say("joined the stand-in's lockstep" if lockstep else "stand-in runs in real time")
        loop_wall0, loop_sim0 = time.monotonic(), tel.t
        try:
            _loop(orch, plan, spec, alive)
        finally:
            # the flight from its first tick: the companion's start-up (imports, autopilot
            # set-up before it joins, while simulated time stands still) is not in it
            if orch.first_tick is not None:
                loop_sim0, loop_wall0 = orch.first_tick
            loop_wall = time.monotonic() - loop_wall0
            loop_sim = tel.t - loop_sim0
    except FlightFailed as exc:
        failure = str(exc)
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        orch.close()
        for p in (companion, sim):
            if p is not None:
                p.stop()
        shutil.rmtree(sock_dir, ignore_errors=True)
    return finish_flight(spec, out_dir, plan, tel, ports, orch.lockstep, (sim, companion),
                         failure, time.monotonic() - wall0, loop_sim, loop_wall,
                         orch.probe.timeouts if orch.probe is not None else 0)


def finish_flight(spec: FlightSpec, out_dir: Path, plan: Plan, tel: Telemetry, ports: Ports,
                  lockstep: bool, processes: tuple[Process | None, ...], failure: str | None,
                  wall_s: float, loop_sim: float, loop_wall: float, probe_timeouts: int = 0,
                  extra: Callable[[dict], dict] | None = None) -> FlightResult:
    """Score a finished flight (both processes stopped) and write summary.json; `extra`
    gives more summary entries from the summary (a SITL flight's own)."""
    truth_csv = out_dir / "truth" / "truth.csv"
    logs = sorted((out_dir / "companion").glob("flight-*.jsonl"))
    flight_log = logs[-1] if logs else None
    summary = None
    if failure is None or plan.engaged_at is not None:
        try:
            summary = score_flight(truth_csv, flight_log, plan, spec.envelope)
        except (ValueError, OSError) as exc:
            failure = failure or f"cannot score the flight: {exc}"
    if summary is not None:
        summary.update({"dialect": spec.dialect, "gains": spec.gains, "seed": spec.seed,
                        "lockstep": lockstep, "wall_s": round(wall_s, 2),
                        "sim_s": round(tel.t, 2),
                        "real_time_factor": round(loop_sim / loop_wall, 2) if loop_wall else None,
                        "plan_times_s": plan.times, "failure": failure,
                        "outcome": plan.outcome})
        if extra is not None:
            summary.update(extra(summary))
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if failure is None and plan.outcome is not None:
        failure = plan.outcome
    return FlightResult(ok=failure is None, failure=failure, summary=summary, out_dir=out_dir,
                        truth_csv=truth_csv if truth_csv.exists() else None,
                        flight_log=flight_log, ports=ports, lockstep=lockstep,
                        wall_s=wall_s, sim_s=tel.t, loop_wall_s=loop_wall,
                        loop_sim_s=loop_sim, plan_times=plan.times,
                        plan_wall_times=plan.wall_times,
                        statustexts=tel.statustexts, mode_log=tel.mode_log,
                        exit_codes={p.name: p.exited() for p in processes if p is not None},
                        commands=plan.commands, probe_timeouts=probe_timeouts)


def _loop(orch: Orchestrator, plan: Plan, spec: FlightSpec, alive: Callable[[], None]) -> None:
    tel = orch.telemetry
    silent_limit_s = 12.0  # the stand-in waits 5 s for a dead peer; more than that is a drop
    last_plan_t = -1.0
    while not plan.done:
        alive()
        msg = orch.conn.recv_match(blocking=True, timeout=0.2)
        now = time.monotonic()
        if msg is None:
            if now - orch.last_rx_wall > silent_limit_s:
                raise FlightFailed(f"the link to the stand-in dropped: nothing for "
                                   f"{silent_limit_s:g} s (phase {plan.phase})")
            continue
        orch.last_rx_wall = now
        tick = orch.handle(msg)
        if orch.lockstep:
            if tick is None:
                continue
            tel.t = max(tel.t, tick)
            if orch.first_tick is None:
                orch.first_tick = (tick, now)
            if tick < orch.acked_until - 1e-9:
                continue  # acknowledged ahead: the plan looks again at acked_until
            plan.on_tick(tick)
            # under wall-clock pacing (link faults) a running command gets every tick
            ahead = plan.quiet_ticks(tick, orch.tick_s, during_call=not orch.pace_commands)
            orch.ack(tick + ahead * orch.tick_s, command_running=plan.command_running())
        elif tel.t > last_plan_t:
            last_plan_t = tel.t
            plan.on_tick(tel.t)
        if tel.t > spec.sim_limit_s - 1.0:
            raise FlightFailed(f"simulated-time limit of {spec.sim_limit_s:g} s reached in "
                               f"phase {plan.phase}")


_VISION_END_MARGIN_S = 0.5  # ten ticks: more than the camera latency and the plan's stop


def _processed_at(record: dict) -> float:
    """When the companion processed a frame record: its exposure time plus its age."""
    return float(record.get("t", 0.0)) + float(record.get("age_ms") or 0.0) / 1000.0


def _image_size(out_dir: Path) -> tuple[int, int] | None:
    """The camera's image size from the flight's config (None when it cannot be read)."""
    from companion.config import ConfigError, read_toml

    try:
        camera = read_toml(out_dir / "flight.toml")["camera"]
        return int(camera["width_px"]), int(camera["height_px"])
    except (OSError, KeyError, ValueError, TypeError, ConfigError):
        return None


def score_flight(truth_csv: Path, flight_log: Path | None, plan: Plan, envelope: Envelope) -> dict:
    from sim.demo.analysis import read_companion_log, read_truth, summarize

    if flight_log is None:
        raise ValueError("no companion flight log")
    truth = read_truth(truth_csv)
    log = read_companion_log(flight_log)
    # the scores end where the pilot took over, when the plan scores until then
    t_end = (plan.times.get("event_pilot_mode") if plan.spec.score_until_pilot else None) \
        or plan.times.get("servo_end") or plan.times.get("done")
    summary = summarize(truth, log, t_end=t_end, envelope=envelope)
    centroids_csv = truth_csv.parent / "centroids.csv"
    if centroids_csv.exists():
        from sim.demo.vision_accuracy import read_centroid_truth, target_order, vision_accuracy

        rows = read_centroid_truth(centroids_csv)
        # frames processed well before the end of the scored window: after it the flight's
        # tail depends on when the processes are stopped (wall clock), and the records of its
        # last ticks may or may not be written by then; a seed must score the same every run
        last = None if t_end is None else t_end - _VISION_END_MARGIN_S
        frames = (r for r in log.records if r.get("kind") == "frame"
                  and (last is None or _processed_at(r) <= last))
        summary["vision"] = vision_accuracy(frames, rows, target_order(rows),
                                            _image_size(truth_csv.parent.parent)).as_dict()
    return summary
