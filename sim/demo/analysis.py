"""Scores of a finished closed-loop flight, from the stand-in's truth and the companion's log.

Pure apart from reading the two files. Scores follow docs/SCORING.md through
sim/scoring.py: t = 0 at the companion's engagement; the scored window ends when the flight
plan asked the vehicle to land (or at the end of the log).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.scoring import DEFAULT_ENVELOPE, Envelope, path_scores, score, tilt_deg

GOAL_NED_M = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class Truth:
    t: np.ndarray  # s, autopilot clock
    position: np.ndarray  # (N, 3) NED, m
    quat: np.ndarray  # (N, 4) body -> NED, w x y z
    mode: list[str]
    armed: np.ndarray  # bool
    on_ground: np.ndarray  # bool
    failsafe: np.ndarray  # bool
    velocity: np.ndarray | None = None  # (N, 3) NED, m/s (None: not logged)

    @property
    def depth(self) -> np.ndarray:
        return -self.position[:, 2]

    @property
    def tilt_deg(self) -> np.ndarray:
        return tilt_deg(self.quat)

    def window(self, t0: float, t1: float) -> np.ndarray:
        return (self.t >= t0) & (self.t <= t1)


def read_truth(path: str | Path) -> Truth:
    """The stand-in's truth.csv (sim/truth_log.py columns)."""
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("armed") not in (None, "")]
    if not rows:
        raise ValueError(f"{path}: no ground-truth rows")

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) for r in rows])

    return Truth(
        t=col("t_s"),
        position=np.column_stack([col("x_m"), col("y_m"), col("z_m")]),
        quat=np.column_stack([col("qw"), col("qx"), col("qy"), col("qz")]),
        mode=[r["mode"] for r in rows],
        armed=col("armed") > 0.5, on_ground=col("on_ground") > 0.5,
        failsafe=col("failsafe") > 0.5,
        velocity=np.column_stack([col("vx_m_s"), col("vy_m_s"), col("vz_m_s")]),
    )


@dataclass(frozen=True)
class CompanionLog:
    records: list[dict]
    t_engaged: float | None  # first engagement, autopilot clock
    t_disengaged: float | None  # first transition out of "engaged"
    engagements: int
    failsafes: list[str]  # the companion's failsafe reasons
    frames: np.ndarray  # (N, 3): t, dhat, rhohat of the engaged frames
    # (t, reason) of each failsafe, so a score can keep only those inside its window
    failsafe_events: tuple[tuple[float, str], ...] = ()

    def transitions(self) -> list[dict]:
        return [r for r in self.records if r.get("kind") == "event" and "to" in r]


def read_companion_log(path: str | Path) -> CompanionLog:
    from companion.service.flight_log import read_flight_log

    records = list(read_flight_log(path))
    t_eng = t_dis = None
    engagements = 0
    failsafes: list[str] = []
    events: list[tuple[float, str]] = []
    for r in records:
        if r.get("kind") != "event" or "to" not in r:
            continue
        if r["to"] == "engaged":
            engagements += 1
            t_eng = float(r["t"]) if t_eng is None else t_eng
        elif r.get("from") == "engaged" and t_dis is None:
            t_dis = float(r["t"])
        if r["to"] == "failsafe":
            text = f"companion at {float(r['t']):.2f} s: {r.get('text', '')}"
            failsafes.append(text)
            events.append((float(r["t"]), text))
    frames = np.array([(r["t"], r["dhat"], r["rhohat"]) for r in records
                       if r.get("kind") == "frame" and r.get("engaged")
                       and r.get("dhat") is not None], float).reshape(-1, 3)
    return CompanionLog(records, t_eng, t_dis, engagements, failsafes, frames, tuple(events))


def autopilot_failsafes(truth: Truth, t0: float, t1: float) -> list[str]:
    """Autopilot failsafes (truth column) that began inside [t0, t1], with the mode after."""
    sel = np.flatnonzero(truth.window(t0, t1))
    out: list[str] = []
    prev = False
    for i in sel:
        if truth.failsafe[i] and not prev:
            out.append(f"autopilot at {truth.t[i]:.2f} s (mode {truth.mode[i]})")
        prev = bool(truth.failsafe[i])
    return out


def summarize(truth: Truth, log: CompanionLog, *, t_end: float | None = None,
              goal: tuple[float, float, float] = GOAL_NED_M,
              envelope: Envelope = DEFAULT_ENVELOPE) -> dict:
    """summary.json: sim/scoring.py's scores (convergence, then the path against `envelope`)
    plus the estimates and the safety figures."""
    if log.t_engaged is None:
        raise ValueError("the companion never engaged: nothing to score")
    t0 = log.t_engaged
    t1 = float(truth.t[-1]) if t_end is None else float(t_end)
    sel = truth.window(t0, t1)
    if sel.sum() < 2:
        raise ValueError(f"no ground truth between engagement ({t0:.2f} s) and {t1:.2f} s")
    t = truth.t[sel] - t0
    pos = truth.position[sel]
    # Only the failsafes inside the scored window: the landing that follows it (the depth
    # estimate leaving its range near the floor) is not the servo's.
    companion = ([text for t, text in log.failsafe_events if t0 <= t <= t1]
                 if log.failsafe_events else log.failsafes)
    failsafes = companion + autopilot_failsafes(truth, t0, t1)
    # ground contact while the companion flew (not the landing at the end)
    contact = bool(truth.on_ground[sel].any())
    s = score(t, pos, np.asarray(goal, float), failsafes=failsafes, ground_contact=contact)
    s.update(path_scores(pos, np.asarray(goal, float), truth.quat[sel],
                         None if truth.velocity is None else truth.velocity[sel], envelope))
    frames = log.frames[(log.frames[:, 0] >= t0) & (log.frames[:, 0] <= t1)]
    ratio0 = ratio1 = dhat1 = rho1 = None
    ratio_range = None
    if len(frames):
        d_true = np.interp(frames[:, 0], truth.t, truth.depth)
        ratios = frames[:, 1] / d_true
        ratio0, ratio1 = float(ratios[0]), float(ratios[-1])
        dhat1, rho1 = float(frames[-1, 1]), float(frames[-1, 2])
        ratio_range = [float(ratios.min()), float(ratios.max())]
    e0 = pos[0] - np.asarray(goal)
    s.update({
        "engaged_at_s": t0,
        "scored_until_s": t1,
        "initial_position_m": pos[0].tolist(),
        "initial_offset_m": float(np.linalg.norm(e0)),
        "final_position_m": pos[-1].tolist(),
        "min_depth_m": float(truth.depth[sel].min()),
        "max_depth_m": float(truth.depth[sel].max()),
        "dhat_final_m": dhat1,
        "rhohat_final": rho1,
        "dhat_over_d_initial": ratio0,
        "dhat_over_d_final": ratio1,
        "dhat_over_d_range": ratio_range,
        "engagements": log.engagements,
    })
    return {k: _finite(v) for k, v in s.items()}


def _finite(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def trajectory_error(truth: Truth, t_ref: np.ndarray, x_ref: np.ndarray, t0: float,
                     horizon_s: float) -> np.ndarray:
    """max |truth - reference| per axis over [t0, t0 + horizon] (reference t from 0 at t0)."""
    sel = truth.window(t0, t0 + horizon_s)
    t = truth.t[sel] - t0
    ref = np.column_stack([np.interp(t, t_ref, x_ref[:, i]) for i in range(3)])
    return np.abs(truth.position[sel] - ref).max(axis=0)
