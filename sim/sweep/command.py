"""`ibvs sweep`: a Monte Carlo campaign of randomized demo flights (docs/SWEEP.md).

N flights, seeds S .. S+N-1, each a full closed loop (`ibvs sim --lockstep` + `ibvs run` +
the demo's plan) in one of W worker processes, with a progress bar. Prints and writes
(DIR/sweep.md, DIR/sweep.json) the success rate, the distributions of the settling time and
the final error, and the worst flights, each with the `ibvs demo --seed K --randomize`
command that flies it again.

Exit codes: 0 the campaign ran (whatever its success rate); 1 interrupted; 2 bad options.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

from companion.dialect import Dialect, dialect_argument

EXIT_OK = 0
EXIT_INTERRUPTED = 1
EXIT_USAGE = 2
MAX_FLIGHTS = 100_000
MAX_WORKERS = 64


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--flights", type=int, default=200, metavar="N",
                        help="number of flights (default 200)")
    parser.add_argument("--workers", type=int, default=2, metavar="W",
                        help="parallel flights (default 2; each is 2 processes + a worker)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the first flight; flight i uses S + i (default 0)")
    parser.add_argument("--dialect", type=dialect_argument, choices=tuple(Dialect), default=Dialect.PX4,
                        help="the stand-in's autopilot personality (default px4)")
    parser.add_argument("--gains", default="tuned",
                        help="tuned (default), paper, unshaped or a TOML file with a [gains] "
                             "table")
    parser.add_argument("--out", default="out/sweep", metavar="DIR",
                        help="output folder (default out/sweep)")
    parser.add_argument("--keep-logs", action="store_true",
                        help="keep every flight's logs (default: only the failed flights')")
    parser.add_argument("--report-only", action="store_true",
                        help="fly nothing: rewrite DIR/sweep.md from DIR/sweep.json and print it")
    from sim.sweep.knobs import add_knob_arguments

    add_knob_arguments(parser)


def _check(args: argparse.Namespace) -> str | None:
    from sim.demo.flight import gains_file
    from sim.sweep.knobs import parse_envelope, ranges_from_args

    if not 1 <= args.flights <= MAX_FLIGHTS:
        return f"--flights must be 1..{MAX_FLIGHTS}, got {args.flights}"
    if not 1 <= args.workers <= MAX_WORKERS:
        return f"--workers must be 1..{MAX_WORKERS}, got {args.workers}"
    if args.seed < 0:
        return f"--seed must be >= 0, got {args.seed}"
    try:
        gains_file(args.gains)
        ranges_from_args(args)
        parse_envelope(args.envelope)
    except ValueError as exc:
        return str(exc)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a folder"
    return None


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from sim.sweep.campaign import run_campaign, write_outputs
    from sim.sweep.knobs import knob_options, parse_envelope, ranges_from_args

    console = Console(highlight=False)
    problem = _check(args)
    if problem:
        console.print(f"ibvs sweep: {problem}")
        return EXIT_USAGE
    out = Path(args.out).resolve()
    if args.report_only:
        return _report_only(out, console)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(args.seed, args.seed + args.flights)
    ranges, envelope, knobs = ranges_from_args(args), parse_envelope(args.envelope), knob_options(args)
    console.rule(f"ibvs sweep: {args.flights} flights, {args.dialect}, gains {args.gains}, "
                 f"{args.workers} workers" + (f", {knobs}" if knobs else ""))
    successes = failures = 0
    code = _code_version()  # at the start: the processes import the tree as it is now
    wall0 = time.monotonic()
    progress = Progress(TextColumn("[bold]flights"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[tally]}"), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("flights", total=args.flights, tally="")

        def on_done(rec: dict) -> None:
            nonlocal successes, failures
            if rec.get("success"):
                successes += 1
            else:
                failures += 1
                from sim.sweep.campaign import why_failed
                progress.console.print(f"[red]seed {rec['seed']} failed[/red]: "
                                       f"{why_failed(rec)}  ({rec['replay']})")
            progress.update(task, advance=1,
                            tally=f"[green]{successes} ok[/green] [red]{failures} failed[/red]")

        try:
            records = run_campaign(seeds, dialect=args.dialect, gains=args.gains, out_dir=out,
                                   workers=args.workers, keep_logs=args.keep_logs,
                                   ranges=ranges, envelope=envelope, knobs=knobs,
                                   on_done=on_done)
        except KeyboardInterrupt:
            console.print("ibvs sweep: interrupted (the running flights stop their processes)")
            return EXIT_INTERRUPTED
    meta = {"dialect": args.dialect, "gains": args.gains, "first_seed": args.seed,
            "workers": args.workers, "wall_s": time.monotonic() - wall0,
            "code": code, "knobs": knobs, "ranges": asdict(ranges),
            "envelope": asdict(envelope)}
    stats, report = write_outputs(out, meta, records)
    console.print(report, markup=False, soft_wrap=True)
    console.print(f"written: {out / 'sweep.md'}, {out / 'sweep.json'}; "
                  f"failed flights' logs under {out / 'flights'}")
    return EXIT_OK


def _code_version() -> dict | None:
    """The commit flown and the tracked files changed since (a campaign is only as
    replayable as its code); None outside a git checkout (an installed wheel)."""
    import subprocess

    from sim.demo.child_env import import_root

    repo = import_root()
    if not (repo / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=repo, capture_output=True, text=True, timeout=10,
                               check=True).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "modified": [line[3:] for line in dirty if line.strip()]}


def _report_only(out: Path, console) -> int:
    import json

    from sim.sweep.campaign import write_outputs

    path = out / "sweep.json"
    try:
        data = json.loads(path.read_text())
        meta, records = data["meta"], data["flights"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        console.print(f"ibvs sweep --report-only: cannot read {path}: {exc}")
        return EXIT_USAGE
    _, report = write_outputs(out, meta, records)
    console.print(report, markup=False, soft_wrap=True)
    return EXIT_OK
