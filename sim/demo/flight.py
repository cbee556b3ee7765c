"""One closed-loop flight: `ibvs sim` and `ibvs run` as separate processes, real MAVLink.

The flight plan (PX4: arm, take off to the start's height, wait for the position hold to
settle at the start (`FlightSpec.start_ned_m`, by default the paper's (2, 1.5, -3); the
stand-in spawns the vehicle on the floor below it), `ibvs mode offboard`, `ibvs engage`,
servo to the goal (0, 0, -1), hold, `ibvs mode land`, disarm; ArduPilot: GUIDED first, then
GUIDED_NOGPS) is issued through the same code path as the `ibvs` commands (companion/cli.py
-> the companion's control socket).

Time: by default the stand-in runs in lockstep (docs/LOCKSTEP.md) and this orchestrator joins
it as a second peer on the stand-in's GCS link. Each plan action happens while the stand-in
waits for our acknowledgement of a tick, so it takes effect at that tick whatever the host's
load: the same seed gives the same flight. With `realtime` the stand-in runs at wall-clock
speed (live camera views on :8090 and :8091) and the plan follows the telemetry.
Under a MAVLink loss or delay fault, time runs at wall-clock pace while a plan command is
under way (`Orchestrator.ack`): the companion's command retries are timed on the wall clock.

Every failure (a process exits, the stand-in falls silent, a step of the plan is refused, the
time limits) ends both processes by their PIDs and is reported in `FlightResult.failure`.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from companion.config import CONFIG_DIR  # noqa: E402
from sim.demo.child_env import companion_cli_env  # noqa: E402
from sim.demo.probe import CompanionProbe  # noqa: E402

START_NED_M = (2.0, 1.5, -3.0)
GOAL_NED_M = (0.0, 0.0, -1.0)
GAINS_FILES = {"tuned": CONFIG_DIR / "gains_tuned.toml", "paper": CONFIG_DIR / "gains_paper.toml"}
ORCHESTRATOR_IDS = (255, 190)  # a ground station's ids (MAVProxy/QGC)
OFFBOARD_MODES = ("offboard", "guided_nogps")  # where the companion flies (PX4, ArduPilot)
# Wall time given to the companion to finish a tick before a command is sent in it, and to
# forward the command before we acknowledge the tick, when its control socket cannot tell
# us (sim/demo/probe.py); the bounds on asking it.
COMPANION_SETTLE_S = 0.05
COMMAND_HOLD_S = 0.15
STEPPED_WAIT_S = 1.0
DISPATCH_WAIT_S = 1.0
# Where nothing can happen for a while (waiting for the position hold, servoing, landing),
# we acknowledge this far ahead and look again then: the stand-in need not wait for us on
# every tick. The plan's checks then run every LOOK_AHEAD_S of simulated time.
LOOK_AHEAD_S = 0.2
# Wall time we wait for a command's CLI thread once the telemetry shows its effect.
CONFIRM_WAIT_S = 0.5  # below the companion's 1 s lockstep stall fallback


# ------------------------------------------------------------------------------ ports


@dataclass(frozen=True)
class Ports:
    api_bind: int = 14580  # the stand-in's API link binds this ...
    companion: int = 14540  # ... and sends here (`ibvs run` binds it)
    gcs_bind: int = 18570  # the stand-in's GCS link binds this ...
    gcs: int = 14550  # ... and sends here (this orchestrator listens)
    frames: int = 5610  # raw frames, TCP
    mjpeg: int = 8090  # the stand-in's camera live view (realtime only)
    debug_view: int = 8091  # the companion's debug view (realtime only)

    def describe(self) -> str:
        return (f"MAVLink API {self.api_bind}->{self.companion}, GCS {self.gcs_bind}->{self.gcs}, "
                f"frames tcp {self.frames}, views :{self.mjpeg} :{self.debug_view}")


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _free_port(kind: int, taken: set[int]) -> int:
    while True:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in taken:
            taken.add(port)
            return port


def choose_ports(prefer_defaults: bool = True) -> tuple[Ports, bool]:
    """The default ports when all are free, else fresh free ones; (ports, defaults used)."""
    default = Ports()
    udp = (default.api_bind, default.companion, default.gcs_bind, default.gcs)
    tcp = (default.frames, default.mjpeg, default.debug_view)
    if prefer_defaults and all(_port_free(p, socket.SOCK_DGRAM) for p in udp) and all(
            _port_free(p, socket.SOCK_STREAM) for p in tcp):
        return default, True
    taken: set[int] = set()
    u = [_free_port(socket.SOCK_DGRAM, taken) for _ in udp]
    t = [_free_port(socket.SOCK_STREAM, taken) for _ in tcp]
    return Ports(*u, *t), False


# ------------------------------------------------------------------------------ the spec


@dataclass(frozen=True)
class PlanEvent:
    """A scripted disturbance, `after_s` seconds of simulated time after engagement.

    action: "pilot_mode" (the pilot switches the autopilot to mode `arg` from the ground
    station link, not through the companion), "kill_companion" (SIGKILL to `ibvs run`) or
    "kill_standin" (SIGKILL to `ibvs sim`: the flight fails).
    """

    after_s: float
    action: str
    arg: str = ""


@dataclass
class FlightSpec:
    dialect: str = "px4"
    gains: str = "tuned"  # "tuned", "paper" or a TOML file with a [gains] table
    seed: int = 0
    realtime: bool = False
    out_dir: Path = Path("out/demo")
    # Extra TOML tables for the generated config, merged over the defaults, e.g.
    # {"faults": {"frame_drop": 0.1}, "physics": {"rotor_drag_per_s": 0.0}}.
    tables: dict[str, dict] = field(default_factory=dict)
    # Where the companion engages: the stand-in spawns the vehicle below it on the floor
    # (`[scenario] spawn_ned_m`) and the autopilot takes off to its height.
    start_ned_m: tuple[float, float, float] = START_NED_M
    takeoff_alt_m: float | None = None  # None: the start's height above the floor
    start_tolerance_m: float = 0.15
    hold_s: float = 10.0  # hold after settling (5 % band) before landing
    servo_s: float | None = None  # fly exactly this long after engagement instead
    max_servo_s: float = 60.0  # give up on settling after this long
    events: list[PlanEvent] = field(default_factory=list)
    # A mode change while the companion flies is a failure unless expected (a failsafe test)
    allow_mode_change: bool = False
    observe_after_event_s: float = 15.0  # after a kill: watch the autopilot this long
    land: bool = True
    sim_limit_s: float = 240.0
    wall_limit_s: float = 600.0
    prefer_default_ports: bool = True
    # Lockstep at wall-clock pace while a plan command runs (None: when a MAVLink loss or
    # delay fault is configured). See Orchestrator.ack.
    pace_commands: bool | None = None
    say: Callable[[str], None] | None = None  # progress lines (None: silent)

    def link_faults(self) -> bool:
        """A MAVLink loss or delay fault is configured (spec.tables["faults"])."""
        f = self.tables.get("faults", {})
        return any(float(f.get(key, 0.0) or 0.0) > 0.0
                   for key in ("mavlink_loss", "mavlink_delay_ms", "mavlink_jitter_ms"))

    def paces_commands(self) -> bool:
        return self.link_faults() if self.pace_commands is None else self.pace_commands

    def takeoff_altitude_m(self) -> float:
        return -self.start_ned_m[2] if self.takeoff_alt_m is None else self.takeoff_alt_m

    def check(self) -> None:
        """Raise ValueError naming what is wrong with this spec (before anything starts)."""
        if self.dialect not in ("px4", "ardupilot"):
            raise ValueError(f"dialect must be px4 or ardupilot, got {self.dialect!r}")
        gains_file(self.gains)
        start = tuple(self.start_ned_m)
        if len(start) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                      for v in start):
            raise ValueError(f"start_ned_m must be 3 finite numbers (NED, m), got {start!r}")
        if not 0.5 <= self.takeoff_altitude_m() <= 100.0:
            raise ValueError(f"the takeoff height must be 0.5..100 m, got "
                             f"{self.takeoff_altitude_m():g} m (start_ned_m z = {start[2]:g})")


@dataclass
class FlightResult:
    ok: bool
    failure: str | None
    summary: dict | None
    out_dir: Path
    truth_csv: Path | None
    flight_log: Path | None
    ports: Ports
    lockstep: bool
    wall_s: float
    sim_s: float
    loop_wall_s: float  # wall time of the flight itself (without process start-up)
    loop_sim_s: float
    plan_times: dict[str, float]  # simulated time of each plan step
    plan_wall_times: dict[str, float]  # the wall clock (monotonic) at each plan step
    statustexts: list[tuple[float, str]]
    mode_log: list[tuple[float, str]]  # (simulated time the HEARTBEAT showed it, mode)
    exit_codes: dict[str, int | None]  # of both processes after the flight
    commands: list[tuple[float, str, int]]  # (t, argv, exit code)

    def rtf(self) -> float:
        """Real-time factor of the flight itself (simulated s per wall s, no start-up)."""
        return self.loop_sim_s / self.loop_wall_s if self.loop_wall_s > 0 else 0.0

    def servo_rtf(self) -> float | None:
        """Real-time factor while the companion servos (engaged to the end of the servo): the
        closed loop proper, without the take-off's commands."""
        t, w = self.plan_times, self.plan_wall_times
        if not {"servo", "servo_end"} <= set(t) or not {"servo", "servo_end"} <= set(w):
            return None
        wall = w["servo_end"] - w["servo"]
        return (t["servo_end"] - t["servo"]) / wall if wall > 0 else None


# ------------------------------------------------------------------------------ config


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}"
                                for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} to TOML")


def gains_file(gains: str) -> Path:
    path = GAINS_FILES.get(gains, Path(gains))
    if not path.is_file():
        raise ValueError(f"--gains: {gains!r} is neither 'tuned', 'paper' nor a TOML file")
    return path.resolve()


def flight_config(spec: FlightSpec, ports: Ports, out_dir: Path, control_socket: Path) -> str:
    """The one TOML both processes read: default configs, gains, ports, logs, overrides."""
    tables: dict[str, dict] = {
        "links": {"tcp_port": 0},
        "links.api": {"bind_port": ports.api_bind, "remote_port": ports.companion},
        "links.gcs": {"bind_port": ports.gcs_bind, "remote_port": ports.gcs},
        "frames": {"port": ports.frames, "mjpeg_port": ports.mjpeg if spec.realtime else 0},
        "log": {"dir": str(out_dir / "truth")},
        # the plan follows the position on the GCS link: 1 Hz there by default
        "telemetry": {"normal": {"LOCAL_POSITION_NED": 10.0, "HEARTBEAT": 1.0}},
        "autopilot": {"dialect": spec.dialect},
        # the vehicle waits on the floor below the start; the takeoff climbs to it
        "scenario": {"spawn_ned_m": [float(spec.start_ned_m[0]), float(spec.start_ned_m[1]),
                                     0.0]},
        "service": {
            "link_url": f"udpin:127.0.0.1:{ports.companion}",
            "camera_source": f"sim://127.0.0.1:{ports.frames}",
            "clock": "realtime" if spec.realtime else "lockstep",
            "log_dir": str(out_dir / "companion"),
            "control_socket": str(control_socket),
            "debug_view_port": ports.debug_view if spec.realtime else 0,
            "seed": spec.seed,
        },
    }
    if spec.dialect == "ardupilot":
        # Set once on a vehicle used with the companion (FLIGHT-NOTES, ArduPilot specifics):
        # the thrust field is a thrust, and no angle boost on top of the companion's thrust.
        tables["autopilot"]["params"] = {"GUID_OPTIONS": 8, "ATC_ANGLE_BOOST": 0}
    for name, values in spec.tables.items():
        base = tables.setdefault(name, {})
        for key, value in values.items():
            if isinstance(value, dict) and isinstance(base.get(key), dict):
                base[key] = {**base[key], **value}
            else:
                base[key] = value
    includes = [CONFIG_DIR / "sim_default.toml", CONFIG_DIR / "companion_default.toml",
                gains_file(spec.gains)]
    lines = ["# Written by `ibvs demo`: both processes read this file.",
             "include = [" + ", ".join(json.dumps(str(p)) for p in includes) + "]", ""]
    for name, values in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ processes


class Process:
    """A child process (`python -m companion.cli ...`) with its output in a file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "companion.cli", *argv],
                                     cwd=log_path.parent, stdout=self._log,
                                     stderr=subprocess.STDOUT, env=companion_cli_env(env))
        self.pid = self.proc.pid

    def exited(self) -> int | None:
        return self.proc.poll()

    def tail(self, n: int = 6) -> str:
        self._log.flush()
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])

    def kill_hard(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.pid, signal.SIGKILL)

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGINT (both programs flush their logs on it), then SIGKILL; by our own PID only."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGINT)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._log.close()


class CliCall(threading.Thread):
    """One `ibvs` command (the user's code path), run beside the lockstep loop."""

    def __init__(self, argv: list[str], t_sim: float) -> None:
        super().__init__(daemon=True)
        self.argv = argv
        self.t_sim = t_sim
        self.rc: int | None = None
        self.output = ""

    def run(self) -> None:
        from companion.cli import main

        out = io.StringIO()
        _ThreadOutput.install()
        _ThreadOutput.local.buffer = out
        try:
            self.rc = main(self.argv)
        except SystemExit as exc:
            self.rc = int(exc.code or 0) if not isinstance(exc.code, str) else 2
        except Exception as exc:  # noqa: BLE001 - reported as a failed step
            out.write(f"{type(exc).__name__}: {exc}")
            self.rc = 1
        finally:
            _ThreadOutput.local.buffer = None
        self.output = out.getvalue().strip()


class _ThreadOutput(io.TextIOBase):
    """sys.stdout/stderr that sends a CliCall thread's prints to that call's buffer.

    contextlib.redirect_stdout swaps the process-wide stream, which breaks as soon as two
    threads (two flights, or a flight and the progress display) print at once."""

    local = threading.local()
    _lock = threading.Lock()

    def __init__(self, original) -> None:
        super().__init__()
        self.original = original

    @classmethod
    def install(cls) -> None:
        with cls._lock:
            if not isinstance(sys.stdout, cls):
                sys.stdout = cls(sys.stdout)
            if not isinstance(sys.stderr, cls):
                sys.stderr = cls(sys.stderr)

    def write(self, text: str) -> int:
        buf = getattr(self.local, "buffer", None)
        return (buf if buf is not None else self.original).write(text)

    def flush(self) -> None:
        buf = getattr(self.local, "buffer", None)
        (buf if buf is not None else self.original).flush()

    def isatty(self) -> bool:
        return self.original.isatty()

    def fileno(self) -> int:
        return self.original.fileno()


class FlightFailed(Exception):
    pass


# ------------------------------------------------------------------------------ the plan


class Plan:
    """The flight plan as a small state machine advanced on every tick of simulated time."""

    def __init__(self, spec: FlightSpec, socket_path: Path, orchestrator: Orchestrator) -> None:
        self.spec = spec
        self.sock = str(socket_path)
        self.o = orchestrator
        self.phase = "boot"
        self.phase_t = 0.0
        self.call: CliCall | None = None
        self.retries = 0
        self.times: dict[str, float] = {}
        self.wall_times: dict[str, float] = {}  # wall clock (monotonic) at the same points
        self.engaged_at: float | None = None
        self.last_started = 0.0
        self.e0 = 0.0
        self.inside_since: float | None = None
        self.pending_events = sorted(spec.events, key=lambda e: e.after_s)
        self.converged_online = False
        self.done = False
        self.outcome: str | None = None  # a non-fatal verdict ("did not settle ...")
        self.companion_killed = False

    # --- helpers
    def command_running(self) -> bool:
        return self.call is not None and self.call.is_alive()

    def _enter(self, phase: str, t: float) -> None:
        self.phase, self.phase_t, self.retries = phase, t, 0
        self.times.setdefault(phase, t)
        self.wall_times.setdefault(phase, time.monotonic())
        self.o.say(f"t = {t:6.2f} s  {phase}")

    def _start(self, t: float, *argv: str) -> None:
        before = None
        if self.o.lockstep:
            # Let the companion finish its own work for this tick first, so that a request it
            # handles itself (engage) always lands at its next step, never at this one.
            probe = self.o.probe
            if probe is None or not probe.wait_stepped(t, STEPPED_WAIT_S):
                time.sleep(COMPANION_SETTLE_S)
            before = probe.control_requests() if probe is not None else None
        self.call = CliCall([*argv, "--socket", self.sock], t)
        self.call.start()
        self.o.command_started(before)

    def _result(self, t: float) -> int | None:
        """Exit code of the running command once it finished (None while it runs)."""
        if self.call is None or self.call.is_alive():
            return None
        call, self.call = self.call, None
        self.o.commands.append((t, " ".join(call.argv[:-2]), call.rc if call.rc is not None
                                else -1))
        if call.output:
            self.o.say("    " + call.output.replace("\n", "\n    "))
        return call.rc

    def _retry_or_fail(self, t: float, what: str, rc: int, tries: int, every_s: float) -> None:
        self.retries += 1
        if self.retries >= tries:
            raise FlightFailed(f"{what} failed (exit code {rc}) after {tries} tries")
        self.phase_t = t + every_s  # try again then

    def _step_cmd(self, t: float, argv: tuple[str, ...], next_phase: str, what: str,
                  tries: int = 5, every_s: float = 1.0,
                  done: Callable[[], bool] | None = None) -> None:
        """Issue `argv` once its time has come; on success enter `next_phase`.

        `done` tells from the telemetry whether the step took effect anyway: on a lossy link
        the command may be executed while its COMMAND_ACK is lost (and a repeat refused)."""
        if self.call is None and t >= self.phase_t:
            if self.retries and done is not None and done():
                self.o.say(f"t = {t:6.2f} s  ({what}: done, as the telemetry shows)")
                self._enter(next_phase, t)
                return
            self._start(t, *argv)
            return
        started = self.call.t_sim if self.call is not None else t
        if self.call is not None and self.call.is_alive() and done is not None and done():
            # The telemetry already shows the effect (the HEARTBEAT of this tick): the CLI
            # thread needs no further tick to return, so wait for it before acknowledging
            # this tick. The plan then moves on at a tick fixed by simulated time, not by the
            # wall clock, and lockstep flights repeat exactly.
            self.call.join(CONFIRM_WAIT_S)
        rc = self._result(t)
        if rc is None:
            return
        if rc == 0:
            self._enter(next_phase, t)
            self.last_started = started
        else:
            self._retry_or_fail(t, what, rc, tries, every_s)

    def quiet_ticks(self, t: float, tick_s: float, during_call: bool = True) -> int:
        """How many ticks after `t` the plan surely does nothing but watch (0: it may act at
        the next tick). Bounded by LOOK_AHEAD_S, and never past a time the plan acts at.

        While a command runs (`during_call`) the plan waits for its effect in the telemetry
        (HEARTBEAT at 1 Hz, the climb) and collects the CLI call's result at the grid's
        points; a call that ends without the effect showing (a refusal) is then seen at a
        point set by the wall clock, like any failure."""
        if self.done or (self.call is not None and not during_call):
            return 0
        # The next point of a fixed grid in simulated time, not LOOK_AHEAD_S after `t`: a
        # phase entered when a CLI call returned (a wall-clock moment) then still looks at
        # the same ticks in every run.
        horizon = (math.floor(t / LOOK_AHEAD_S + 1e-6) + 1) * LOOK_AHEAD_S
        if self.phase == "boot":
            horizon = min(horizon, 2.0)
        elif self.phase in ("climb", "landing"):
            pass
        elif self.phase == "observe":
            horizon = min(horizon, self.phase_t + self.spec.observe_after_event_s)
        elif self.call is not None:
            pass  # a command under way: look again at the grid's next point
        elif self.phase == "servo" and self.engaged_at is not None:
            spec = self.spec
            ends = [self.engaged_at + spec.max_servo_s]
            if self.pending_events:
                ends.append(self.engaged_at + self.pending_events[0].after_s)
            if spec.servo_s is not None:
                ends.append(self.engaged_at + spec.servo_s)
            if self.inside_since is not None:
                ends.append(self.inside_since + spec.hold_s)
            horizon = min(horizon, *ends)
        elif t < self.phase_t:  # a command step waiting to (re)try
            horizon = min(horizon, self.phase_t)
        else:
            return 0
        return max(0, math.ceil((horizon - t) / tick_s - 1e-6))

    # --- the plan
    def on_tick(self, t: float) -> None:
        o, spec = self.o, self.spec
        if self.phase == "boot":
            if t >= 2.0:
                self._enter("guided" if spec.dialect == "ardupilot" else "arm", t)
        elif self.phase == "guided":
            self._step_cmd(t, ("mode", "guided"), "arm", "ibvs mode guided",
                           done=lambda: o.mode == "guided")
        elif self.phase == "arm":
            self._step_cmd(t, ("arm",), "takeoff", "ibvs arm", tries=10, done=lambda: o.armed)
        elif self.phase == "takeoff":
            self._step_cmd(t, ("takeoff", "--alt", f"{spec.takeoff_altitude_m():g}"), "climb",
                           "ibvs takeoff", done=lambda: o.airborne())
        elif self.phase == "climb":
            if o.position is None:
                return
            err = float(np.linalg.norm(o.position - np.array(spec.start_ned_m)))
            # from the takeoff's start (a tick fixed by simulated time), not from this phase's
            # (the moment the takeoff command returned)
            since = t - self.times.get("takeoff", self.phase_t)
            if err < spec.start_tolerance_m and o.speed() < 0.05 and since > 3.0:
                self._enter("offboard", t)
            elif t - self.phase_t > 45.0:
                raise FlightFailed(f"the vehicle did not reach the start {spec.start_ned_m} "
                                   f"within 45 s of the takeoff (at "
                                   f"{np.round(o.position, 2).tolist()})")
        elif self.phase == "offboard":
            self._step_cmd(t, ("mode", "offboard"), "engage", "ibvs mode offboard", tries=5,
                           done=lambda: o.mode in OFFBOARD_MODES)
        elif self.phase == "engage":
            self._step_cmd(t, ("engage",), "servo", "ibvs engage", tries=20, every_s=0.5)
            if self.phase == "servo":
                # the companion engages at its next step, the tick after the request
                self.engaged_at = self.last_started + 0.02
                self.e0 = o.goal_error_at(self.engaged_at)
        elif self.phase == "servo":
            self._servo(t)
        elif self.phase == "observe":
            if t - self.phase_t >= spec.observe_after_event_s:
                self._finish(t)
        elif self.phase == "land":
            self._step_cmd(t, ("mode", "land"), "landing", "ibvs mode land", tries=5,
                           done=lambda: o.mode == "land")
        elif self.phase == "landing":
            if not o.armed:
                self._finish(t)
            elif o.landed and t - self.phase_t > 3.0 and self.call is None:
                self._start(t, "disarm")
            elif self.call is not None:
                self._result(t)
            if t - self.phase_t > 40.0:
                raise FlightFailed("the vehicle did not land and disarm within 40 s")

    def _servo(self, t: float) -> None:
        o, spec = self.o, self.spec
        assert self.engaged_at is not None
        since = t - self.engaged_at
        while self.pending_events and since >= self.pending_events[0].after_s:
            ev = self.pending_events.pop(0)
            o.say(f"t = {t:6.2f} s  event: {ev.action} {ev.arg}".rstrip())
            self.times.setdefault(f"event_{ev.action}", t)
            if ev.action == "pilot_mode":
                o.pilot_mode(ev.arg)
            elif ev.action == "kill_standin":  # a crash of the stand-in: the flight fails
                o.kill_standin()
            elif ev.action == "kill_companion":
                o.kill_companion()
                self.companion_killed = True
                self._enter("observe", t)
                return
            else:
                raise FlightFailed(f"unknown plan event {ev.action!r}")
        scripted = bool(spec.events) or spec.allow_mode_change
        # Judged from HEARTBEATs that came after the engagement only: on a lossy link the
        # last one we got may be older than the switch to offboard.
        left = o.first_mode_since(self.engaged_at, exclude=OFFBOARD_MODES)
        if not scripted and left is not None:
            raise FlightFailed(f"the autopilot left offboard control (mode {left[1]}) at "
                               f"t = {left[0]:.2f} s")
        err = o.goal_error()
        if err <= 0.05 * self.e0:
            if self.inside_since is None:
                self.inside_since = t
        else:
            self.inside_since = None
        if spec.servo_s is not None:
            if since >= spec.servo_s:
                self._end_servo(t)
        elif self.inside_since is not None and t - self.inside_since >= spec.hold_s:
            self.converged_online = True
            self._end_servo(t)
        elif since >= spec.max_servo_s:
            self.outcome = f"not settled within {spec.max_servo_s:g} s of engagement"
            self._end_servo(t)

    def _end_servo(self, t: float) -> None:
        self.times["servo_end"] = t
        self.wall_times["servo_end"] = time.monotonic()
        if self.spec.land and not self.companion_killed:
            self._enter("land", t)
        else:
            self._finish(t)

    def _finish(self, t: float) -> None:
        self.times["done"] = t
        self.done = True


# ------------------------------------------------------------------------------ orchestrator


class Orchestrator:
    """Joins the stand-in on its GCS link, follows the telemetry, runs the plan, ticks."""

    def __init__(self, spec: FlightSpec, ports: Ports, say: Callable[[str], None]) -> None:
        from pymavlink import mavutil

        self.spec = spec
        self.say = say
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{ports.gcs}", source_system=ORCHESTRATOR_IDS[0],
            source_component=ORCHESTRATOR_IDS[1])
        self.lockstep = False
        self.t = 0.0
        self.position: np.ndarray | None = None
        self.history: list[tuple[float, np.ndarray]] = []
        self.mode = ""
        self.mode_log: list[tuple[float, str]] = []
        self.armed = False
        self.landed = True
        self.statustexts: list[tuple[float, str]] = []
        self.commands: list[tuple[float, str, int]] = []
        self._command_started = False
        self._requests_before: int | None = None
        self.probe = None  # a CompanionProbe once the control socket's path is known
        self.tick_s = 0.02  # the stand-in's lockstep tick (its answer to our join)
        self.acked_until = -1.0  # simulated time we acknowledged up to
        self.first_tick: tuple[float, float] | None = None  # (its time, wall clock) in lockstep
        self.pace_commands = spec.paces_commands() and not spec.realtime
        self._last_ack: tuple[float, float] | None = None  # (tick time, wall time) of our ack
        self.mode_seen_t = -1.0  # simulated time of the last autopilot HEARTBEAT we got
        self.companion: Process | None = None
        self.standin: Process | None = None
        self.last_rx_wall = time.monotonic()

    # --- telemetry
    def speed(self) -> float:
        if len(self.history) < 2:
            return float("inf")
        t1, p1 = self.history[-1]
        for t0, p0 in reversed(self.history):
            if t1 - t0 >= 1.0:
                return float(np.linalg.norm(p1 - p0) / (t1 - t0))
        return float("inf")

    def airborne(self) -> bool:
        return self.position is not None and self.position[2] < -0.5

    def goal_error(self) -> float:
        return float(np.linalg.norm(self.position - np.array(GOAL_NED_M)))

    def goal_error_at(self, t: float) -> float:
        """|position - goal| from the last position report at or before `t`."""
        earlier = [p for tp, p in self.history if tp <= t + 1e-9]
        p = earlier[-1] if earlier else self.position
        return float(np.linalg.norm(p - np.array(GOAL_NED_M)))

    def first_mode_since(self, t: float, exclude: tuple[str, ...] = ()
                         ) -> tuple[float, str] | None:
        """The first (time, mode) a HEARTBEAT showed after `t` that is not in `exclude`."""
        if self.mode_seen_t > t and self.mode not in exclude and not any(
                tm > t for tm, _ in self.mode_log):
            return self.mode_seen_t, self.mode  # unchanged since before t, seen again
        return next(((tm, m) for tm, m in self.mode_log if tm > t and m not in exclude), None)

    def _handle(self, msg) -> float | None:
        """Absorb one message; the tick time when it is a lockstep TICK marker."""
        from companion.link import modes

        mtype = msg.get_type()
        if mtype == "NAMED_VALUE_INT":
            name = msg.name.rstrip("\x00") if isinstance(msg.name, str) else msg.name
            if name == "TICK":
                return msg.time_boot_ms / 1000.0
            if name == "LOCKSTEP":
                self._lockstep_answer = int(msg.value)
            return None
        if msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
            return None
        if mtype == "HEARTBEAT":
            info = modes.from_heartbeat(msg.autopilot, msg.custom_mode)
            name = info.name if info is not None else f"custom {msg.custom_mode}"
            if name != self.mode:
                self.mode_log.append((self.t, name))
                if self.mode:
                    self.say(f"t = {self.t:6.2f} s  autopilot mode {name}")
            self.mode = name
            self.mode_seen_t = self.t
            self.armed = bool(msg.base_mode & 128)
        elif mtype == "LOCAL_POSITION_NED":
            self.t = max(self.t, msg.time_boot_ms / 1000.0)
            self.position = np.array([msg.x, msg.y, msg.z])
            self.history.append((self.t, self.position))
            del self.history[:-100]
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed = msg.landed_state == 1
        elif mtype == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            self.statustexts.append((self.t, text))
            self.say(f"t = {self.t:6.2f} s  autopilot: {text}")
        return None

    # --- lockstep
    def join(self, timeout_s: float, alive: Callable[[], None]) -> bool:
        """Join the stand-in's lockstep; False when it runs in real time."""
        self._lockstep_answer: int | None = None
        deadline = time.monotonic() + timeout_s
        next_join = 0.0
        while time.monotonic() < deadline:
            alive()
            if self.conn.clients and time.monotonic() >= next_join:
                self.conn.mav.named_value_int_send(0, b"LOCKSTEP", 1)
                next_join = time.monotonic() + 0.5
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None:
                self.last_rx_wall = time.monotonic()
                self._handle(msg)
            if self._lockstep_answer is not None:
                self.lockstep = self._lockstep_answer > 0
                if self.lockstep:
                    self.tick_s = self._lockstep_answer / 1000.0
                return self.lockstep
        raise FlightFailed("the stand-in did not answer on its GCS link within "
                           f"{timeout_s:g} s")

    def leave(self) -> None:
        with contextlib.suppress(Exception):
            if self.lockstep:
                self.conn.mav.named_value_int_send(0, b"LOCKSTEP", 0)

    def ack(self, t: float, command_running: bool = False) -> None:
        """Acknowledge tick `t`, letting simulated time go on.

        `command_running`: a plan command (`ibvs arm` ...) is under way. The companion times
        its command retries and confirmations on the wall clock (1 s to a COMMAND_ACK, 3 s
        to the HEARTBEAT that confirms), as it must on a real vehicle. Under MAVLink loss
        those timeouts fire, and at lockstep speed (10x and more) a retry would land tens of
        simulated seconds late, at a tick set by the host's load. With `pace_commands`,
        time therefore runs at wall-clock pace while a command is under way: each retry
        lands at its intended simulated delay, the plan's own timeouts (simulated time)
        mean what they say, and the flight is the same from run to run (to a tick)."""
        if self._command_started:
            # Hold the tick until the companion has forwarded the command, so that it lands
            # at a tick fixed by simulated time (determinism), not at a later one.
            before, probe = self._requests_before, self.probe
            if before is None or probe is None or not probe.wait_dispatched(
                    before, DISPATCH_WAIT_S):
                time.sleep(COMMAND_HOLD_S)  # it cannot tell us: allow it the time
            self._command_started = False
        elif command_running and self.pace_commands and self._last_ack is not None:
            t_prev, wall_prev = self._last_ack
            delay = wall_prev + (t - t_prev) - time.monotonic()
            if delay > 0:
                time.sleep(min(delay, 0.5))
        self.conn.mav.named_value_int_send(int(round(t * 1000)), b"TICK", 0)
        self._last_ack = (t, time.monotonic())
        self.acked_until = t

    def command_started(self, requests_before: int | None = None) -> None:
        """A plan command's CLI call has started; `requests_before`: the companion's count of
        dispatched requests just before (None: unknown)."""
        self._command_started = True
        self._requests_before = requests_before

    # --- disturbances
    def pilot_mode(self, name: str) -> None:
        """The pilot's mode switch from the ground station (not through the companion)."""
        from companion.link import modes

        dialect = self.spec.dialect
        p1, p2, p3 = modes.resolve(dialect, name).set_mode_params()
        # DO_SET_MODE, sent before this tick's acknowledgement on the same socket: the
        # stand-in applies it at this tick
        self.conn.mav.command_long_send(1, 1, 176, 0, p1, p2, p3, 0, 0, 0, 0)

    def kill_companion(self) -> None:
        if self.companion is not None:
            self.companion.kill_hard()

    def kill_standin(self) -> None:
        if self.standin is not None:
            self.standin.kill_hard()

    def close(self) -> None:
        self.leave()
        if self.probe is not None:
            self.probe.close()
        with contextlib.suppress(Exception):
            self.conn.close()


# ------------------------------------------------------------------------------ run


def run_flight(spec: FlightSpec) -> FlightResult:
    """Fly `spec`: start both processes, run the plan, stop both, score. Never raises for a
    failed flight (FlightResult.failure says what happened); raises ValueError for bad specs."""
    say = spec.say or (lambda _text: None)
    out_dir = Path(spec.out_dir).resolve()  # the processes run in this folder
    spec.check()  # a clear error before anything starts
    for sub in ("truth", "companion"):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    ports, defaults = choose_ports(spec.prefer_default_ports)
    if not defaults:
        say(f"default ports busy (a SITL or ground station?): using {ports.describe()}")
    sock_dir = Path(tempfile.mkdtemp(prefix="ibvs-demo-"))
    socket_path = sock_dir / "companion.sock"
    cfg_path = out_dir / "flight.toml"
    cfg_path.write_text(flight_config(spec, ports, out_dir.resolve(), socket_path))
    env = {**os.environ, "IBVS_CONTROL_SOCKET": str(socket_path), "MAVLINK20": "1"}
    wall0 = time.monotonic()
    orch = Orchestrator(spec, ports, say)
    orch.probe = CompanionProbe(socket_path)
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
        _wait_for_tcp(ports.frames, sim, 60.0)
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
        loop_wall0, loop_sim0 = time.monotonic(), orch.t
        try:
            _loop(orch, plan, spec, alive)
        finally:
            # the flight from its first tick: the companion's start-up (imports, autopilot
            # set-up before it joins, while simulated time stands still) is not in it
            if orch.first_tick is not None:
                loop_sim0, loop_wall0 = orch.first_tick
            loop_wall = time.monotonic() - loop_wall0
            loop_sim = orch.t - loop_sim0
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
    wall_s = time.monotonic() - wall0
    truth_csv = out_dir / "truth" / "truth.csv"
    logs = sorted((out_dir / "companion").glob("flight-*.jsonl"))
    flight_log = logs[-1] if logs else None
    summary = None
    if failure is None or plan.engaged_at is not None:
        try:
            summary = _score(truth_csv, flight_log, plan)
        except (ValueError, OSError) as exc:
            failure = failure or f"cannot score the flight: {exc}"
    if summary is not None:
        summary.update({"dialect": spec.dialect, "gains": spec.gains, "seed": spec.seed,
                        "lockstep": orch.lockstep, "wall_s": round(wall_s, 2),
                        "sim_s": round(orch.t, 2),
                        "real_time_factor": round(loop_sim / loop_wall, 2) if loop_wall else None,
                        "plan_times_s": plan.times, "failure": failure,
                        "outcome": plan.outcome})
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if failure is None and plan.outcome is not None:
        failure = plan.outcome
    return FlightResult(ok=failure is None, failure=failure, summary=summary, out_dir=out_dir,
                        truth_csv=truth_csv if truth_csv.exists() else None,
                        flight_log=flight_log, ports=ports, lockstep=orch.lockstep,
                        wall_s=wall_s, sim_s=orch.t, loop_wall_s=loop_wall,
                        loop_sim_s=loop_sim, plan_times=plan.times,
                        plan_wall_times=plan.wall_times,
                        statustexts=orch.statustexts, mode_log=orch.mode_log,
                        exit_codes={p.name: p.exited() for p in (sim, companion)
                                    if p is not None},
                        commands=orch.commands)


def _loop(orch: Orchestrator, plan: Plan, spec: FlightSpec, alive: Callable[[], None]) -> None:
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
        tick = orch._handle(msg)
        if orch.lockstep:
            if tick is None:
                continue
            orch.t = max(orch.t, tick)
            if orch.first_tick is None:
                orch.first_tick = (tick, now)
            if tick < orch.acked_until - 1e-9:
                continue  # acknowledged ahead: the plan looks again at acked_until
            plan.on_tick(tick)
            # under wall-clock pacing (link faults) a running command gets every tick
            ahead = plan.quiet_ticks(tick, orch.tick_s, during_call=not orch.pace_commands)
            orch.ack(tick + ahead * orch.tick_s, command_running=plan.command_running())
        elif orch.t > last_plan_t:
            last_plan_t = orch.t
            plan.on_tick(orch.t)
        if orch.t > spec.sim_limit_s - 1.0:
            raise FlightFailed(f"simulated-time limit of {spec.sim_limit_s:g} s reached in "
                               f"phase {plan.phase}")


def _score(truth_csv: Path, flight_log: Path | None, plan: Plan) -> dict:
    from sim.demo.analysis import read_companion_log, read_truth, summarize

    if flight_log is None:
        raise ValueError("no companion flight log")
    truth = read_truth(truth_csv)
    log = read_companion_log(flight_log)
    t_end = plan.times.get("servo_end") or plan.times.get("done")
    return summarize(truth, log, t_end=t_end)


def _wait_for_tcp(port: int, proc: Process, timeout_s: float) -> None:
    """Until the stand-in's frame server accepts connections (it is then fully up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.exited() is not None:
            raise FlightFailed(f"the stand-in exited at start (code {proc.exited()}):\n"
                               f"{proc.tail()}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise FlightFailed(f"the stand-in's frame server did not open port {port} in "
                       f"{timeout_s:g} s")
