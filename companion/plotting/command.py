"""`ibvs plot LOG`: the paper's four figures from a companion flight log.

Figures (t = 0 at engagement):
1. the trajectory x, y, z (from the stand-in's ground truth with `--truth truth.csv`; without
   it, the image error delta, which is what the companion itself measures),
2. the depth estimate dhat, with the true depth d when the truth is given,
3. the adaptive parameter rhohat,
4. the Lyapunov function: the measurable part sigma/2 |delta|^2 + 1/2 |eps|^2, and the full
   L = that + a/(2 lambda) (1/a - rhohat)^2 with a = dhat/d when the truth is given.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="flight log (flight-*.jsonl) written by `ibvs run`")
    parser.add_argument("--truth", help="the stand-in's ground-truth CSV (truth.csv) of that run")
    parser.add_argument("--out", help="output directory (default: next to the log)")
    parser.add_argument("--format", default="png", choices=["png", "pdf", "svg"])


@dataclass
class Series:
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # s since engagement
    t_abs: np.ndarray = field(default_factory=lambda: np.zeros(0))  # autopilot clock, s
    delta: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    dhat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rhohat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    L_meas: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lam: float = 0.0
    t_engage: float | None = None


class PlotError(ValueError):
    """The log cannot be plotted; the message says why."""


def series_from_log(path: str | Path) -> Series:
    """The engaged frames of a flight log as arrays (pure apart from reading the file)."""
    from companion.service.flight_log import read_flight_log

    try:
        records = list(read_flight_log(path))
    except FileNotFoundError:
        raise PlotError(f"{path}: no such flight log") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlotError(f"{path}: not readable as a flight log ({exc})") from None
    if not records or records[0].get("kind") != "header":
        raise PlotError(f"{path}: not a flight log (no header line)")
    lam = float(records[0].get("config", {}).get("gains", {}).get("lambda", 0.0) or 0.0)
    frames = [r for r in records if r.get("kind") == "frame" and r.get("engaged")
              and r.get("delta") is not None]
    if not frames:
        raise PlotError(f"{path}: the log has no engaged frames (the servo never flew)")
    t_abs = np.array([r["t"] for r in frames], float)
    s = Series(
        t=t_abs - t_abs[0], t_abs=t_abs,
        delta=np.array([r["delta"] for r in frames], float),
        dhat=np.array([r["dhat"] for r in frames], float),
        rhohat=np.array([r["rhohat"] for r in frames], float),
        L_meas=np.array([np.nan if r.get("L_meas") is None else r["L_meas"] for r in frames]),
        lam=lam, t_engage=float(t_abs[0]),
    )
    return s


def read_truth(path: str | Path) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise PlotError(f"{path}: no such ground-truth file") from None
    if not rows or not {"t_s", "x_m", "y_m", "z_m"} <= set(rows[0]):
        raise PlotError(f"{path}: not a ground-truth CSV (needs t_s, x_m, y_m, z_m columns)")
    cols = ("t_s", "x_m", "y_m", "z_m")
    return {c: np.array([float(r[c]) for r in rows]) for c in cols}


def full_lyapunov(s: Series, depth_true: np.ndarray) -> np.ndarray:
    """L with the adaptation term, a = dhat/d from the truth (lambda = 0: no such term)."""
    if s.lam <= 0:
        return s.L_meas
    a = s.dhat / depth_true
    return s.L_meas + a / (2 * s.lam) * (1.0 / a - s.rhohat) ** 2


def draw(s: Series, truth: dict[str, np.ndarray] | None, out_dir: Path, fmt: str) -> list[Path]:
    from companion.plotting.figures import Curve, Panel, draw_panels

    if truth is not None:
        tt = truth["t_s"] - (s.t_engage or 0.0)
        keep = tt >= 0
        depth = np.interp(s.t_abs, truth["t_s"], -truth["z_m"])
        fig1 = Panel("fig1_trajectory", "Fig. 1: inertial trajectory", "position (m, NED)",
                     [Curve(tt[keep], truth[c][keep], lab)
                      for c, lab in (("x_m", "x"), ("y_m", "y"), ("z_m", "z"))])
    else:
        depth = None
        fig1 = Panel("fig1_trajectory", "Fig. 1: image error (no ground truth given)",
                     "image error delta",
                     [Curve(s.t, s.delta[:, i], lab)
                      for i, lab in enumerate(("delta_x", "delta_y", "delta_z"))])
    with_truth = depth is not None
    panels = [
        fig1,
        Panel("fig2_depth", "Fig. 2: depth and its estimate", "depth (m)",
              [Curve(s.t, s.dhat, "dhat (estimate)")]
              + ([Curve(s.t, depth, "d (true)")] if with_truth else [])),
        Panel("fig3_rhohat", "Fig. 3: adaptive parameter", "rhohat",
              [Curve(s.t, s.rhohat, "rhohat")]
              + ([Curve(s.t, depth / s.dhat, "1/a = d/dhat", "--")] if with_truth else [])),
        Panel("fig4_lyapunov", "Fig. 4: Lyapunov function", "L",
              [Curve(s.t, s.L_meas, "measurable part")]
              + ([Curve(s.t, full_lyapunov(s, depth), "full L (with ground truth)")]
                 if with_truth else []),
              log_y=True),
    ]
    return draw_panels(panels, out_dir, fmt=fmt, xlabel="time since engagement (s)", dpi=100)


def run(args: argparse.Namespace) -> int:
    try:
        s = series_from_log(args.log)
        truth = read_truth(args.truth) if args.truth else None
    except PlotError as exc:
        print(f"ibvs plot: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.log).with_suffix("")
    paths = draw(s, truth, out, args.format)
    for p in paths:
        print(p)
    return 0
