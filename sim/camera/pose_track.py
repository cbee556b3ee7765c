"""The vehicle's true pose over a camera exposure: physics samples, interpolated at any time.

A frame integrates the scene between the poses at its exposure's start and end (and, with a
rolling shutter, each row at its own time), so the camera keeps the last few physics samples
(time, position NED, attitude [w, x, y, z] body -> NED) and interpolates between them:
position linearly, attitude by normalised linear interpolation of the quaternions, which over
one 2.5 ms physics step differs from slerp by far less than a microradian. Times before the
first or after the last sample take that sample (the vehicle's pose is not extrapolated).
"""

from __future__ import annotations

from collections import deque

import numpy as np


def quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (m, 3, 3) body -> NED of unit quaternions (m, 4) [w, x, y, z]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - w * z)
    out[:, 0, 2] = 2 * (x * z + w * y)
    out[:, 1, 0] = 2 * (x * y + w * z)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - w * x)
    out[:, 2, 0] = 2 * (x * z - w * y)
    out[:, 2, 1] = 2 * (y * z + w * x)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _flat(values):
    """An array's numbers in order (any shape); other sequences (tuples of floats from the
    physics) as they are."""
    return values.ravel() if isinstance(values, np.ndarray) else values


class PoseTrack:
    """The last `capacity` pose samples, in time order, interpolated by `at`.

    Samples are kept as plain floats (one is added every physics step, most are never
    read) and stacked into arrays once per batch of queries."""

    def __init__(self, capacity: int = 64) -> None:
        self._samples: deque[tuple[float, ...]] = deque(maxlen=capacity)
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._samples)

    def add(self, t_s: float, position_ned, quat_wxyz) -> None:
        """Append a sample; a time not after the last one replaces it (a repeated step)."""
        x, y, z = map(float, _flat(position_ned))
        w, qx, qy, qz = map(float, _flat(quat_wxyz))
        samples = self._samples
        t_s = float(t_s)
        if samples and t_s <= samples[-1][0]:
            samples.pop()
        if samples:
            last = samples[-1]
            if w * last[4] + qx * last[5] + qy * last[6] + qz * last[7] < 0.0:
                # the same attitude, on the side of the last sample (for interpolation)
                w, qx, qy, qz = -w, -qx, -qy, -qz
        samples.append((t_s, x, y, z, w, qx, qy, qz))
        self._arrays = None

    def clear(self) -> None:
        self._samples.clear()
        self._arrays = None

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._arrays is None:
            table = np.array(self._samples, dtype=np.float64)
            self._arrays = (table[:, 0].copy(), table[:, 1:4].copy(), table[:, 4:8].copy())
        return self._arrays

    def at(self, times_s) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m, 3) NED and attitudes (m, 3, 3) body -> NED at the times (m,)."""
        if not self._samples:
            raise ValueError("no pose sample to interpolate")
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        ts, pos, quat = self._stacked()
        if len(ts) == 1:
            idx = np.zeros(len(t), dtype=np.intp)
            frac = np.zeros(len(t))
            hi = idx
        else:
            hi = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)
            idx = hi - 1
            frac = np.clip((t - ts[idx]) / (ts[hi] - ts[idx]), 0.0, 1.0)
        f = frac[:, None]
        p = pos[idx] + (pos[hi] - pos[idx]) * f
        q = quat[idx] + (quat[hi] - quat[idx]) * f
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return p, quats_to_matrices(q)
