"""The campaign's score distributions (pure, from the flights' summaries alone, so that
sweep.json can be re-reported without flying): quantiles of each score and, for the scores
with a limit, the fraction of flights within it (the pilot envelope of docs/SCORING.md §9 as
each summary recorded it; the final error's 2 cm of §6)."""

from __future__ import annotations

import math

GOAL_FINAL_ERROR_M = 0.02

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
