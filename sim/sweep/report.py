"""The campaign's report, drawn from its records alone at any time (`ibvs sweep report DIR`):
DIR/sweep.md and DIR/sweep.json. A study's variants first side by side (success, settling,
final error and the pilot envelope's figures, docs/SCORING.md §9), then each one's own tables.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from sim.sweep.outcome import (
    CONVERGED_FINAL_ERROR_M,
    GOAL_FINAL_ERROR_M,
    primary_cause,
    why_failed,
)
from sim.sweep.stats import BREAKDOWNS, fmt_value, score_table, statistics


def seed_ranges(seeds: Iterable[int]) -> str:
    """`0..9, 12, 15..16`: the seeds as runs of consecutive numbers."""
    runs: list[list[int]] = []
    for s in sorted(set(seeds)):
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return ", ".join(f"{a}" if a == b else f"{a}..{b}" for a, b in runs) or "none"


def _run_text(meta: dict) -> str:
    """The last run's workers and wall time, when the report follows a run."""
    parts = [str(meta["workers"])] if meta.get("workers") else []
    if meta.get("wall_s") is not None:
        parts.append(f"{meta['wall_s']:.0f} s wall (last run)")
    return (", " + ", ".join(parts)) if parts else ""


def report_markdown(meta: dict, stats: dict, records: list[dict], variant: str = "",
                    level: int = 1) -> str:
    """One variant's part of sweep.md (the whole of it for a campaign of one): its table,
    distributions and worst cases; `level`: its heading's level."""
    by_seed = {r["seed"]: r for r in records}
    h = "#" * level
    title = (f"variant {variant}" if variant else
             f"ibvs sweep: {stats['flights']} flights, {meta['dialect']}, gains {meta['gains']}")
    lines = [
        f"{h} {title}",
        "",
        f"Seeds {seed_ranges(r['seed'] for r in records)}{_run_text(meta)}. Success = converged as "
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
        lines += ["", f"{h}# Failures by primary cause and dhat(0)/d", "",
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
    lines += ["", f"{h}# Worst flights", "",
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


# the comparison's columns: (heading, statistics key, quantiles shown, scale, digits)
COMPARED = (
    ("settling s, median / p95", "settling_time_s", ("median", "p95"), 1.0, 2),
    ("final error cm, median / p95 / max", "final_position_error_m", ("median", "p95", "max"),
     100.0, 2),
    ("height excursion m, p95 / max", "height_excursion_m", ("p95", "max"), 1.0, 2),
    ("peak vertical speed m/s, p95 / max", "peak_vertical_speed_m_s", ("p95", "max"), 1.0, 2),
    ("peak horizontal speed m/s, p95 / max", "peak_horizontal_speed_m_s", ("p95", "max"), 1.0,
     2),
    ("max tilt deg, p95 / max", "max_tilt_deg", ("p95", "max"), 1.0, 1),
    ("path ratio, p95 / max", "path_ratio", ("p95", "max"), 1.0, 2),
)


def comparison_table(names: list[str], stats: dict[str, dict]) -> list[str]:
    """The variants side by side, one row each."""
    lines = ["| variant | flights | success | final <= 2 cm | inside the envelope | "
             + " | ".join(c[0] for c in COMPARED) + " |",
             "| --- |" + " ---: |" * (4 + len(COMPARED))]
    for name in names:
        s = stats[name]
        env = s.get("within_envelope") or {}
        cells = [f"{s['successes']}/{s['flights']} ({s['success_rate'] * 100:.0f} %)",
                 f"{s.get('within_goal_final_error', 0)}/{s['flights']}",
                 f"{env['within']}/{env['judged']}" if env.get("judged") else "-"]
        for _, key, quantiles, scale, digits in COMPARED:
            d = s.get(key)
            cells.append("-" if d is None else " / ".join(
                fmt_value(d[q], scale, digits) for q in quantiles))
        lines.append(f"| {name} | {s['flights']} | " + " | ".join(cells) + " |")
    return lines


def variant_names(meta: dict, records: list[dict]) -> list[str]:
    """The variants in the campaign's order (then any only the records name)."""
    names = [v["name"] for v in meta.get("variants", [])]
    for r in records:
        if r.get("variant", "") not in names:
            names.append(r.get("variant", ""))
    return names


def write_outputs(out_dir: Path, meta: dict, records: list[dict]) -> tuple[dict, str]:
    """DIR/sweep.md and DIR/sweep.json from the records (sorted by variant and seed); the
    statistics per variant and the report's text."""
    names = variant_names(meta, records)
    order = {n: i for i, n in enumerate(names)}
    records = sorted(records, key=lambda r: (order[r.get("variant", "")], r["seed"]))
    groups = {n: [r for r in records if r.get("variant", "") == n] for n in names}
    groups = {n: g for n, g in groups.items() if g}
    stats = {n: statistics(g) for n, g in groups.items()}
    if len(groups) <= 1:
        name = next(iter(groups), "")
        report = report_markdown(meta, stats.get(name) or statistics([]), groups.get(name, []),
                                 variant=name)
    else:
        flights = sum(s["flights"] for s in stats.values())
        parts = [f"# ibvs sweep: {len(groups)} variants, {flights} flights, {meta['dialect']}, "
                 f"gains {meta['gains']}", "",
                 *comparison_table(list(groups), stats), ""]
        report = "\n".join(parts) + "\n" + "\n".join(
            report_markdown(meta, stats[n], g, variant=n, level=2) for n, g in groups.items())
    (out_dir / "sweep.json").write_text(json.dumps(
        {"meta": meta, "variants": [{"name": n, "statistics": s} for n, s in stats.items()],
         "flights": records}, indent=1) + "\n")
    (out_dir / "sweep.md").write_text(report)
    return stats, report
