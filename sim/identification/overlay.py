"""The fidelity figure: one scenario flown on a real SITL and on the stand-in, overlaid.

Both flights' folders are `ibvs demo` outputs (`--autopilot ardupilot-sitl|px4-sitl` and the
stand-in's `--dialect`): their truth/truth.csv (the simulator's true state on both sides)
and summary.json (the scores and the engagement time). Time is counted from each flight's
engagement. The thrust is the one the companion commanded (its flight log's steps). With
`until_s` both flights are scored again (`sim.scoring.score`) over the same window from
engagement, for a real-time SITL flight whose end the host's load disturbed.
`compare_scores` is pure; `draw` writes the figure (matplotlib, Agg).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from sim.scoring import score

# The fidelity the stand-in is held to (docs/STANDIN.md "Calibrated against the real
# autopilots"): the two flights' scores may differ by at most this much.
TOLERANCES = {"settling_time_s": 0.5, "overshoot_xy_percent": 3.0,
              "final_position_error_m": 0.005}


class OverlayError(ValueError):
    """A flight folder without what the comparison needs; the message says what."""


def compare_scores(real: dict, standin: dict) -> dict[str, dict]:
    """Each scored quantity of both flights, their difference and whether it is within the
    tolerance."""
    out = {}
    for key, tol in TOLERANCES.items():
        a, b = real.get(key), standin.get(key)
        if a is None or b is None:
            out[key] = {"real": a, "standin": b, "difference": None, "within": False}
            continue
        diff = float(b) - float(a)
        out[key] = {"real": float(a), "standin": float(b), "difference": diff,
                    "tolerance": tol, "within": abs(diff) <= tol}
    return out


def load_flight(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(summary, truth columns) of one `ibvs demo` output folder."""
    summary_path, truth_path = folder / "summary.json", folder / "truth" / "truth.csv"
    if not summary_path.is_file() or not truth_path.is_file():
        raise OverlayError(f"{folder}: needs summary.json and truth/truth.csv (an ibvs demo "
                           "output folder)")
    summary = json.loads(summary_path.read_text())
    with truth_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise OverlayError(f"{truth_path}: no rows")

    def column(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r.get(name) not in (None, "") else math.nan
                         for r in rows])

    names = ("t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")
    truth = {n: column(n) for n in names}
    steps = []
    for log in sorted((folder / "companion").glob("flight-*.jsonl")):
        with log.open() as f:
            for line in f:
                if '"kind":"step"' in line:
                    rec = json.loads(line)
                    if rec.get("thrust") is not None:
                        steps.append((rec["t"], rec["thrust"]))
    truth["thrust_t_s"], truth["thrust"] = (np.array(c) for c in zip(*steps, strict=True)) \
        if steps else (np.array([]), np.array([]))
    return summary, truth


def rescore(summary: dict, truth: dict[str, np.ndarray], until_s: float,
            goal: tuple[float, float, float]) -> dict:
    """The flight's scores over [engagement, engagement + until_s] from its truth."""
    t = truth["t_s"] - summary["engaged_at_s"]
    sel = (t >= 0.0) & (t <= until_s)
    position = np.column_stack([truth["x_m"], truth["y_m"], truth["z_m"]])[sel]
    return score(t[sel], position, np.array(goal))


def euler_deg(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    w, x, y, z = truth["qw"], truth["qx"], truth["qy"], truth["qz"]
    roll = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    pitch = np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)))
    return roll, pitch


def draw(real_dir: Path, standin_dir: Path, out_png: Path, title: str,
         until_s: float | None = None,
         goal: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> dict[str, dict]:
    """The overlay figure (position, attitude, thrust against time since engagement) and the
    score comparison, which is also returned."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flights = {"real SITL": load_flight(real_dir), "stand-in": load_flight(standin_dir)}
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    styles = {"real SITL": "-", "stand-in": "--"}
    for label, (summary, truth) in flights.items():
        t0 = summary.get("engaged_at_s")
        if t0 is None:
            raise OverlayError(f"{label}: its summary.json has no engaged_at_s")
        t = truth["t_s"] - t0
        end = float(summary.get("scored_until_s", t[-1] + t0)) - t0
        end = end if until_s is None else min(end, until_s)
        window = (t >= -1.0) & (t <= end)
        ls = styles[label]
        for name, colour in (("x_m", "C0"), ("y_m", "C1"), ("z_m", "C2")):
            axes[0].plot(t[window], truth[name][window], ls, color=colour,
                         label=f"{name[0]} {label}")
        roll, pitch = euler_deg(truth)
        axes[1].plot(t[window], roll[window], ls, color="C3", label=f"roll {label}")
        axes[1].plot(t[window], pitch[window], ls, color="C4", label=f"pitch {label}")
        tt = truth["thrust_t_s"] - t0
        keep = (tt >= -1.0) & (tt <= end)
        axes[2].plot(tt[keep], truth["thrust"][keep], ls, color="C5",
                     label=f"commanded thrust {label}")
    axes[0].set_ylabel("position (m, NED, pattern frame)")
    axes[1].set_ylabel("attitude (deg)")
    axes[2].set_ylabel("normalized thrust")
    axes[2].set_xlabel("time since engagement (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    if until_s is None:
        real, standin = flights["real SITL"][0], flights["stand-in"][0]
    else:
        real, standin = (rescore(*flights[k], until_s, goal) for k in ("real SITL", "stand-in"))
    scores = compare_scores(real, standin)
    lines = [f"{k}: real {v['real']:.4g}, stand-in {v['standin']:.4g}"
             if v["real"] is not None and v["standin"] is not None else f"{k}: missing"
             for k, v in scores.items()]
    axes[0].set_title(title + "\n" + "\n".join(lines), fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return scores
