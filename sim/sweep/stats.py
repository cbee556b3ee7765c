"""A campaign's statistics (pure, from the flights' records alone, so that a campaign can be
re-reported at any time without flying): quantiles of each score and, for the scores with a
limit, the fraction of flights within it (the pilot envelope of docs/SCORING.md §9 as each
summary recorded it; the final error's 2 cm of §6), the success counts, the failures' causes
and the success per bin of the drawn quantities."""

from __future__ import annotations

import math
from collections.abc import Callable

from sim.sweep.outcome import GOAL_FINAL_ERROR_M, meets_final_error_goal, primary_cause

WORST_SHOWN = 10

# (label, summary key, scale for display, digits); the table's rows in order
SCORE_ROWS = (
    ("settling time (5 %), s", "settling_time_s", 1.0, 2),
    ("final error, cm", "final_position_error_m", 100.0, 2),
    ("overshoot x-y, %", "overshoot_xy_percent", 1.0, 1),
    ("height excursion, m", "height_excursion_m", 1.0, 2),
    ("path / straight line", "path_ratio", 1.0, 2),
    ("peak vertical speed, m/s", "peak_vertical_speed_m_s", 1.0, 2),
    ("peak horizontal speed, m/s", "peak_horizontal_speed_m_s", 1.0, 2),
    ("max tilt, deg", "max_tilt_deg", 1.0, 1),
)
QUANTILES = ("median", "p90", "p95", "p99", "max")


def quantile(values: list[float], q: float) -> float:
    """Linear-interpolated quantile (numpy's default) of a non-empty list."""
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def distribution(values: list[float]) -> dict | None:
    if not values:
        return None
    return {"n": len(values), "median": quantile(values, 0.5), "p90": quantile(values, 0.9),
            "p95": quantile(values, 0.95), "p99": quantile(values, 0.99), "max": max(values)}


def _limit(summary: dict, key: str) -> float | None:
    if key == "final_position_error_m":
        return GOAL_FINAL_ERROR_M
    return (summary.get("envelope") or {}).get(key)


def score_distributions(summaries: list[dict]) -> dict[str, dict | None]:
    """Per score of SCORE_ROWS: its distribution over the summaries that have it, and where
    it has a limit, `within` (the fraction of those at or below their limit) and `limit`."""
    out: dict[str, dict | None] = {}
    for _, key, _, _ in SCORE_ROWS:
        have = [s for s in summaries if s.get(key) is not None]
        d = distribution([s[key] for s in have])
        judged = [s for s in have if _limit(s, key) is not None]
        if d is not None and judged:
            limits = {_limit(s, key) for s in judged}
            d["limit"] = limits.pop() if len(limits) == 1 else None  # None: mixed campaigns
            d["within"] = sum(s[key] <= _limit(s, key) for s in judged) / len(judged)
        out[key] = d
    return out


def envelope_count(summaries: list[dict]) -> dict:
    """How many flights were judged against an envelope, and how many stayed inside it."""
    judged = [s for s in summaries if "envelope_ok" in s]
    return {"judged": len(judged), "within": sum(bool(s["envelope_ok"]) for s in judged)}


def fmt_value(value, scale: float = 1.0, digits: int = 2) -> str:
    """`value * scale` with `digits` decimals, or - when there is none."""
    return "-" if value is None else f"{value * scale:.{digits}f}"


def score_table(stats: dict) -> list[str]:
    """The markdown table of SCORE_ROWS from `stats` (statistics with score_distributions'
    entries), the limit and the fraction within it beside each quantile."""
    lines = ["| score | n | " + " | ".join(QUANTILES) + " | limit | within |",
             "| --- |" + " ---: |" * (len(QUANTILES) + 3)]
    for label, key, scale, digits in SCORE_ROWS:
        d = stats.get(key)
        if d is None:
            lines.append(f"| {label} | 0 |" + " - |" * (len(QUANTILES) + 2))
            continue
        within = "-" if d.get("within") is None else f"{d['within'] * 100:.0f} %"
        lines.append(f"| {label} | {d['n']} | "
                     + " | ".join(fmt_value(d[q], scale, digits) for q in QUANTILES)
                     + f" | {fmt_value(d.get('limit'), scale, digits)} | {within} |")
    return lines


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


def _causes(records: list[dict]) -> dict[str, int]:
    """How many failed flights each primary cause accounts for, most frequent first."""
    counts: dict[str, int] = {}
    for rec in records:
        if not rec.get("success"):
            cause = primary_cause(rec)
            counts[cause] = counts.get(cause, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))
