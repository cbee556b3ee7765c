"""Scoring a flight from ground truth, as docs/SCORING.md defines it.

e(t) is the position minus the goal in the pattern frame; t = 0 is the moment the companion
engages (or the start of a simulation).
- Settling time for a band b: the earliest time after which |e| <= b |e(0)| for the rest of
  the run (None if never). "Settling" without a band means 5 %.
- Overshoot of axis i: max over t of max(0, -sign(e_i(0)) e_i(t)) / |e_i(0)|, in percent; the
  overshoot in x-y is along the initial horizontal offset: how far past the goal in that
  direction, over the offset.
- Final error: the mean |e| over the last 2 s of a 10 s hold after settling (or of the run).
- Converged: settled within 60 s, final error <= 5 cm, no failsafe, no ground contact.

The path, over the same window (docs/SCORING.md §9): the height excursion above the
engagement height, the path length and its ratio to the straight line from the engagement
position to the goal, the peak vertical and horizontal speeds and the peak tilt, each held
against a pilot's `Envelope`. The envelope is reported beside `converged`, never inside it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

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


def overshoot_along_start_percent(err_xy: np.ndarray) -> float:
    """How far past the goal the vehicle went along its initial horizontal offset, relative
    to that offset: max over t of max(0, -e(t) . u) / |e(0)|, u = e(0) / |e(0)|, in percent.
    Unlike the per-axis figures it does not grow without bound for a start almost on one
    axis (the sideways wander of such a flight is the path ratio's to judge)."""
    err_xy = np.asarray(err_xy, float)
    start = float(np.linalg.norm(err_xy[0]))
    if start == 0.0:
        return 0.0
    along = err_xy @ (err_xy[0] / start)
    return float(max(0.0, np.max(-along)) / start * 100.0)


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
        "overshoot_xy_percent": overshoot_along_start_percent(e[:, :2]),
        "final_position_error_m": fe,
        "failsafes": failsafes,
        "ground_contact": bool(ground_contact),
        "converged": bool(
            settled is not None and settled <= CONVERGED_SETTLING_S and fe <= CONVERGED_FINAL_ERROR_M
            and not failsafes and not ground_contact
        ),
    }


# ------------------------------------------------------------------------------ the path

# Below this straight-line distance (m) from the engagement position to the goal, the path
# ratio is undefined (None): its denominator is noise.
MIN_STRAIGHT_LINE_M = 0.01


@dataclass(frozen=True)
class Envelope:
    """A pilot's limits on the path (docs/SCORING.md §9); each score must stay at or below its
    limit. The field names are the summary's score keys."""

    height_excursion_m: float = 0.5
    path_ratio: float = 1.3
    peak_vertical_speed_m_s: float = 1.5
    peak_horizontal_speed_m_s: float = 2.0
    max_tilt_deg: float = 20.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"envelope {name} must be a positive finite number, got {value!r}")
        if self.path_ratio < 1.0:
            raise ValueError(f"envelope path_ratio must be >= 1 (a path is never shorter than "
                             f"the straight line), got {self.path_ratio!r}")

    def violations(self, scores: dict) -> list[str]:
        """The score keys above their limit (a score of None, not measured, is not judged)."""
        return [name for name, limit in asdict(self).items()
                if scores.get(name) is not None and scores[name] > limit]


DEFAULT_ENVELOPE = Envelope()


def height_excursion(position: np.ndarray) -> float:
    """max over t of height(t) - height(0), height = -z (NED), never negative (m)."""
    height = -np.asarray(position, float)[:, 2]
    return float(max(0.0, np.max(height - height[0])))


def path_length(position: np.ndarray) -> float:
    """The length of the polyline through the positions (m)."""
    steps = np.diff(np.asarray(position, float), axis=0)
    return float(np.linalg.norm(steps, axis=1).sum())


def path_ratio(position: np.ndarray, goal: np.ndarray) -> float | None:
    """Path length over the straight-line distance from the first position to the goal; None
    when that distance is below MIN_STRAIGHT_LINE_M."""
    position = np.asarray(position, float)
    straight = float(np.linalg.norm(np.asarray(goal, float) - position[0]))
    return None if straight < MIN_STRAIGHT_LINE_M else path_length(position) / straight


def peak_speeds(velocity: np.ndarray) -> tuple[float, float]:
    """(max |v_down|, max |v_north, v_east|) over the samples (m/s), velocity (N, 3) NED."""
    v = np.asarray(velocity, float)
    return float(np.max(np.abs(v[:, 2]))), float(np.max(np.hypot(v[:, 0], v[:, 1])))


def tilt_deg(quat_wxyz: np.ndarray) -> np.ndarray:
    """The angle between the body z axis and the vertical (deg), per quaternion (body to
    NED, w x y z): arccos of R[2, 2] = 1 - 2 (qx^2 + qy^2)."""
    q = np.asarray(quat_wxyz, float)
    qx, qy = q[:, 1], q[:, 2]
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (qx * qx + qy * qy), -1.0, 1.0)))


def path_scores(position: np.ndarray, goal: np.ndarray, quat_wxyz: np.ndarray,
                velocity: np.ndarray | None = None, envelope: Envelope = DEFAULT_ENVELOPE) -> dict:
    """The path's scores over the window (samples from engagement), the envelope and its
    verdict. Without `velocity` the peak speeds are None (and not judged)."""
    position = np.asarray(position, float)
    vertical = horizontal = None
    if velocity is not None:
        vertical, horizontal = peak_speeds(velocity)
    scores = {
        "height_excursion_m": height_excursion(position),
        "path_length_m": path_length(position),
        "straight_line_m": float(np.linalg.norm(np.asarray(goal, float) - position[0])),
        "path_ratio": path_ratio(position, goal),
        "peak_vertical_speed_m_s": vertical,
        "peak_horizontal_speed_m_s": horizontal,
        "max_tilt_deg": float(tilt_deg(quat_wxyz).max()),
    }
    violations = envelope.violations(scores)
    return {**scores, "envelope": asdict(envelope), "envelope_violations": violations,
            "envelope_ok": not violations}
