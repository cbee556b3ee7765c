"""One flight of the scenario against a real SITL: the stand-in demo's plan and scoring
(sim/demo/plan.py, flight.py, analysis.py) with a real autopilot in the stand-in's place.

Processes, all in the output folder and stopped by their PIDs: the SITL (in a fresh folder
of its own: `ardupilot/` or `px4/`), the stand-in's camera following the simulator's true
state (`ibvs sim --follow URL --follow-truth`, which also writes truth/truth.csv) and the
companion (`ibvs run`). The demo's own link to the SITL (sim/sitl/peer.py) carries the plan's
telemetry, from the true state too. Everything runs on the wall clock (no lockstep), so a
flight depends on the host's load: run one at a time on a host with CPU to spare.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim.demo.flight import finish_flight
from sim.demo.flight_config import flight_config
from sim.demo.plan import Plan
from sim.demo.processes import Process, wait_for_tcp
from sim.demo.spec import FlightFailed, FlightResult, FlightSpec
from sim.sitl.launch import Autopilot, SitlSetup, find_sitl
from sim.sitl.peer import SitlPeer
from sim.sitl.pilot import disengage_summary, reported_version

# A real autopilot's position hold sits where its estimator says: PX4 SIH's wanders by
# 0.1-0.3 m (docs/SITL.md §5.2), so the plan takes the start within 0.3 m
SITL_START_TOLERANCE_M = 0.3
SITL_ARM_TRIES = 60  # ArduCopter refuses to arm for ~20-40 s, until its EKF uses the GPS
SILENT_LIMIT_S = 5.0  # nothing from the SITL for this long: it is gone
START_LIMIT_S = 30.0  # ... or, before its first message, it never came up


def sitl_spec_fields(autopilot: str, binary: str | Path | None = None, instance: int = 0,
                     copter_defaults: str | Path | None = None) -> dict:
    """FlightSpec fields of a flight against this SITL (SitlError, a ValueError, naming what
    is missing). The camera is the ideal one: the follow camera renders no other."""
    kind = Autopilot(autopilot)
    found = find_sitl(kind, binary, instance, copter_defaults)
    return {"autopilot": kind.value, "sitl_binary": found.binary,
            "sitl_instance": found.instance, "sitl_defaults": found.copter_defaults,
            "dialect": kind.dialect, "realtime": True, "camera": "ideal",
            "start_tolerance_m": SITL_START_TOLERANCE_M, "arm_tries": SITL_ARM_TRIES}


def sitl_of(spec: FlightSpec) -> SitlSetup:
    """The spec's SITL (SitlError, a ValueError, naming what is missing)."""
    return find_sitl(Autopilot(spec.autopilot), spec.sitl_binary, spec.sitl_instance,
                     spec.sitl_defaults)


def sitl_tables(spec: FlightSpec, sitl: SitlSetup) -> dict[str, dict]:
    """The flight config's tables for a SITL, over the spec's own: the companion on the
    SITL's API link and the follow camera's frames, hover thrust from the autopilot."""
    service = {"autopilot_address": sitl.autopilot_address,
               "autopilot_system_id": sitl.system_id,
               "hover_thrust_source": "autopilot"}
    tables = {**spec.tables}
    tables["service"] = {**tables.get("service", {}), **service}
    # the vehicle rests under the start, as the stand-in spawns it
    tables["scenario"] = {"spawn_ned_m": [float(spec.start_ned_m[0]),
                                          float(spec.start_ned_m[1]), 0.0]}
    return tables


def tree_version(binary: Path) -> str:
    """`git describe` of the tree the binary was built in (<tree>/build/<board>/bin/x)."""
    tree = binary.parents[3] if len(binary.parents) > 3 else binary.parent
    try:
        out = subprocess.run(["git", "-C", str(tree), "describe", "--always", "--tags"],
                             capture_output=True, text=True, timeout=20, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip()


def _wait_for_socket(path: Path, alive: Callable[[], None], timeout_s: float = 60.0) -> None:
    """Until the companion's control socket exists (it is up): the plan talks to it."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        alive()
        if time.monotonic() > deadline:
            raise FlightFailed(f"the companion did not open its control socket in "
                               f"{timeout_s:g} s")
        time.sleep(0.2)


@dataclass(frozen=True)
class SitlRun:
    """A SITL flight's files and settings, before anything starts."""

    spec: FlightSpec  # as flown: real time, the SITL's tables
    sitl: SitlSetup
    out_dir: Path
    sitl_dir: Path  # the SITL's own working folder
    cfg_path: Path  # the one TOML file the camera and the companion read
    socket_path: Path  # the companion's control socket
    env: dict[str, str]


def prepare(spec: FlightSpec) -> SitlRun:
    """The output folder cleaned and the flight's config written (ValueError for a bad spec
    or a SITL that cannot be found)."""
    spec.check()
    sitl = sitl_of(spec)
    out_dir = Path(spec.out_dir).resolve()
    sitl_dir = out_dir / ("px4" if sitl.autopilot == Autopilot.PX4_SITL else "ardupilot")
    for sub in ("truth", "companion", sitl_dir.name):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    sitl_dir.mkdir(parents=True)
    (out_dir / "truth").mkdir()
    socket_path = Path(tempfile.mkdtemp(prefix="ibvs-sitl-")) / "companion.sock"
    cfg_path = out_dir / "flight.toml"
    flown = dataclasses.replace(spec, realtime=True, tables=sitl_tables(spec, sitl))
    cfg_path.write_text(flight_config(flown, sitl.ports(), out_dir, socket_path))
    env = {**os.environ, "IBVS_CONTROL_SOCKET": str(socket_path), "MAVLINK20": "1"}
    return SitlRun(flown, sitl, out_dir, sitl_dir, cfg_path, socket_path, env)


def start_autopilot_and_camera(run: SitlRun, say: Callable[[str], None]
                               ) -> tuple[Process, Process]:
    """The SITL, then the follow camera on the simulator's true state, once its frame
    server is up (FlightFailed if either exits at start; stop both by their PIDs)."""
    sitl = run.sitl
    autopilot = Process(sitl.autopilot.value, sitl.argv(run.sitl_dir), run.out_dir / "sitl.out",
                        sitl.env(run.env), program=True, cwd=run.sitl_dir, own_session=True)
    say(f"{sitl.autopilot} (pid {autopilot.pid}): {sitl.binary} instance {sitl.instance}")
    camera = Process("follow camera", [
        "sim", "--config", str(run.cfg_path), "--seed", str(run.spec.seed), "--follow",
        f"udpin:127.0.0.1:{sitl.follow_port}", "--follow-truth",
        "--log", str(run.out_dir / "truth")], run.out_dir / "camera.out", run.env,
        own_session=True)
    try:
        wait_for_tcp(sitl.ports().frames, camera, 60.0)
    except FlightFailed:
        camera.stop()
        autopilot.stop()
        raise
    say(f"follow camera (pid {camera.pid}): the simulator's true pose, frames tcp "
        f"{sitl.ports().frames}, view http://127.0.0.1:{sitl.ports().mjpeg}/")
    return autopilot, camera


def run_sitl_flight(spec: FlightSpec) -> FlightResult:
    """Fly `spec` against its SITL; never raises for a failed flight (FlightResult.failure),
    ValueError for a bad spec or a SITL that cannot be found."""
    say = spec.say or (lambda _text: None)
    run = prepare(spec)
    flown, sitl, out_dir, socket_path = run.spec, run.sitl, run.out_dir, run.socket_path
    cfg_path, env, ports = run.cfg_path, run.env, sitl.ports()
    wall0 = time.monotonic()
    peer = SitlPeer(flown, sitl, say)
    tel = peer.telemetry
    plan = Plan(flown, socket_path, peer)
    processes: list[Process] = []
    failure: str | None = None
    loop_wall = loop_sim = 0.0
    version = tree_version(sitl.binary)
    say(f"{sitl.autopilot} version {version}")
    try:
        autopilot, camera = start_autopilot_and_camera(run, say)
        processes += [autopilot, camera]
        peer.sitl_process = autopilot
        companion = Process("companion", ["run", "--config", str(cfg_path)],
                            out_dir / "companion.out", env, own_session=True)
        processes.append(companion)
        peer.companion = companion
        say(f"companion (pid {companion.pid}): ibvs run, gains {spec.gains}, API port "
            f"{sitl.companion_port}")

        def alive() -> None:
            for p in processes:
                if p.exited() is not None and not (p is companion and plan.companion_killed):
                    raise FlightFailed(f"the {p.name} exited (code {p.exited()}):\n{p.tail()}")
            if time.monotonic() - wall0 > spec.wall_limit_s:
                raise FlightFailed(f"wall-time limit of {spec.wall_limit_s:g} s reached in "
                                   f"phase {plan.phase}")
            limit = SILENT_LIMIT_S if peer.heard else START_LIMIT_S
            if time.monotonic() - peer.last_rx_wall > limit:
                raise FlightFailed(f"nothing from the {sitl.autopilot} on "
                                   f"{sitl.demo_url} for {limit:g} s (phase {plan.phase})")

        _wait_for_socket(socket_path, alive)
        loop_wall0 = peer.last_rx_wall = time.monotonic()
        last_t = -1.0
        while not plan.done:
            alive()
            peer.poll(0.05)
            if tel.t > last_t:
                last_t = tel.t
                plan.on_tick(tel.t)
            if tel.t > spec.sim_limit_s:
                raise FlightFailed(f"time limit of {spec.sim_limit_s:g} s of the autopilot's "
                                   f"clock reached in phase {plan.phase}")
        loop_wall = time.monotonic() - loop_wall0
        loop_sim = loop_wall  # real time
    except FlightFailed as exc:
        failure = str(exc)
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        peer.close()
        for p in reversed(processes):
            p.stop()
        shutil.rmtree(socket_path.parent, ignore_errors=True)

    def extra(summary: dict) -> dict:
        return {"autopilot": sitl.autopilot.value, "autopilot_version": version,
                "sitl_instance": sitl.instance, **reported_version(out_dir),
                **disengage_summary(out_dir, peer.pilot_switches, tel.mode_log)}

    return finish_flight(flown, out_dir, plan, tel, ports, False, tuple(processes), failure,
                         time.monotonic() - wall0, loop_sim, loop_wall, extra=extra)
