"""One flight of a Monte Carlo campaign (docs/SWEEP.md): what it flies and the task that flies
it on a worker.

Flight K (K = seed) of a variant flies the scenario `sim.sweep.scenario.draw_scenario(K)`
within the variant's ranges, with the demo's flight plan (sim/demo/plan.py); each flight
starts its own stand-in and companion on fresh ports, in its own output folder.
`ibvs demo --seed K --randomize` (plus the campaign's --dialect, --gains and knobs,
sim/sweep/knobs.py) replays flight K: it builds the same FlightSpec through `flight_spec`.
"""

from __future__ import annotations

import json
import pickle
import shutil
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.dialect import Dialect
from sim.scoring import DEFAULT_ENVELOPE, Envelope
from sim.sweep.flight_process import FlightHost
from sim.sweep.outcome import is_success
from sim.sweep.scenario import DEFAULT_RANGES, Ranges
from sim.sweep.variants import VariantPlan, write_gains

FLIGHT_WALL_LIMIT_S = 600.0
FLIGHT_SIM_LIMIT_S = 240.0
PROCESS_MARGIN_S = 60.0  # start-up and scoring around the flight's own wall-time limit
FLIGHTS_DIR = "flights"
JOB_FILE, RECORD_FILE = "job.pickle", "record.json"


@dataclass(frozen=True)
class FlightJob:
    """Everything a worker needs to fly one flight (plain data: it travels to the worker)."""

    seed: int
    dialect: Dialect
    gains: str
    out_dir: str
    replay: str
    keep_logs: bool = False
    ranges: Ranges = DEFAULT_RANGES
    envelope: Envelope = DEFAULT_ENVELOPE
    variant: str = ""
    gains_tables: dict[str, Any] | None = None  # the variant's own gains file (None: `gains`)

    @property
    def key(self) -> tuple[str, int]:
        return self.variant, self.seed


def flight_spec(seed: int, dialect: Dialect = Dialect.PX4, gains: str = "tuned", out_dir: Path | str =
                "out/demo", ranges: Ranges = DEFAULT_RANGES, **overrides):
    """The randomized FlightSpec of flight `seed` within `ranges` and its Scenario (shared with
    `ibvs demo --randomize`, so both fly the same thing). `overrides`: other FlightSpec fields
    (ports, output, progress, envelope) that do not change what is flown up to the end of the
    scored hold."""
    from sim.demo.spec import FlightSpec
    from sim.sweep.scenario import randomized_spec

    fields = {"sim_limit_s": FLIGHT_SIM_LIMIT_S, **overrides}
    base = FlightSpec(dialect=dialect, gains=gains, seed=seed, out_dir=Path(out_dir), **fields)
    return randomized_spec(base, ranges)


def replay_command(seed: int, dialect: Dialect, gains: str, knobs: str = "") -> str:
    """The command line that flies campaign flight `seed` again, alone (`knobs`: the
    campaign's knob options as text)."""
    extra = "" if dialect == Dialect.PX4 else f" --dialect {dialect}"
    extra += "" if gains == "tuned" else f" --gains {gains}"
    extra += f" {knobs}" if knobs else ""
    return f"ibvs demo --seed {seed} --randomize{extra}"


def flight_jobs(plans: list[VariantPlan], seeds: Iterable[int], *, dialect: Dialect,
                out_dir: Path, keep_logs: bool = False) -> list[FlightJob]:
    """Every variant times every seed, each flight in DIR/flights/[<variant>/]seed-K."""
    jobs = []
    for plan in plans:
        folder = out_dir / FLIGHTS_DIR / plan.folder
        for seed in seeds:
            jobs.append(FlightJob(
                seed, dialect, plan.gains, str(folder / f"seed-{seed:06d}"),
                replay_command(seed, dialect, plan.replay_gains(out_dir), plan.knobs),
                keep_logs, plan.ranges, plan.envelope, plan.name, plan.gains_tables))
    return jobs


_HOSTS: dict[int, FlightHost] = {}  # each worker thread's flight process, by thread


def fly_one(job: FlightJob) -> dict:
    """The task: fly one randomized flight in the worker thread's flight process
    (sim/sweep/flight_process.py); its record (never raises). Idempotent: the flight's folder
    is emptied first, so a flight flown again (its worker died) starts afresh."""
    out = Path(job.out_dir)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    job_file, record_file = out / JOB_FILE, out / RECORD_FILE
    job_file.write_bytes(pickle.dumps(job))
    host = _HOSTS.setdefault(threading.get_ident(), FlightHost())
    problem = host.fly(job_file, record_file, FLIGHT_WALL_LIMIT_S + PROCESS_MARGIN_S)
    try:
        if problem is None:
            return json.loads(record_file.read_text())
    except (OSError, ValueError) as exc:
        problem = f"its record is unreadable: {exc}"
    return lost_flight(job, f"the flight's process failed: {problem}")


def fly(job: FlightJob) -> dict:
    """Fly one randomized flight here; its record (never raises)."""
    out = Path(job.out_dir)
    record: dict = {"variant": job.variant, "seed": job.seed, "out_dir": str(out),
                    "replay": job.replay}
    try:
        gains = job.gains
        if job.gains_tables is not None:
            gains = str(write_gains(out / "variant_gains.toml", job.gains_tables))
        # landing adds nothing to the scores (they end where the plan asks to land)
        spec, scenario = flight_spec(job.seed, job.dialect, gains, out, job.ranges,
                                     land=False, prefer_default_ports=False,
                                     wall_limit_s=FLIGHT_WALL_LIMIT_S, envelope=job.envelope)
        record["draws"] = scenario.to_dict()
        from sim.demo.flight import run_flight

        result = run_flight(spec)
        # probe timeouts: plan commands timed by the wall clock, on a host too loaded for
        # the companion to answer in time; such a flight may differ from another run by a tick
        record.update({"failure": result.failure, "summary": result.summary,
                       "wall_s": round(result.wall_s, 2), "sim_s": round(result.sim_s, 2),
                       "probe_timeouts": result.probe_timeouts})
    except Exception as exc:  # noqa: BLE001 - one broken flight must not end the campaign
        record.update({"failure": f"{type(exc).__name__}: {exc}", "summary": None})
    record["success"] = is_success(record.get("summary"))
    record.update({"host": socket.gethostname(), "finished_unix_s": round(time.time(), 3)})
    if record["success"] and not job.keep_logs:
        # 3 MB of logs per flight: keep the failures' (to investigate), drop the rest
        for sub in ("truth", "companion"):
            shutil.rmtree(out / sub, ignore_errors=True)
    return record


def lost_flight(job: FlightJob, why: str) -> dict:
    """The record of a flight whose task never returned (its workers kept dying)."""
    return {"variant": job.variant, "seed": job.seed, "out_dir": job.out_dir,
            "replay": job.replay, "failure": why, "summary": None, "success": False,
            "finished_unix_s": round(time.time(), 3)}
