"""Time-stamped attitude samples and the attitude at any recent time (pure).

Samples come from ATTITUDE / ATTITUDE_QUATERNION on the autopilot clock (seconds): the
attitude as a unit quaternion [w, x, y, z] rotating body (FRD) to NED, and the body rates
Omega (rad/s, body frame). `attitude_at(history, t)` gives (R(t), Omega(t)) at a camera
exposure time: slerp between the two samples around t, Omega linear between them, or a short
first-order extrapolation with the newest body rate just past the newest sample.

Pure: `add_sample` returns a new history and whether it took the sample; nothing here reads
a clock.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from companion.core.law import skew
from companion.core.quaternion import quat_to_matrix, slerp

MAX_EXTRAPOLATION_S = 0.05  # past the newest sample, at most this far ahead
REBOOT_JUMP_S = 1.0  # a sample this far before the newest means the autopilot rebooted
QUATERNION_NORM_TOLERANCE = 0.01  # a sample further from unit length is refused
DEFAULT_CAPACITY = 400  # samples kept: 4 s of a 100 Hz stream


@dataclass(frozen=True)
class AttitudeHistory:
    """The newest `capacity` samples, in increasing time order."""

    t_s: tuple[float, ...] = ()
    q_wxyz: tuple[np.ndarray, ...] = ()  # unit quaternions, body -> NED
    omega_body: tuple[np.ndarray, ...] = ()  # rad/s
    capacity: int = DEFAULT_CAPACITY

    @property
    def latest_time(self) -> float | None:
        return self.t_s[-1] if self.t_s else None

    def cleared(self) -> AttitudeHistory:
        return AttitudeHistory(capacity=self.capacity)


def add_sample(history: AttitudeHistory, t_s: float, q_wxyz, omega_body
               ) -> tuple[AttitudeHistory, bool]:
    """The history with the sample added, and True; or unchanged and False for a sample
    that is not finite, not a unit quaternion, or not newer than the newest (a sample more
    than REBOOT_JUMP_S older restarts the history: the autopilot rebooted)."""
    q = np.asarray(q_wxyz, float).reshape(4)
    w = np.asarray(omega_body, float).reshape(3)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(t_s) and np.all(np.isfinite(q)) and np.all(np.isfinite(w))):
        return history, False
    if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
        return history, False
    if history.t_s and t_s <= history.t_s[-1]:
        if t_s < history.t_s[-1] - REBOOT_JUMP_S:
            history = history.cleared()
        else:
            return history, False
    drop = 1 if len(history.t_s) >= history.capacity else 0
    return AttitudeHistory(
        t_s=history.t_s[drop:] + (t_s,),
        q_wxyz=history.q_wxyz[drop:] + (q / n,),
        omega_body=history.omega_body[drop:] + (w,),
        capacity=history.capacity,
    ), True


def latest_attitude(history: AttitudeHistory) -> tuple[np.ndarray, np.ndarray] | None:
    """(R body->NED, Omega body) of the newest sample, or None when there is none."""
    if not history.t_s:
        return None
    return quat_to_matrix(history.q_wxyz[-1]), history.omega_body[-1]


def attitude_at(history: AttitudeHistory, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(R body->NED, Omega body) at t, or None when t is outside what the history covers."""
    ts = history.t_s
    if not ts or t_s < ts[0]:
        return None
    if t_s >= ts[-1]:
        ahead = t_s - ts[-1]
        if ahead > MAX_EXTRAPOLATION_S:
            return None
        # Short extrapolation with the body rates (first order): R exp(Omega dt)
        R = quat_to_matrix(history.q_wxyz[-1])
        om = history.omega_body[-1]
        angle = float(np.linalg.norm(om)) * ahead
        if angle > 1e-12:
            axis = om / np.linalg.norm(om)
            K = skew(axis)
            R = R @ (np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)
        return R, om
    i = bisect.bisect_right(ts, t_s)
    t0, t1 = ts[i - 1], ts[i]
    s = (t_s - t0) / (t1 - t0)
    q = slerp(history.q_wxyz[i - 1], history.q_wxyz[i], s)
    w = (1 - s) * history.omega_body[i - 1] + s * history.omega_body[i]
    return quat_to_matrix(q), w
