"""`ibvs demo`: the one-command closed-loop demonstration (README "Quick start").

Starts the stand-in (`ibvs sim`, PX4 dialect unless `--dialect ardupilot`) and the companion
(`ibvs run`) as separate processes talking MAVLink over loopback, flies the paper's scenario
(arm, take off to (2, 1.5, -3), offboard, engage, servo to (0, 0, -1), hold 10 s, land,
disarm) and writes to `--out` (default out/demo): the companion's flight log and .tlog, the
stand-in's ground truth, the paper's four figures of this flight, the 3-D trajectory and
summary.json. Lockstep (deterministic, faster than real time) unless `--realtime`.

`--autopilot ardupilot-sitl|px4-sitl --sitl-binary PATH` flies the same plan against a real
autopilot's SITL instead of the stand-in, in real time, the camera rendered from the
simulator's true pose and the scores computed from it (sim/sitl/, docs/SITL.md).

`--randomize` flies the scenario that `ibvs sweep` draws from the same seed (random start,
dhat(0), mass, image noise, gusts; sim/sweep/scenario.py) instead of the paper's.

Exit codes: 0 flown and converged; 1 the flight failed or did not converge (the message says
what happened; both processes are stopped); 2 bad options.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
from pathlib import Path

from companion.dialect import Dialect, dialect_argument

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2

SUMMARY_ROWS = [
    ("final_position_error_m", "final position error", "{:.3f} m"),
    ("settling_time_s", "settling time (5 %)", "{:.2f} s"),
    ("overshoot_xy_percent", "overshoot x-y", "{:.1f} %"),
    ("height_excursion_m", "height excursion", "{:.2f} m"),
    ("path_length_m", "path length", "{:.2f} m"),
    ("path_ratio", "path / straight line", "{:.2f}"),
    ("peak_vertical_speed_m_s", "peak vertical speed", "{:.2f} m/s"),
    ("peak_horizontal_speed_m_s", "peak horizontal speed", "{:.2f} m/s"),
    ("max_tilt_deg", "max tilt", "{:.1f} deg"),
    ("envelope_ok", "within the pilot envelope", "{}"),
    ("min_depth_m", "min depth", "{:.2f} m"),
    ("max_depth_m", "max depth", "{:.2f} m"),
    ("rhohat_final", "rhohat (final)", "{:.3f}"),
    ("dhat_over_d_initial", "dhat/d at engagement", "{:.3f}"),
    ("dhat_over_d_final", "dhat/d (final)", "{:.3f}"),
    ("failsafes", "failsafes", "{}"),
    ("converged", "converged", "{}"),
    ("real_time_factor", "real-time factor", "{:.1f}x"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim.demo.spec import AIRFRAMES, AUTOPILOTS, CAMERAS

    parser.add_argument("--dialect", type=dialect_argument, choices=tuple(Dialect), default=Dialect.PX4,
                        help="the stand-in's autopilot personality (default px4)")
    parser.add_argument("--autopilot", choices=AUTOPILOTS, default="standin",
                        help="who flies the vehicle: the stand-in (default), or a real "
                             "ArduCopter or PX4 SIH SITL (real time; docs/SITL.md)")
    parser.add_argument("--sitl-binary", metavar="PATH",
                        help="the SITL's binary (default $IBVS_ARDUPILOT_SITL or "
                             "$IBVS_PX4_SITL)")
    parser.add_argument("--sitl-instance", type=int, default=0, metavar="I",
                        help="the SITL's instance number, 0 to 4: its ports and the "
                             "demo's move with it (docs/SITL.md §6)")
    parser.add_argument("--sitl-defaults", metavar="PATH",
                        help="ArduCopter: the autotest's copter.parm (default: beside the "
                             "binary's tree, or $IBVS_ARDUPILOT_DEFAULTS)")
    parser.add_argument("--pilot-switch", type=float, metavar="S", default=None,
                        help="the pilot switches the autopilot to hold S seconds after the "
                             "engagement (from the ground station's link); the scores end "
                             "there and summary.json times the companion's disengagement")
    parser.add_argument("--gains", default="tuned",
                        help="tuned (configs/gains_tuned.toml, default), paper "
                             "(configs/gains_paper.toml), unshaped (the tuned gains without "
                             "the approach reference, integral and disturbance observer, "
                             "configs/gains_unshaped.toml) "
                             "or a TOML file with a [gains] table")
    parser.add_argument("--camera", choices=CAMERAS, default="realistic",
                        help="the stand-in's camera: realistic (default: motion blur, rolling "
                             "shutter, lens and sensor defects, a textured floor with "
                             "look-alikes, MJPEG) or ideal (sensor noise only, raw frames); "
                             "docs/CAMERA.md")
    parser.add_argument("--airframe", choices=AIRFRAMES, default="standin",
                        help="the stand-in's vehicle: its own (default, configs/vehicle_default.toml) "
                             "or the airframe the dialect's SITL simulates (motors, drag), to "
                             "compare with that SITL flight for flight (docs/STANDIN.md)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.add_argument("--randomize", action="store_true",
                        help="fly the randomized scenario of this seed (start, dhat(0), mass, "
                             "noise, gusts): flight K of `ibvs sweep` (docs/SWEEP.md)")
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--realtime", action="store_true",
                        help="real time, for watching: camera views on :8090 and :8091")
    parser.add_argument("--sim-limit", type=float, default=240.0, metavar="S",
                        help="simulated-time limit of the whole flight (default 240 s)")
    parser.add_argument("--wall-limit", type=float, default=900.0, metavar="S",
                        help="wall-time limit of the whole flight (default 900 s)")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.add_argument("--signing", action="store_true",
                        help="fly over MAVLink 2 signed links (a fresh passphrase per flight; "
                             "unsigned frames refused)")
    from sim.sweep.knobs import add_knob_arguments

    add_knob_arguments(parser)  # the sweep's knobs: with --randomize, its flight K exactly


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from sim.demo.flight import run_flight
    from sim.demo.spec import FlightSpec, gains_file

    console = Console(highlight=False)
    for name in ("sim_limit", "wall_limit"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            console.print(f"ibvs demo: --{name.replace('_', '-')} must be a positive number")
            return EXIT_USAGE
    if args.seed < 0:
        console.print("ibvs demo: --seed must be >= 0")
        return EXIT_USAGE
    if args.pilot_switch is not None and not (math.isfinite(args.pilot_switch)
                                              and args.pilot_switch > 0):
        console.print("ibvs demo: --pilot-switch must be a positive number of seconds")
        return EXIT_USAGE
    sitl = args.autopilot != "standin"
    if sitl and args.signing:
        console.print("ibvs demo: --signing cannot be used with a SITL (its key would have "
                      "to be installed first; docs/SITL.md)")
        return EXIT_USAGE
    from sim.sweep.knobs import fixed_tables, parse_envelope, ranges_from_args

    try:
        gains_file(args.gains)
        envelope = parse_envelope(args.envelope)
        ranges = ranges_from_args(args) if args.randomize else None
        tables = {} if args.randomize else fixed_tables(args)
    except ValueError as exc:
        console.print(f"ibvs demo: {exc}")
        return EXIT_USAGE
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        console.print(f"ibvs demo: --out {out} exists and is not a folder")
        return EXIT_USAGE
    options = {"realtime": args.realtime, "sim_limit_s": args.sim_limit,
               "wall_limit_s": args.wall_limit,
               "signing_passphrase": secrets.token_hex(16) if args.signing else "",
               "camera": args.camera, "airframe": args.airframe,
               "envelope": envelope,
               "say": lambda text: console.print(f"[dim]demo[/dim] {text}", markup=True,
                                                 soft_wrap=True)}
    title = f"ibvs demo: {args.dialect}, gains {args.gains}, seed {args.seed}"
    if sitl:
        from sim.sitl.flight import sitl_spec_fields

        try:
            sitl_options = sitl_spec_fields(args.autopilot, args.sitl_binary,
                                            args.sitl_instance, args.sitl_defaults)
        except ValueError as exc:
            console.print(f"ibvs demo: {exc}")
            return EXIT_USAGE
        options.update(sitl_options)
        title = (f"ibvs demo: {args.autopilot} ({sitl_options['sitl_binary']}), gains "
                 f"{args.gains}, seed {args.seed}")
    if args.pilot_switch is not None:
        from sim.demo.spec import pilot_switch_fields

        options.update(pilot_switch_fields(args.pilot_switch))
    dialect = options.pop("dialect", args.dialect)  # a SITL's is its autopilot's
    if args.randomize:
        from sim.sweep.campaign import flight_spec

        spec, scenario = flight_spec(args.seed, dialect, args.gains, out, ranges, **options)
        title += " (randomized)"
    else:
        spec = FlightSpec(dialect=dialect, gains=args.gains, seed=args.seed, out_dir=out,
                          tables=tables, **options)
    console.rule(title)
    if args.randomize:
        s = scenario
        console.print(f"scenario of seed {s.seed}: start {list(s.start_ned_m)} m, dhat(0) "
                      f"{s.dhat0_m:g} m (d = {s.depth_m:g} m), mass x{s.mass_scale:g}, image "
                      f"noise {s.noise_std:g}, gusts {s.gust_std_m_s:g} m/s"
                      + "".join(f", {label} {value}" for label, value in (
                          ("centroid noise (px)", s.centroid_noise_px),
                          ("latency (ms)", s.latency_ms),
                          ("wind (m/s NED)", s.wind_ned_m_s)) if value is not None))
    result = run_flight(spec)
    if result.summary is not None and not args.no_figures and result.flight_log is not None:
        try:
            _figures(result, out)
        except Exception as exc:  # noqa: BLE001 - the flight's verdict stands without them
            console.print(f"[yellow]figures not drawn: {exc}[/yellow]")
    if result.summary is not None:
        console.print(_table(result.summary))
        switch = result.summary.get("pilot_switch")
        if switch:
            console.print(f"pilot switch to {switch['mode']}: companion disengaged "
                          f"{switch.get('latency_from_accept_ms')} ms after the autopilot "
                          f"accepted it, {switch.get('latency_from_heartbeat_ms')} ms after "
                          f"its HEARTBEAT; engagements {switch.get('engagements')}")
    console.print(f"outputs in {out}/: summary.json, flight.toml, truth/truth.csv, "
                  "companion/flight-*.jsonl (+ .tlog), fig1..fig5 .png, standin.out, "
                  "companion.out")
    if result.probe_timeouts:
        console.print(f"[yellow]{result.probe_timeouts} plan command(s) timed by a wall-clock "
                      "hold (the companion did not answer its control socket in time; a very "
                      "loaded host?): this flight may differ from another run of its seed"
                      "[/yellow]")
    verdict = _verdict(result)
    if verdict is None:
        console.print(f"[green]converged[/green] in {result.sim_s:.1f} s of simulated time "
                      f"({result.wall_s:.1f} s wall, {result.rtf():.1f}x real time)")
        return EXIT_OK
    console.print(f"[red]FAILED[/red]: {verdict}")
    return EXIT_FAILED


def _verdict(result) -> str | None:
    """None when the flight converged; else what went wrong. The plan's own check (inside the
    5 % band for the hold) is not the whole story: the scores can still say no (a failsafe
    in the hold, a final error above 5 cm), and then the demo did not converge either."""
    if not result.ok:
        return result.failure
    s = result.summary
    if s is None:
        return "the flight was not scored"
    if not s.get("converged"):
        reasons = [f"failsafe {f}" for f in s.get("failsafes") or []]
        if s.get("ground_contact"):
            reasons.append("ground contact")
        err = s.get("final_position_error_m")
        if err is not None and err > 0.05:
            reasons.append(f"final error {err * 100:.1f} cm > 5 cm")
        if s.get("settling_time_s") is None:
            reasons.append("never settled into 5 %")
        return "the scores say not converged: " + ("; ".join(reasons) or "see summary.json")
    return None


def _figures(result, out: Path) -> None:
    from sim.demo.analysis import read_truth
    from sim.demo.figures import draw_all

    s = result.summary
    draw_all(result.flight_log, result.truth_csv, read_truth(result.truth_csv), out,
             s["engaged_at_s"], s["scored_until_s"])


def _table(summary: dict):
    from rich.table import Table

    table = Table(title="summary.json", show_header=True)
    table.add_column("score")
    table.add_column("value", justify="right")
    limits = summary.get("envelope") or {}
    outside = set(summary.get("envelope_violations") or ())
    for key, label, fmt in SUMMARY_ROWS:
        value = summary.get(key)
        if key in limits:  # a path score: its envelope limit beside it, red when exceeded
            label += " (<= " + fmt.format(limits[key]) + ")"
        if value is None:
            text = "-"
        elif isinstance(value, list):
            text = "none" if not value else json.dumps(value)
        else:
            try:
                text = fmt.format(value)
            except (TypeError, ValueError):
                text = str(value)
        bad = key in outside or (key == "envelope_ok" and value is False)
        table.add_row(label, f"[red]{text}[/red]" if bad else text)
    return table
