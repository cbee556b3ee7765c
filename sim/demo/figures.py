"""Figures of a demo flight: the paper's four (drawn by companion/plotting, as `ibvs plot`
does) from this flight's logs, plus the true trajectory in 3-D."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.demo.analysis import GOAL_NED_M, Truth


def draw_all(flight_log: Path, truth_csv: Path, truth: Truth, out_dir: Path,
             t_engaged: float, t_end: float | None) -> list[Path]:
    """The four figures and fig5_trajectory_3d.png in `out_dir`; returns their paths."""
    from companion.plotting.command import draw, read_truth, series_from_log

    paths = draw(series_from_log(flight_log), read_truth(truth_csv), out_dir, "png")
    paths.append(draw_trajectory_3d(truth, out_dir / "fig5_trajectory_3d.png", t_engaged,
                                    t_end))
    return paths


def draw_trajectory_3d(truth: Truth, path: Path, t_engaged: float,
                       t_end: float | None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t1 = float(truth.t[-1]) if t_end is None else t_end
    servo = truth.window(t_engaged, t1)
    # plotted as (x, y, height) so that up is up
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    p = truth.position
    ax.plot(p[:, 0], p[:, 1], -p[:, 2], color="0.7", lw=0.8, label="whole flight")
    ax.plot(p[servo, 0], p[servo, 1], -p[servo, 2], color="C0", lw=1.6,
            label="companion engaged")
    ax.scatter(*p[servo][0, :2], -p[servo][0, 2], color="C2", s=30, label="engagement")
    ax.scatter(GOAL_NED_M[0], GOAL_NED_M[1], -GOAL_NED_M[2], color="C3", marker="*", s=90,
               label="goal")
    ring = np.linspace(0, 2 * np.pi, 5)[:-1]
    ax.scatter(0.25 * np.cos(ring), 0.25 * np.sin(ring), np.zeros(4), color="k", s=12,
               label="targets")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("height (m)")
    ax.set_title("True trajectory (stand-in ground truth)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
