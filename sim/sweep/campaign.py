"""A Monte Carlo campaign of randomized demo flights (docs/SWEEP.md).

Flight K (K = seed, seed + 1, ...) flies the scenario `sim.sweep.scenario.draw_scenario(K)`
with the demo's flight plan (sim/demo/plan.py) in a worker process; each flight starts
its own stand-in and companion on fresh ports. `ibvs demo --seed K --randomize` (plus the
campaign's --dialect, --gains and knobs, sim/sweep/knobs.py) replays flight K: it builds the
same FlightSpec through `flight_spec` below.

Success of a flight: the summary says `converged` (docs/SCORING.md §5: settled
into 5 % within 60 s, final error <= 5 cm, no failsafe, no ground contact) AND the final
error is <= 2 cm (docs/SCORING.md §6, the tuned gains' target). A flight that never engaged
(no summary) is a failure too.

The statistics (pure functions below) and the report are computed from the flight records
alone, so sweep.json can be re-reported without flying again.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from companion.dialect import Dialect
from sim.scoring import DEFAULT_ENVELOPE, Envelope
from sim.sweep.scenario import DEFAULT_RANGES, Ranges
from sim.sweep.stats import (  # noqa: F401 - quantile, distribution: part of this API
    GOAL_FINAL_ERROR_M,
    distribution,
    envelope_count,
    fmt_value,
    quantile,
    score_distributions,
    score_table,
)

# A flight succeeds when it converged as docs/SCORING.md scores it (sim/scoring.py: settled into
# 5 % within 60 s, final error <= 5 cm, no failsafe, no ground contact). The report also counts
# the successes that meet the final-error goal for the nominal flight (docs/SCORING.md §6), which
# these randomized flights (gusts up to 0.25 m/s std, dhat(0) d/4..4d, mass +-15 %) are not
# held to.
CONVERGED_FINAL_ERROR_M = 0.05
WORST_SHOWN = 10
FLIGHT_WALL_LIMIT_S = 600.0
FLIGHT_SIM_LIMIT_S = 240.0


@dataclass(frozen=True)
class FlightJob:
    seed: int
    dialect: Dialect
    gains: str
    out_dir: str
    keep_logs: bool = False
    ranges: Ranges = DEFAULT_RANGES
    envelope: Envelope = DEFAULT_ENVELOPE
    knobs: str = ""  # the knobs as command-line text (sim/sweep/knobs.py), for the replay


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


def is_success(summary: dict | None) -> bool:
    """docs/SCORING.md §5 "converged" (the summary's own verdict, scored by sim/scoring.py)."""
    return bool(summary) and bool(summary.get("converged"))


def meets_final_error_goal(summary: dict | None) -> bool:
    """A success whose final error also meets the 2 cm of docs/SCORING.md §6."""
    if not is_success(summary):
        return False
    error = summary.get("final_position_error_m")
    return error is not None and error <= GOAL_FINAL_ERROR_M


def fly_one(job: FlightJob) -> dict:
    """Worker: fly one randomized flight; its record for sweep.json (never raises)."""
    out = Path(job.out_dir)
    record: dict = {"seed": job.seed, "out_dir": str(out),
                    "replay": replay_command(job.seed, job.dialect, job.gains, job.knobs)}
    try:
        # landing adds nothing to the scores (they end where the plan asks to land)
        spec, scenario = flight_spec(job.seed, job.dialect, job.gains, out, job.ranges,
                                     land=False, prefer_default_ports=False,
                                     wall_limit_s=FLIGHT_WALL_LIMIT_S, envelope=job.envelope)
        record["draws"] = scenario.to_dict()
        from sim.demo.flight import run_flight

        result = run_flight(spec)
        record.update({"failure": result.failure, "summary": result.summary,
                       "wall_s": round(result.wall_s, 2), "sim_s": round(result.sim_s, 2)})
    except Exception as exc:  # noqa: BLE001 - one broken flight must not end the campaign
        record.update({"failure": f"{type(exc).__name__}: {exc}", "summary": None})
    record["success"] = is_success(record.get("summary"))
    if record["success"] and not job.keep_logs:
        # 3 MB of logs per flight: keep the failures' (to investigate), drop the rest
        for sub in ("truth", "companion"):
            shutil.rmtree(out / sub, ignore_errors=True)
    return record


def run_campaign(seeds: Iterable[int], *, dialect: Dialect, gains: str, out_dir: Path,
                 workers: int, keep_logs: bool = False, ranges: Ranges = DEFAULT_RANGES,
                 envelope: Envelope = DEFAULT_ENVELOPE, knobs: str = "",
                 on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Fly every seed in `workers` processes; records sorted by seed."""
    import multiprocessing

    jobs = [FlightJob(s, dialect, gains, str(out_dir / "flights" / f"seed-{s:06d}"), keep_logs,
                      ranges, envelope, knobs) for s in seeds]
    records: list[dict] = []
    # spawn: a fresh interpreter per worker, nothing inherited from the parent's threads
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        pending = {pool.submit(fly_one, job): job for job in jobs}
        try:
            while pending:
                done, _ = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
                for fut in done:
                    job = pending.pop(fut)
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a worker process died
                        rec = {"seed": job.seed, "failure": f"worker died: {exc}",
                               "summary": None, "success": False,
                               "replay": replay_command(job.seed, dialect, gains, knobs)}
                    records.append(rec)
                    if on_done is not None:
                        on_done(rec)
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            raise
    return sorted(records, key=lambda r: r["seed"])


# ------------------------------------------------------------------------------ statistics


def _dhat0_ratio(rec: dict) -> float | None:
    d = rec.get("draws")
    return d["dhat0_m"] / -d["start_ned_m"][2] if d else None


def _off_axis_deg(rec: dict) -> float | None:
    """How far off the pattern's vertical the start is, seen from the pattern centre."""
    d = rec.get("draws")
    if not d:
        return None
    x, y, z = d["start_ned_m"]
    return math.degrees(math.atan2(math.hypot(x, y), -z))


BREAKDOWNS = {
    # name: (what, edges of the bins)
    "dhat0_over_d": (_dhat0_ratio, (0.25, 0.5, 0.8, 1.25, 2.0, 4.0)),
    "off_axis_deg": (_off_axis_deg, (0.0, 15.0, 30.0, 45.0, 60.0)),
    "mass_scale": (lambda r: (r.get("draws") or {}).get("mass_scale"), (0.85, 0.95, 1.05, 1.15)),
    "gust_std_m_s": (lambda r: (r.get("draws") or {}).get("gust_std_m_s"),
                     (0.0, 0.1, 0.2, 0.3)),
}


def covering(edges: tuple[float, ...], values: list[float]) -> tuple[float, ...]:
    """The edges, extended in their last bin's width until they hold every value (a campaign's
    knobs can draw beyond the default ranges the edges were chosen for)."""
    out = list(edges)
    step = out[-1] - out[-2]
    while values and max(values) > out[-1] and len(out) < 100:
        out.append(round(out[-1] + step, 10))
    while values and min(values) < out[0] and len(out) < 100:
        out.insert(0, round(out[0] - step, 10))
    return tuple(out)


def breakdown(records: list[dict], value: Callable[[dict], float | None],
              edges: tuple[float, ...]) -> list[dict]:
    """Successes per bin [edges[i], edges[i+1]) of one drawn quantity (last bin closed),
    the edges extended to hold every flight's value."""
    edges = covering(edges, [v for v in map(value, records) if v is not None])
    bins = [{"low": lo, "high": hi, "flights": 0, "successes": 0}
            for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    for rec in records:
        v = value(rec)
        if v is None:
            continue
        for i, b in enumerate(bins):
            if b["low"] <= v < b["high"] or (i == len(bins) - 1 and v == b["high"]):
                b["flights"] += 1
                b["successes"] += bool(rec.get("success"))
                break
    return bins


def _badness(rec: dict) -> tuple:
    """Sort key, worst first: failures, then the largest final error, then the slowest."""
    s = rec.get("summary") or {}
    err = s.get("final_position_error_m")
    settle = s.get("settling_time_s")
    return (rec.get("success", False), -(err if err is not None else math.inf),
            -(settle if settle is not None else math.inf))


def statistics(records: list[dict]) -> dict:
    n = len(records)
    ok = [r for r in records if r.get("success")]
    summaries = [r["summary"] for r in records if r.get("summary")]
    return {
        "flights": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "within_goal_final_error": sum(
            1 for r in ok if meets_final_error_goal(r.get("summary"))),
        "not_settled": sum(1 for s in summaries if s.get("settling_time_s") is None),
        "no_summary": n - len(summaries),
        # settling, final error (with the fraction within 2 cm), overshoot, and the path's
        # scores with the fraction within the pilot envelope
        **score_distributions(summaries),
        "within_envelope": envelope_count(summaries),
        "worst": [r["seed"] for r in sorted(records, key=_badness)[:WORST_SHOWN]],
        "failure_causes": _causes(records),
        "breakdowns": {name: breakdown(records, fn, edges)
                       for name, (fn, edges) in BREAKDOWNS.items()},
    }


LATE_SETTLING_S = 30.0  # settled, but after this long: it oscillated first


def primary_cause(rec: dict) -> str:
    """The one cause a failed flight is counted under ("ok" for a success), first match of:
    no summary, a failsafe (its kind), ground contact, never settled, settled late, final
    error 2-5 cm, final error above 5 cm."""
    if rec.get("success"):
        return "ok"
    s = rec.get("summary")
    if s is None:
        return "no summary (failed before or at engagement)"
    if s.get("failsafes"):
        reason = s["failsafes"][0].split(": ", 1)[-1]  # "companion at 12.06 s: <reason>"
        # "IBVS failsafe: depth estimate 30.37 m outside ..." -> up to its numbers
        kind = re.split(r"\s[-\d\[(]", reason)[0]
        return re.sub(r"\s(for|at|of)$", "", kind)[:60]
    if s.get("ground_contact"):
        return "ground contact"
    settle = s.get("settling_time_s")
    if settle is None:
        return "never settled into 5 %"
    if settle > LATE_SETTLING_S:
        return f"settled after {LATE_SETTLING_S:g} s"
    err = s.get("final_position_error_m")
    if err is not None and err > CONVERGED_FINAL_ERROR_M:
        return f"final error > {CONVERGED_FINAL_ERROR_M * 100:g} cm"
    return "not converged"  # the scoring's verdict, for a reason not listed above


def _causes(records: list[dict]) -> dict[str, int]:
    """How many failed flights each primary cause accounts for, most frequent first."""
    counts: dict[str, int] = {}
    for rec in records:
        if not rec.get("success"):
            cause = primary_cause(rec)
            counts[cause] = counts.get(cause, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def why_failed(rec: dict) -> str:
    """One line: what made this flight fail (or its scores when it succeeded)."""
    s = rec.get("summary")
    if s is None:
        return rec.get("failure") or "no summary"
    parts = []
    if s.get("failsafes"):
        parts.append("failsafe: " + "; ".join(s["failsafes"]))
    if s.get("ground_contact"):
        parts.append("ground contact")
    if s.get("settling_time_s") is None:
        parts.append("never settled into 5 %")
    err = s.get("final_position_error_m")
    if err is not None and err > CONVERGED_FINAL_ERROR_M:
        parts.append(f"final error {err * 100:.1f} cm > {CONVERGED_FINAL_ERROR_M * 100:g} cm")
    if rec.get("failure") and not parts:
        parts.append(rec["failure"])
    return ", ".join(parts) if parts else "ok"


# ------------------------------------------------------------------------------ report


def report_markdown(meta: dict, stats: dict, records: list[dict]) -> str:
    """sweep.md: the campaign's table, distributions and worst cases."""
    by_seed = {r["seed"]: r for r in records}
    lines = [
        f"# ibvs sweep: {stats['flights']} flights, {meta['dialect']}, gains {meta['gains']}",
        "",
        f"Seeds {meta['first_seed']}..{meta['first_seed'] + stats['flights'] - 1}, "
        f"{meta['workers']} workers, {meta['wall_s']:.0f} s wall. Success = converged as "
        "docs/SCORING.md scores a flight (sim/scoring.py: settled into 5 % within 60 s, final "
        f"error <= {CONVERGED_FINAL_ERROR_M * 100:g} cm, no failsafe, no ground contact).",
        *([f"Code: commit {meta['code']['commit'][:10]}"
           + (f", modified: {', '.join(meta['code']['modified'])}"
              if meta["code"]["modified"] else "") + "."] if meta.get("code") else []),
        "",
        f"**Success rate: {stats['successes']}/{stats['flights']} "
        f"({stats['success_rate'] * 100:.1f} %)**, of which "
        f"{stats.get('within_goal_final_error', 0)} also have a final error <= "
        f"{GOAL_FINAL_ERROR_M * 100:g} cm (docs/SCORING.md §6, the goal for the nominal flight); "
        f"never settled: {stats['not_settled']}, "
        f"no summary (failed before or at engagement): {stats['no_summary']}.",
        "",
        *_envelope_line(stats),
        *score_table(stats),
    ]
    if stats.get("failure_causes"):
        # primary cause by dhat(0)/d bin: the draw that matters most for this law
        fn, edges = BREAKDOWNS["dhat0_over_d"]
        bins = list(zip(edges[:-1], edges[1:], strict=True))

        def bin_of(rec: dict) -> int | None:
            v = fn(rec)
            return None if v is None else next(
                (i for i, (lo, hi) in enumerate(bins) if lo <= v < hi or v == edges[-1]), None)

        table: dict[str, list[int]] = {}
        for rec in records:
            i = bin_of(rec)
            row = table.setdefault(primary_cause(rec), [0] * (len(bins) + 1))
            if i is not None:
                row[i] += 1
            row[-1] += 1
        order = ["ok", *stats["failure_causes"]]
        lines += ["", "## Failures by primary cause and dhat(0)/d", "",
                  "| cause | " + " | ".join(f"[{lo:g}, {hi:g})" for lo, hi in bins) + " | all |",
                  "| --- |" + " ---: |" * (len(bins) + 1)]
        lines += [f"| {cause} | " + " | ".join(str(n) for n in table[cause]) + " |"
                  for cause in order if cause in table]
    labels = {"dhat0_over_d": "dhat(0)/d", "off_axis_deg": "start off-axis angle, deg",
              "mass_scale": "true mass / assumed", "gust_std_m_s": "gust std, m/s"}
    for name, bins in stats.get("breakdowns", {}).items():
        lines += ["", f"Success by {labels.get(name, name)}: " + ", ".join(
            f"[{b['low']:g}, {b['high']:g}) {b['successes']}/{b['flights']}"
            for b in bins if b["flights"])]
    lines += ["", "## Worst flights", "",
              "| seed | start (m) | dhat0/d | mass | noise | gust (m/s) | settle (s) | "
              "error (cm) | outside the envelope | verdict | replay |",
              "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |"]
    for seed in stats["worst"]:
        r = by_seed[seed]
        d = r.get("draws") or {}
        s = r.get("summary") or {}
        start = d.get("start_ned_m")
        ratio = (d["dhat0_m"] / -start[2]) if start else None
        lines.append(
            f"| {seed} | {[round(v, 2) for v in start] if start else '-'} | {fmt_value(ratio)} | "
            f"{fmt_value(d.get('mass_scale'))} | {fmt_value(d.get('noise_std'), 1, 1)} | "
            f"{fmt_value(d.get('gust_std_m_s'))} | {fmt_value(s.get('settling_time_s'))} | "
            f"{fmt_value(s.get('final_position_error_m'), 100.0)} | "
            f"{', '.join(s.get('envelope_violations') or ()) or '-'} | "
            f"{'ok' if r.get('success') else why_failed(r)} | `{r['replay']}` |")
    return "\n".join(lines) + "\n"


def _envelope_line(stats: dict) -> list[str]:
    """The pilot envelope's verdict over the campaign (nothing when no flight was judged)."""
    count = stats.get("within_envelope") or {}
    if not count.get("judged"):
        return []
    return [f"Within the pilot envelope (docs/SCORING.md §9, every limit): {count['within']}/"
            f"{count['judged']} ({count['within'] / count['judged'] * 100:.1f} %); the table's "
            "`within` column: the fraction at or below each limit (final error: 2 cm).", ""]


def write_outputs(out_dir: Path, meta: dict, records: list[dict]) -> tuple[dict, str]:
    stats = statistics(records)
    report = report_markdown(meta, stats, records)
    (out_dir / "sweep.json").write_text(json.dumps(
        {"meta": meta, "statistics": stats, "flights": records}, indent=1) + "\n")
    (out_dir / "sweep.md").write_text(report)
    return stats, report
