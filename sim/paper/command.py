"""`ibvs paper`: reproduce the paper's Section V run and write its CSV, figures and summary."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from pydantic import Field

from companion.config import CONFIG_DIR, ConfigError, ControlConfig, Section, Vec3, load
from companion.core.errors import CoreError
from companion.core.features import goal_feature, goal_from_q_star
from companion.core.law import Gains
from sim.paper.scenario import FLOWS, PaperRun, PaperScenario, simulate, summarize

CSV_COLUMNS = ["t", "x", "y", "z", "vx", "vy", "vz", "d", "dhat", "rhohat", "L"]


class PaperSection(Section):
    initial_position_m: Vec3 = Field(default_factory=lambda: [2.0, 1.5, -3.0])
    initial_velocity_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    duration_s: float = Field(default=400.0, gt=0, le=100000)


class PaperConfig(ControlConfig):
    paper: PaperSection = Field(default_factory=PaperSection)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder")
    p.add_argument("--config", type=Path, default=CONFIG_DIR / "paper.toml", help="TOML config")
    p.add_argument("--duration", type=float, help="simulated seconds (default from config: 400)")
    p.add_argument("--law", choices=["modified", "theorem41"], help="override the config's law")
    p.add_argument(
        "--flow",
        choices=FLOWS,
        default="sampled",
        help="W from the 25 Hz camera (sampled: midpoint differencing; literal: newest frame's Q) "
        "or the exact continuous W",
    )
    p.add_argument("--initial", type=_vec3, help="initial position x,y,z in m (NED)")
    p.add_argument("--dhat0", type=float, help="initial depth estimate, m")
    for gain in ("k", "sigma", "c", "lambda"):
        p.add_argument(f"--{gain}", type=float, dest=f"gain_{gain}", help=f"override gain {gain}")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def _vec3(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z numbers, got {text!r}") from None
    if len(values) != 3 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    return values


def scenario_from(cfg: PaperConfig, args: argparse.Namespace | None = None) -> PaperScenario:
    pts = cfg.targets.points_inertial()
    goal = goal_of(cfg)
    g = cfg.gains
    gains = Gains(k=g.k, sigma=g.sigma, c=g.c, lam=g.lambda_, law=g.law)
    initial = cfg.paper.initial_position_m
    dhat0 = cfg.estimator.dhat0_m
    duration = cfg.paper.duration_s
    flow = "sampled"
    if args is not None:
        over = {n: getattr(args, f"gain_{n}") for n in ("k", "sigma", "c", "lambda")}
        gains = Gains(
            k=over["k"] or gains.k,
            sigma=over["sigma"] or gains.sigma,
            c=over["c"] or gains.c,
            lam=gains.lam if over["lambda"] is None else over["lambda"],
            law=args.law or gains.law,
        )
        initial = args.initial or initial
        dhat0 = args.dhat0 or dhat0
        duration = args.duration or duration
        flow = args.flow
    return PaperScenario(
        points_ned=pts,
        q_star_A=goal.q_star_A,
        Q0_inv=goal.Q0_inv,
        gains=gains,
        initial_position_m=np.array(initial, float),
        initial_velocity_m_s=np.array(cfg.paper.initial_velocity_m_s, float),
        dhat0_m=dhat0,
        rhohat0=cfg.estimator.rhohat0,
        mass_kg=cfg.vehicle.mass_kg,
        duration_s=duration,
        camera_rate_hz=cfg.camera.rate_hz,
        flow=flow,
    )


def goal_of(cfg: PaperConfig):
    """The goal feature (q*_A, Q0) and its Cartesian position, from either form of goal."""
    pts = cfg.targets.points_inertial()
    if cfg.goal.position_m is not None:
        return goal_feature(pts, np.array(cfg.goal.position_m))
    return goal_from_q_star(np.array(cfg.goal.q_star), pts)


def write_csv(run: PaperRun, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for i in range(len(run.t)):
            x, y, z = run.position[i]
            vx, vy, vz = run.velocity[i]
            w.writerow(
                [f"{run.t[i]:.1f}"]
                + [f"{v:.9g}" for v in (x, y, z, vx, vy, vz, run.d[i], run.dhat[i], run.rhohat[i], run.L[i])]
            )


def write_figures(run: PaperRun, goal: np.ndarray, out: Path) -> list[Path]:
    from companion.plotting.figures import Curve, Level, Panel, draw_panels

    sc = run.scenario
    subtitle = (f"{sc.gains.law} law, flow {sc.flow}, k={sc.gains.k:g} sigma={sc.gains.sigma:g}"
                f" c={sc.gains.c:g} lambda={sc.gains.lam:g}")
    colours = ("tab:blue", "tab:orange", "tab:green")
    t = run.t
    panels = [
        Panel("fig1_trajectory", "Fig. 1: inertial trajectory", "position (m, NED)",
              [Curve(t, run.position[:, i], lab, color=col)
               for i, (lab, col) in enumerate(zip("xyz", colours, strict=True))],
              [Level(float(goal[i]), color=col) for i, col in enumerate(colours)]),
        Panel("fig2_depth", "Fig. 2: true depth and its estimate", "depth (m)",
              [Curve(t, run.d, "true depth d"), Curve(t, run.dhat, "estimate dhat", "--")]),
        Panel("fig3_rhohat", "Fig. 3: adaptive estimate of rho", "rhohat (-)",
              [Curve(t, run.rhohat, "rhohat")],
              [Level(float(run.d[0] / run.dhat[0]), "rho = 1/a = d(0)/dhat(0)")]),
        Panel("fig4_lyapunov", "Fig. 4: Lyapunov function", "L (-)", [Curve(t, run.L)]),
    ]
    return draw_panels(panels, out, subtitle=subtitle)


def print_table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Paper Section V reproduction")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if isinstance(value, float):
            shown = f"{value:.4g}"
        else:
            shown = "never" if value is None and key.startswith("settling") else str(value)
        table.add_row(key, shown)
    Console().print(table)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load(PaperConfig, args.config)
        sc = scenario_from(cfg, args)
        goal = goal_of(cfg).position_ned
        result = simulate(sc)
    except (ConfigError, CoreError) as exc:
        print(f"ibvs paper: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_csv(result, out / "paper_run.csv")
    summary = summarize(result, goal)
    summary["goal_position_m"] = [float(v) for v in goal]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not args.no_plots:
        write_figures(result, goal, out)
    print_table(summary)
    if result.stop_reason:
        print(f"run ended early: {result.stop_reason}", file=sys.stderr)
    print(f"wrote {out}/paper_run.csv, summary.json" + ("" if args.no_plots else " and fig1-4 PNGs"))
    return 0
