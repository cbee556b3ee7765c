"""`ibvs sim`: start the SITL stand-in (JSBSim physics + MAVLink autopilot + camera).

With no options: PX4 dialect, real time, default configs, PX4 SITL instance-0 ports, so a
ground station or a MAVSDK script pointed at the usual ports just works.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from companion.config import ConfigError
from companion.dialect import Dialect, dialect_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="stand-in config (default: "
                        "configs/sim_default.toml)")
    parser.add_argument("--dialect", type=dialect_argument, choices=tuple(Dialect),
                        help="autopilot personality (default from the config: px4)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, metavar="X", default=1.0,
                      help="run X times faster than real time (default 1)")
    pace.add_argument("--lockstep", action="store_true",
                      help="deterministic, as fast as the lockstep peers allow "
                           "(docs/LOCKSTEP.md)")
    parser.add_argument("--lockstep-peers", type=int, metavar="N", default=None,
                        help="with --lockstep: wait for N peers to join before time starts")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.add_argument("--no-position", action="store_true",
                        help="no position messages; position modes unavailable (no GPS)")
    parser.add_argument("--log", metavar="DIR", help="ground-truth log directory "
                        "(default from the config: out/sim/<time>)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S seconds of simulated time")
    parser.add_argument("--no-camera", action="store_true", help="do not render frames")
    parser.add_argument("--frames-encoding", choices=("raw", "mjpeg"),
                        help="how frames are sent: raw pixels, or one JPEG each at "
                             "frames.jpeg_quality as a USB camera sends MJPEG (default from "
                             "the config: mjpeg; docs/FRAME_PROTOCOL.md)")
    parser.add_argument("--follow", metavar="URL",
                        help="no physics or autopilot: render the camera from the pose of "
                             "another MAVLink vehicle (e.g. udpin:0.0.0.0:14550 or "
                             "tcp:127.0.0.1:5760; its LOCAL_POSITION_NED and attitude "
                             "streams); --duration is then in wall seconds")
    parser.add_argument("--follow-truth", action="store_true",
                        help="with --follow: render from the simulator's true state "
                             "(ArduPilot SITL's SIM_STATE, PX4 SIH's HIL_STATE_QUATERNION), "
                             "the vehicle's rest point at scenario.spawn_ned_m, and write it "
                             "to --log DIR/truth.csv (docs/SITL.md)")
    parser.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                        help="override one config value, e.g. faults.mavlink_loss=0.1, "
                             "physics.mass_scale=1.3, faults.occlude_blobs='[\"red\"]' "
                             "(VALUE is a TOML value; repeatable)")


def run(args: argparse.Namespace) -> int:
    from sim.config import load_sim_config, updated

    try:
        cfg = load_sim_config(args.config)
        changes_ap = {}
        if args.dialect:
            changes_ap["dialect"] = args.dialect
        if args.no_position:
            changes_ap["position_available"] = False
        if changes_ap:
            cfg = updated(cfg, autopilot=changes_ap)
        if args.lockstep_peers is not None:
            cfg = updated(cfg, lockstep={"wait_for_peers": args.lockstep_peers})
        if args.frames_encoding is not None:
            cfg = updated(cfg, frames={"encoding": args.frames_encoding})
        if args.set:
            cfg = apply_overrides(cfg, args.set)
    except ConfigError as exc:
        print(f"ibvs sim: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"ibvs sim: invalid option: {exc}", file=sys.stderr)
        return 2
    if not (args.speed > 0 and math.isfinite(args.speed)):
        print(f"ibvs sim: --speed must be a positive number, got {args.speed}", file=sys.stderr)
        return 2
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        print("ibvs sim: --duration must be a positive number of seconds", file=sys.stderr)
        return 2
    if args.follow_truth and args.follow is None:
        print("ibvs sim: --follow-truth needs --follow URL", file=sys.stderr)
        return 2
    if args.follow is not None:
        return _follow(args, cfg)
    log_dir = Path(args.log) if args.log else Path(cfg.log.dir) / time.strftime("%Y%m%d-%H%M%S")

    from sim.runner import Simulation

    _single_threaded_opencv()
    try:
        sim = Simulation(cfg, seed=args.seed, lockstep=args.lockstep, speed=args.speed,
                         log_dir=log_dir, camera=False if args.no_camera else None)
    except (OSError, RuntimeError) as exc:  # a port in use, a server that cannot start
        print(f"ibvs sim: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"ibvs sim: {exc}", file=sys.stderr)
        return 2
    for line in sim.connect_help():
        print(line, flush=True)
    try:
        summary = sim.run(args.duration)
    except KeyboardInterrupt:
        summary = sim.summary(0.0)
    finally:
        sim.close()
    print(f"stopped at t = {summary.sim_time_s:.2f} s sim, {summary.frames} frames", flush=True)
    if summary.peer_wait_wall_s:
        waits = ", ".join(f"{k} {v:.2f} s" for k, v in summary.peer_wait_wall_s.items())
        print(f"lockstep: wall time spent waiting for each peer: {waits}", flush=True)
    garbage = {k: v for k, v in summary.counters.items()
               if "garbage" in k or "bad" in k or "invalid" in k}
    if garbage:
        print(f"ignored input: {garbage}")
    return 0


def _follow(args: argparse.Namespace, cfg) -> int:
    """`--follow URL`: the camera only, on another vehicle's pose (sim/follow.py)."""
    unused = [name for name, given in (
        ("--lockstep", args.lockstep), ("--speed", args.speed != 1.0),
        ("--lockstep-peers", args.lockstep_peers is not None), ("--dialect", args.dialect),
        ("--no-position", args.no_position), ("--log", args.log and not args.follow_truth),
        ("--no-camera", args.no_camera)) if given]
    if unused:
        print(f"ibvs sim: {', '.join(unused)} cannot be used with --follow (the followed "
              "vehicle has its own clock, autopilot and log; --follow only renders its "
              "camera)", file=sys.stderr)
        return 2
    if not args.follow.strip():
        print("ibvs sim: --follow needs a MAVLink connection URL, e.g. udpin:0.0.0.0:14550",
              file=sys.stderr)
        return 2
    from sim.follow import run_follow

    _single_threaded_opencv()
    truth_csv = Path(args.log) / "truth.csv" if args.log else None
    return run_follow(args.follow.strip(), cfg, seed=args.seed, duration_s=args.duration,
                      true_state=args.follow_truth, truth_csv=truth_csv)


def _single_threaded_opencv() -> None:
    """The renderer's full-frame passes gain nothing from OpenCV's thread pool on a busy
    2-core machine (same wall time, ~25 % more CPU): the stand-in process uses one thread."""
    import cv2

    cv2.setNumThreads(1)


def parse_override(text: str) -> tuple[list[str], object]:
    """`table.key=value` -> (["table", "key"], value), the value read as TOML."""
    from companion.config import tomllib  # tomllib, or tomli before Python 3.11

    path, sep, raw = text.partition("=")
    keys = [k.strip() for k in path.split(".") if k.strip()]
    if not sep or len(keys) < 2:
        raise ValueError(f"--set {text!r}: expected TABLE.KEY=VALUE, e.g. faults.frame_drop=0.1")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string: --set autopilot.dialect=ardupilot
    return keys, value


def apply_overrides(cfg, overrides: list[str]):
    """A copy of `cfg` with every `--set` applied and validated (ConfigError naming it)."""
    from companion.config import validate
    from sim.config import SimConfig

    data = cfg.model_dump(by_alias=True)
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for key in keys[:-1]:
            if not isinstance(node.get(key), dict):
                raise ValueError(f"--set {text!r}: no config table {key!r}")
            node = node[key]
        node[keys[-1]] = value
    return validate(SimConfig, data, "--set")
