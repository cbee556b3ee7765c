"""The drawing of the paper's four figures, shared by `ibvs paper`, `ibvs plot` and `ibvs demo`.

Callers describe what to draw (`Panel`s of `Curve`s, from a simulation or from a flight log);
this module owns how a figure looks and is written, so the three commands draw alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Curve:
    t: np.ndarray
    y: np.ndarray
    label: str | None = None
    style: str = "-"
    color: str | None = None


@dataclass(frozen=True)
class Level:
    """A horizontal reference line (a goal coordinate, a true parameter value)."""

    y: float
    label: str | None = None
    color: str = "k"


@dataclass(frozen=True)
class Panel:
    name: str  # file name without the extension, e.g. "fig1_trajectory"
    title: str
    ylabel: str
    curves: Sequence[Curve]
    levels: Sequence[Level] = field(default_factory=tuple)
    log_y: bool = False


def draw_panels(panels: Sequence[Panel], out_dir: Path, *, fmt: str = "png",
                xlabel: str = "time (s)", subtitle: str = "", dpi: int = 110) -> list[Path]:
    """One figure file per panel in `out_dir`; returns their paths in panel order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for panel in panels:
        fig, ax = plt.subplots(figsize=(7, 4))
        for c in panel.curves:
            ax.plot(c.t, c.y, c.style, color=c.color, label=c.label)
        for level in panel.levels:
            ax.axhline(level.y, color=level.color, ls=":", lw=0.8, label=level.label)
        if panel.log_y:
            ax.set_yscale("log")
        ax.set(xlabel=xlabel, ylabel=panel.ylabel,
               title=panel.title + (f"\n{subtitle}" if subtitle else ""))
        if any(c.label for c in panel.curves) or any(lv.label for lv in panel.levels):
            ax.legend()
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{panel.name}.{fmt}"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths
