"""What a closed-loop flight is asked to do (`FlightSpec`, `PlanEvent`), how it went
(`FlightResult`), and the checks a spec passes before anything starts."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from companion.config import CONFIG_DIR
from companion.dialect import DIALECT_NAMES, Dialect
from sim.demo.ports import Ports
from sim.scoring import Envelope

START_NED_M = (2.0, 1.5, -3.0)
# The stand-in's camera a flight is flown with: its default (the realistic camera, frames
# sent as MJPEG) or the ideal one (no defects but the sensor noise, raw frames), for tests
# of what the camera does not touch (docs/CAMERA.md).
CAMERAS = ("realistic", "ideal")
AIRFRAMES = ("standin", "sitl")
IDEAL_CAMERA_TABLES = {"camera_realism": {"enabled": False}, "frames": {"encoding": "raw"}}
GAINS_FILES = {"tuned": CONFIG_DIR / "gains_tuned.toml", "paper": CONFIG_DIR / "gains_paper.toml",
               "unshaped": CONFIG_DIR / "gains_unshaped.toml"}


class FlightFailed(Exception):
    """A flight ended early: a process exited, the stand-in fell silent, a step of the plan
    was refused, a time limit was reached. The message says which."""


def gains_file(gains: str) -> Path:
    """The gains TOML of "tuned", "paper", "unshaped" or a file path; ValueError when there
    is none."""
    path = GAINS_FILES.get(gains, Path(gains))
    if not path.is_file():
        raise ValueError(f"--gains: {gains!r} is neither 'tuned', 'paper', 'unshaped' nor a "
                         "TOML file")
    return path.resolve()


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


AUTOPILOTS = ("standin", "ardupilot-sitl", "px4-sitl")  # sim/sitl/launch.py's Autopilot


@dataclass
class FlightSpec:
    dialect: Dialect = Dialect.PX4
    # Who flies the vehicle: the stand-in (lockstep or real time), or a real autopilot's
    # SITL (real time, docs/SITL.md): its binary, instance number (ports) and, for
    # ArduCopter, the autotest's copter.parm (None: found beside the binary's tree)
    autopilot: str = "standin"
    sitl_binary: Path | None = None
    sitl_instance: int = 0
    sitl_defaults: Path | None = None
    gains: str = "tuned"  # "tuned", "paper" or a TOML file with a [gains] table
    camera: str = "realistic"  # one of CAMERAS
    # The stand-in's airframe: its own vehicle, or the dialect's SITL's (sim/config.py
    # SITL_AIRFRAME), to compare a flight with that SITL's (docs/STANDIN.md)
    airframe: str = "standin"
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
    arm_tries: int = 10  # a SITL refuses to arm until its estimator has converged
    hold_s: float = 10.0  # hold after settling (5 % band) before landing
    servo_s: float | None = None  # fly exactly this long after engagement instead
    max_servo_s: float = 60.0  # give up on settling after this long
    events: list[PlanEvent] = field(default_factory=list)
    # A mode change while the companion flies is a failure unless expected (a failsafe test)
    allow_mode_change: bool = False
    score_until_pilot: bool = False  # the scored window ends at the pilot's mode switch
    observe_after_event_s: float = 15.0  # after a kill: watch the autopilot this long
    land: bool = True
    sim_limit_s: float = 240.0
    wall_limit_s: float = 600.0
    prefer_default_ports: bool = True
    # Exactly these ports (a test that must know them before the flight starts); None: chosen
    ports: Ports | None = None
    # Lockstep at wall-clock pace while a plan command runs (None: when a MAVLink loss or
    # delay fault is configured). See Orchestrator.ack.
    pace_commands: bool | None = None
    # Non-empty: every MAVLink link signed with the key of this passphrase, unsigned frames
    # refused (`ibvs demo --signing`; docs/SAFETY.md 5).
    signing_passphrase: str = ""
    # The pilot's limits the path is scored against (docs/SCORING.md §9; never the verdict)
    envelope: Envelope = field(default_factory=Envelope)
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
        if self.dialect not in DIALECT_NAMES:
            raise ValueError(f"dialect must be px4 or ardupilot, got {self.dialect!r}")
        gains_file(self.gains)
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got "
                             f"{self.autopilot!r}")
        if self.camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {self.camera!r}")
        if self.airframe not in AIRFRAMES:
            raise ValueError(f"airframe must be one of {', '.join(AIRFRAMES)}, got "
                             f"{self.airframe!r}")
        start = tuple(self.start_ned_m)
        if len(start) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                      for v in start):
            raise ValueError(f"start_ned_m must be 3 finite numbers (NED, m), got {start!r}")
        if not 0.5 <= self.takeoff_altitude_m() <= 100.0:
            raise ValueError(f"the takeoff height must be 0.5..100 m, got "
                             f"{self.takeoff_altitude_m():g} m (start_ned_m z = {start[2]:g})")


def pilot_switch_fields(after_s: float) -> dict:
    """FlightSpec fields of a flight where the pilot switches the autopilot to hold `after_s`
    s after the engagement: the scores end there, the companion is watched 5 s more."""
    return {"events": [PlanEvent(after_s, "pilot_mode", "hold")], "servo_s": after_s + 5.0,
            "score_until_pilot": True}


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
    # (t, the command as `ibvs` reads it, the exit code `ibvs` gives for its outcome)
    commands: list[tuple[float, str, int]]
    # Waits on the companion's control socket that ran out, so that a plan command was timed
    # by a fixed wall-clock hold instead (sim/demo/probe.py): such a flight may differ from
    # another run of the same seed by a tick. 0 on a healthy host.
    probe_timeouts: int = 0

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
