"""The identification figure: a real SITL's recorded responses against the stand-in's own.

From one recording (`driver.py`): the 10-degree attitude steps (each aligned at its first
SET_ATTITUDE_TARGET, as a fraction of its step) and the thrust curve's points; against the
calibrated stand-in of the same dialect flown offline (`standin_response.py`) and its thrust
curve (`sim.physics.motor_curve` at the stand-in's true hover thrust). matplotlib, Agg.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.dialect import Dialect
from sim.config import SimConfig, calibrated
from sim.identification.analysis import Recording, hover_and_thrust
from sim.identification.fitting import STANDARD_GRAVITY
from sim.identification.standin_response import attitude_step_trace


def _steps(rec: Recording) -> list[tuple[np.ndarray, np.ndarray]]:
    """(t from the command, fraction of the step) of each attitude step away from level."""
    out = []
    for name, t0, t1 in rec.segments():
        if "_step_" not in name:
            continue
        col = 1 if name.startswith("roll") else 2
        sent = rec.window(rec.sp, t0, t1)
        if sent.size == 0:
            continue
        t_cmd, target = float(sent[0, 0]), float(sent[0, col])
        w = rec.window(rec.truth, t_cmd - 0.2, t1)
        before = w[w[:, 0] < t_cmd, col]
        y0 = float(np.mean(before)) if before.size else 0.0
        out.append((w[:, 0] - t_cmd, (w[:, col] - y0) / (target - y0)))
    return out


def draw(recording: Path, cfg: SimConfig, out_png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in recording.read_text().splitlines() if line]
    rec = Recording(records)
    fig, (ax_att, ax_thr) = plt.subplots(1, 2, figsize=(11, 4.5))
    for i, (t, frac) in enumerate(_steps(rec)):
        ax_att.plot(t, frac, color="C0", alpha=0.5, label="real SITL (each step)" if i == 0
                    else None)
    t_s, frac_s = attitude_step_trace(cfg)
    ax_att.plot(t_s, frac_s, "--", color="C3", lw=2, label="stand-in")
    ax_att.set_xlim(-0.2, 1.2)
    ax_att.set_xlabel("time from the SET_ATTITUDE_TARGET step (s)")
    ax_att.set_ylabel("true angle, fraction of the 10-degree step")
    ax_att.grid(True, alpha=0.3)
    ax_att.legend(fontsize=8)

    thrust = hover_and_thrust(rec)
    pts = np.array(thrust["points"])
    ax_thr.plot(pts[:, 0], pts[:, 1], "o", color="C0", label="real SITL (HIGHRES_IMU)")
    grid = np.linspace(0.05, 1.0, 60)
    curve = thrust.get("curve")
    if curve:
        c = np.minimum(grid, curve["max_effective_thrust"])
        ax_thr.plot(grid, STANDARD_GRAVITY * c / curve["hover_thrust"], color="C0", alpha=0.6,
                    label=f"fit: hover {curve['hover_thrust']:.3f}, limit "
                          f"{curve['max_effective_thrust']:.2f}, drag "
                          f"{curve['vertical_drag_per_s']:.2f}/s (at zero climb)")
    cal = calibrated(cfg.model_copy(update={
        "physics": cfg.physics.model_copy(update={"airframe": "sitl"})}))
    hover = cal.vehicle.hover_thrust / cal.physics.max_thrust_scale
    ax_thr.plot(grid, STANDARD_GRAVITY * grid / hover, "--", color="C3",
                label=f"stand-in: true hover {hover:.3f}, linear to 1.0")
    ax_thr.set_xlabel("commanded normalized thrust")
    ax_thr.set_ylabel("specific thrust (m/s^2)")
    ax_thr.grid(True, alpha=0.3)
    ax_thr.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def dialect_config(base: SimConfig, dialect: Dialect) -> SimConfig:
    return base.model_copy(update={"autopilot": base.autopilot.model_copy(
        update={"dialect": dialect})})

