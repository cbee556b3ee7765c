"""Scoring a flight from ground truth, as docs/SCORING.md defines it.

e(t) is the position minus the goal in the pattern frame; t = 0 is the moment the companion
engages (or the start of a simulation).
- Settling time for a band b: the earliest time after which |e| <= b |e(0)| for the rest of
  the run (None if never). "Settling" without a band means 5 %.
- Overshoot of axis i: max over t of max(0, -sign(e_i(0)) e_i(t)) / |e_i(0)|, in percent; the
  overshoot in x-y is the larger of x and y.
- Final error: the mean |e| over the last 2 s of a 10 s hold after settling (or of the run).
- Converged: settled within 60 s, final error <= 5 cm, no failsafe, no ground contact.
"""

from __future__ import annotations

import numpy as np

CONVERGED_SETTLING_S = 60.0
CONVERGED_FINAL_ERROR_M = 0.05


def settling_time(t: np.ndarray, err: np.ndarray, band: float = 0.05) -> float | None:
    """Earliest time after which |err| <= band |err(0)| for the rest of the run."""
    t = np.asarray(t, float)
    err = np.asarray(err, float)
    limit = band * abs(err[0])
    outside = np.flatnonzero(np.abs(err) > limit)
    if len(outside) == 0:
        return float(t[0])
    last = outside[-1]
    return None if last == len(t) - 1 else float(t[last + 1])


def overshoot_percent(err: np.ndarray) -> float:
    """max over t of max(0, -sign(e(0)) e(t)) / |e(0)|, in percent."""
    err = np.asarray(err, float)
    if err[0] == 0:
        return 0.0
    return float(max(0.0, np.max(-np.sign(err[0]) * err)) / abs(err[0]) * 100.0)


def final_error(t: np.ndarray, err_norm: np.ndarray, settled_at: float | None,
                hold_s: float = 10.0, window_s: float = 2.0) -> float:
    """Mean |e| over the last `window_s` of a `hold_s` hold after settling (or of the run)."""
    t = np.asarray(t, float)
    err_norm = np.asarray(err_norm, float)
    end = t[-1] if settled_at is None else min(t[-1], settled_at + hold_s)
    sel = (t >= end - window_s) & (t <= end)
    return float(np.mean(err_norm[sel])) if sel.any() else float(err_norm[-1])


def score(t: np.ndarray, position: np.ndarray, goal: np.ndarray, *, failsafes: list | None = None,
          ground_contact: bool = False) -> dict:
    """The standard scores of a flight (t from engagement, position (N, 3) in the pattern frame)."""
    t = np.asarray(t, float)
    e = np.asarray(position, float) - np.asarray(goal, float)[None, :]
    norm = np.linalg.norm(e, axis=1)
    settled = settling_time(t, norm, 0.05)
    fe = final_error(t, norm, settled)
    failsafes = list(failsafes or [])
    return {
        "settling_time_s": settled,
        "settling_time_2pct_s": settling_time(t, norm, 0.02),
        "overshoot_x_percent": overshoot_percent(e[:, 0]),
        "overshoot_y_percent": overshoot_percent(e[:, 1]),
        "overshoot_xy_percent": max(overshoot_percent(e[:, 0]), overshoot_percent(e[:, 1])),
        "final_position_error_m": fe,
        "failsafes": failsafes,
        "ground_contact": bool(ground_contact),
        "converged": bool(
            settled is not None and settled <= CONVERGED_SETTLING_S and fe <= CONVERGED_FINAL_ERROR_M
            and not failsafes and not ground_contact
        ),
    }
