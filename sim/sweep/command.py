"""`ibvs sweep`: a Monte Carlo campaign of randomized demo flights (docs/SWEEP.md).

N flights, seeds S .. S+N-1, for each variant of a study (`--grid`, `--study`; one variant
by default), each a full closed loop (`ibvs sim --lockstep` + `ibvs run` + the demo's plan)
as a dask.distributed task: on a LocalCluster of W worker processes, or on a running cluster
(`--scheduler tcp://HOST:PORT`). Each finished flight's record is appended to
DIR/records.jsonl at once, so `--resume` continues an interrupted campaign and `ibvs sweep
report DIR` draws the report (DIR/sweep.md, DIR/sweep.json) from the records at any time:
the success rate, the score distributions, the variants side by side, and the worst
flights, each with the `ibvs demo --seed K --randomize` command that flies it again.

Exit codes: 0 the campaign ran (whatever its success rate); 1 interrupted; 2 bad options;
3 the scheduler cannot be reached.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from pathlib import Path

from companion.dialect import Dialect, dialect_argument

EXIT_OK = 0
EXIT_INTERRUPTED = 1
EXIT_USAGE = 2
EXIT_NO_CLUSTER = 3
MAX_FLIGHTS = 100_000
MAX_WORKERS = 64
DEFAULT_WORKERS = 2
CONNECT_TIMEOUT_S = 30.0  # to reach a --scheduler (distributed.Client's timeout)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", nargs="?", choices=("report",),
                        help="report: fly nothing, draw DIR's report from its records")
    parser.add_argument("folder", nargs="?", metavar="DIR",
                        help="the campaign folder of `report` (default: --out)")
    parser.add_argument("--flights", type=int, default=200, metavar="N",
                        help="flights per variant (default 200)")
    parser.add_argument("--workers", type=int, default=None, metavar="W",
                        help=f"worker processes of the local cluster, one flight each "
                             f"(default {DEFAULT_WORKERS}; a flight is 2 busy processes)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="fly on this running dask cluster instead of a local one")
    parser.add_argument("--connect-timeout", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
                        help=f"how long to try to reach --scheduler before giving up "
                             f"(default {CONNECT_TIMEOUT_S:g} s)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the first flight; flight i uses S + i (default 0)")
    parser.add_argument("--dialect", type=dialect_argument, choices=tuple(Dialect), default=Dialect.PX4,
                        help="the stand-in's autopilot personality (default px4)")
    parser.add_argument("--gains", default="tuned",
                        help="tuned (default), paper, unshaped or a TOML file with a [gains] "
                             "table")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="a study axis: each value a variant (KEY: gains, a knob such as "
                             "latency, or a config key TABLE.KEY such as gains.k); repeatable, "
                             "the variants are every combination")
    parser.add_argument("--study", metavar="FILE.toml",
                        help="the study's variants: [[variant]] tables and a [grid] table")
    parser.add_argument("--out", default="out/sweep", metavar="DIR",
                        help="output folder (default out/sweep)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the campaign in DIR: fly only the flights it has no "
                             "record of")
    parser.add_argument("--keep-logs", action="store_true",
                        help="keep every flight's logs (default: only the failed flights')")
    from sim.sweep.knobs import add_knob_arguments

    add_knob_arguments(parser)


def _check(args: argparse.Namespace) -> str | None:
    from sim.demo.flight import gains_file
    from sim.sweep.knobs import parse_envelope, ranges_from_args

    if not 1 <= args.flights <= MAX_FLIGHTS:
        return f"--flights must be 1..{MAX_FLIGHTS}, got {args.flights}"
    if args.workers is not None and not 1 <= args.workers <= MAX_WORKERS:
        return f"--workers must be 1..{MAX_WORKERS}, got {args.workers}"
    if args.scheduler is not None:
        if args.workers is not None:
            return "--workers sizes the local cluster: a --scheduler's workers are its own"
        if not (math.isfinite(args.connect_timeout) and args.connect_timeout > 0):
            return f"--connect-timeout must be a positive number of seconds, got {args.connect_timeout:g}"
        if "://" not in args.scheduler:
            return f"--scheduler: expected an address like tcp://HOST:PORT, got {args.scheduler!r}"
    if args.seed < 0:
        return f"--seed must be >= 0, got {args.seed}"
    if args.folder is not None and args.action is None:
        return f"unexpected argument {args.folder!r} (did you mean `ibvs sweep report DIR`?)"
    try:
        gains_file(args.gains)
        ranges_from_args(args)
        parse_envelope(args.envelope)
    except ValueError as exc:
        return str(exc)
    out = Path(args.folder or args.out)
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a folder"
    return None


def _plans(args: argparse.Namespace):
    """The study's variants resolved (ValueError naming what is wrong)."""
    from sim.sweep.study import expand, parse_axis, read_study
    from sim.sweep.variants import resolve

    listed, axes = read_study(Path(args.study)) if args.study else ([], [])
    axes += [parse_axis(text) for text in args.grid]
    return resolve(expand(listed, axes), args)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from sim.sweep.records import CampaignMismatch

    console = Console(highlight=False)
    problem = _check(args)
    if problem:
        console.print(f"ibvs sweep: {problem}", markup=False, soft_wrap=True)
        return EXIT_USAGE
    try:
        if args.action == "report":
            return _report(Path(args.folder or args.out).resolve(), console)
        return _fly(args, console)
    except (ValueError, CampaignMismatch) as exc:
        console.print(f"ibvs sweep: {exc}", markup=False, soft_wrap=True)
        return EXIT_USAGE


def _fly(args: argparse.Namespace, console) -> int:
    from sim.sweep.campaign import flight_jobs
    from sim.sweep.cluster import dashboard_link, dask_client, run_flights
    from sim.sweep.knobs import knob_options
    from sim.sweep.progress import Progress
    from sim.sweep.records import RecordWriter, flown, open_campaign
    from sim.sweep.variants import write_replay_files

    plans = _plans(args)
    out = Path(args.out).resolve()
    knobs = knob_options(args)
    spec = {"dialect": str(args.dialect), "gains": args.gains, "knobs": knobs,
            "variants": [p.identity() for p in plans]}
    done = flown(open_campaign(out, spec, args.resume))
    write_replay_files(plans, out)
    seeds = range(args.seed, args.seed + args.flights)
    jobs = [j for j in flight_jobs(plans, seeds, dialect=args.dialect, out_dir=out,
                                   keep_logs=args.keep_logs) if j.key not in done]
    workers = args.workers or DEFAULT_WORKERS
    where = (f"the cluster at {args.scheduler}" if args.scheduler
             else f"a local cluster of {workers} workers")
    console.rule(f"ibvs sweep: {args.flights} flights x {len(plans)} variant"
                 f"{'s' if len(plans) > 1 else ''}, {args.dialect}, gains {args.gains}"
                 + (f", {knobs}" if knobs else ""))
    if done:
        console.print(f"resuming {out}: {len(done)} flights recorded, {len(jobs)} to fly")
    code = _code_version()  # at the start: the processes import the tree as it is now
    wall0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        try:
            client = stack.enter_context(dask_client(args.scheduler, workers, args.connect_timeout))
        except OSError as exc:  # distributed's connection timeout
            console.print(f"ibvs sweep: cannot reach the scheduler {args.scheduler}: {exc}",
                          markup=False, soft_wrap=True)
            return EXIT_NO_CLUSTER
        link = dashboard_link(client)
        console.print(f"flying on {where}" + (f"; dashboard: {link}" if link else ""),
                      markup=False)
        progress = stack.enter_context(Progress(console, len(jobs)))
        writer = stack.enter_context(RecordWriter(out))

        def on_record(record: dict) -> None:
            writer.write(record)
            progress.done(record)

        try:
            run_flights(client, jobs, on_record)
        except KeyboardInterrupt:
            console.print(f"ibvs sweep: interrupted; the finished flights are recorded in "
                          f"{out}: --resume flies the rest")
            return EXIT_INTERRUPTED
    meta = {**spec, "workers": where, "wall_s": time.monotonic() - wall0, "code": code}
    return _write_report(out, meta, console)


def _report(out: Path, console) -> int:
    from sim.sweep.records import read_spec

    return _write_report(out, read_spec(out), console)


def _write_report(out: Path, meta: dict, console) -> int:
    from sim.sweep.records import RECORDS_FILE, read_records
    from sim.sweep.report import write_outputs

    _, report = write_outputs(out, meta, read_records(out / RECORDS_FILE))
    console.print(report, markup=False, soft_wrap=True)
    console.print(f"written: {out / 'sweep.md'}, {out / 'sweep.json'} (from "
                  f"{out / RECORDS_FILE}); failed flights' logs under {out / 'flights'}")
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
