"""Pose interpolation for `ibvs sim --follow` (pure): position and attitude samples, each on
the followed vehicle's boot clock, to a pose at any exposure time between them.

Linear in position, slerp in attitude; a pose is never extrapolated past the newest samples
(unless allowed) nor interpolated across a stalled stream. The errors name the stream that
cannot give a pose.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np


class FollowError(ValueError):
    """No pose for that time; the message says which stream and why."""


class NoPoseYet(FollowError):
    """A stream has no sample yet."""


class ExtrapolationRefused(FollowError):
    """The time lies outside a stream's samples by more than the allowed bound."""


class StaleStream(FollowError):
    """The samples around the time are too far apart (the stream stalled or dropped out)."""


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions [w, x, y, z] (u = 0 -> q0, 1 -> q1).

    Takes the short way round (q and -q are the same attitude); u outside [0, 1]
    extrapolates along the same great circle. Returns a unit quaternion with w >= 0.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    dot = min(1.0, dot)
    theta = math.acos(dot)
    if theta < 1e-9:
        q = q0 + u * (q1 - q0)
    else:
        s = math.sin(theta)
        q = (math.sin((1.0 - u) * theta) / s) * q0 + (math.sin(u * theta) / s) * q1
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """[w, x, y, z] body -> NED of MAVLink ATTITUDE angles (Z-Y-X intrinsic)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    return -q if q[0] < 0 else q


@dataclass
class _Stream:
    """One time-stamped stream: sample times (s, increasing) and values."""

    name: str
    times: list[float] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    @property
    def last_t(self) -> float | None:
        return self.times[-1] if self.times else None

    def add(self, t_s: float, value: np.ndarray, history_s: float) -> bool:
        if self.times and t_s <= self.times[-1]:
            return False  # duplicate or out of order (UDP reorders): keep the newer one
        self.times.append(t_s)
        self.values.append(value)
        if t_s - self.times[0] > 2 * history_s:  # prune in batches, not per sample
            keep = bisect.bisect_left(self.times, t_s - history_s)
            del self.times[:keep]
            del self.values[:keep]
        return True

    def bracket(self, t_s: float, max_gap_s: float, max_extrapolation_s: float
                ) -> tuple[int, int, float]:
        """Indices (i, j) and weight u with value(t) = lerp(values[i], values[j], u)."""
        n = len(self.times)
        if n == 0:
            raise NoPoseYet(f"no {self.name} received yet")
        first, last = self.times[0], self.times[-1]
        if t_s < first - 1e-9 or t_s > last + max_extrapolation_s + 1e-9:
            raise ExtrapolationRefused(
                f"{self.name} samples cover {first:.3f}..{last:.3f} s; {t_s:.3f} s is outside "
                f"by more than {max_extrapolation_s * 1000:.0f} ms")
        k = bisect.bisect_left(self.times, t_s)
        if k < n and abs(self.times[k] - t_s) <= 1e-9:
            return k, k, 0.0  # exactly at a sample
        if n == 1:
            if abs(t_s - first) <= max_extrapolation_s + 1e-9:
                return 0, 0, 0.0
            raise ExtrapolationRefused(f"one {self.name} sample only, at {first:.3f} s")
        i, j = (k - 1, k) if k < n else (n - 2, n - 1)
        i = max(i, 0)
        gap = self.times[j] - self.times[i]
        if gap > max_gap_s:
            raise StaleStream(
                f"{self.name} has a gap of {gap * 1000:.0f} ms around {t_s:.3f} s "
                f"(more than {max_gap_s * 1000:.0f} ms: the stream stalled)")
        return i, j, (t_s - self.times[i]) / gap


@dataclass(frozen=True)
class Pose:
    t_s: float
    position_ned: np.ndarray
    quat_wxyz: np.ndarray


class PoseInterpolator:
    """Position and attitude samples on one clock (the vehicle's boot time, s) -> poses.

    max_gap_s: two neighbouring samples further apart than this are not interpolated
        between (StaleStream): a stream that stalled gives no pose rather than a guess.
    max_extrapolation_s: how far past a stream's newest sample a pose may still be given
        (extrapolated from the last two samples); 0 = interpolation only.
    history_s: how much of each stream is kept.
    """

    def __init__(self, max_gap_s: float = 0.25, max_extrapolation_s: float = 0.0,
                 history_s: float = 3.0) -> None:
        if not (max_gap_s > 0 and max_extrapolation_s >= 0 and history_s > 0):
            raise ValueError("max_gap_s and history_s must be > 0, max_extrapolation_s >= 0")
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.history_s = float(history_s)
        self.position = _Stream("LOCAL_POSITION_NED")
        self.attitude = _Stream("ATTITUDE")

    def reset(self) -> None:
        """Forget every sample (the vehicle rebooted: its clock started again)."""
        self.position = _Stream(self.position.name)
        self.attitude = _Stream(self.attitude.name)

    def add_position(self, t_s: float, position_ned) -> bool:
        """A LOCAL_POSITION_NED sample (x, y, z in m); False if older than the newest."""
        p = np.asarray(position_ned, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            return False
        return self.position.add(float(t_s), p, self.history_s)

    def add_attitude(self, t_s: float, quat_wxyz) -> bool:
        """An attitude sample [w, x, y, z] body -> NED (normalized here)."""
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not (math.isfinite(t_s) and math.isfinite(n) and n > 1e-6):
            return False
        q = q / n
        return self.attitude.add(float(t_s), -q if q[0] < 0 else q, self.history_s)

    def ready_until(self) -> float | None:
        """The latest time a pose can be given for (None: a stream is still empty)."""
        lp, la = self.position.last_t, self.attitude.last_t
        if lp is None or la is None:
            return None
        return min(lp, la) + self.max_extrapolation_s

    def earliest(self) -> float | None:
        """The earliest time both streams cover (None: a stream is still empty)."""
        if not self.position.times or not self.attitude.times:
            return None
        return max(self.position.times[0], self.attitude.times[0])

    def pose_at(self, t_s: float) -> Pose:
        """The pose at `t_s`: exact at samples, linear/slerp between them.

        Raises NoPoseYet, ExtrapolationRefused or StaleStream (all FollowError) naming the
        stream that cannot give one.
        """
        i, j, u = self.position.bracket(t_s, self.max_gap_s, self.max_extrapolation_s)
        p0, p1 = self.position.values[i], self.position.values[j]
        position = p0 if i == j else p0 + u * (p1 - p0)
        i, j, u = self.attitude.bracket(t_s, self.max_gap_s, self.max_extrapolation_s)
        q0, q1 = self.attitude.values[i], self.attitude.values[j]
        quat = q0 if i == j else slerp(q0, q1, u)
        return Pose(float(t_s), np.array(position, dtype=float), np.array(quat, dtype=float))


def exposure_grid_start(earliest_s: float, period_us: int) -> int:
    """The first exposure (us) on the grid k * period at or after `earliest_s`."""
    t_us = int(math.ceil(earliest_s * 1e6 - 1e-3))
    return -(-t_us // period_us) * period_us
