"""Offboard setpoints: what SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED carry once
checked, and the stream bookkeeping PX4's offboard availability rests on (pure).

SET_ATTITUDE_TARGET: type_mask honoured, bit 32 read from the thrust_body extension.
SET_POSITION_TARGET_LOCAL_NED: position or velocity in MAV_FRAME_LOCAL_NED, for MAVSDK-style
scripts.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from sim.autopilot.mavconst import ATTITUDE_IGNORE, THRUST_BODY_SET


@dataclass
class Setpoint:
    """The latest accepted SET_ATTITUDE_TARGET."""

    t_s: float
    type_mask: int
    q: np.ndarray
    rates: np.ndarray
    thrust: float


@dataclass
class LocalSetpoint:
    """The latest accepted SET_POSITION_TARGET_LOCAL_NED (position or velocity, NED)."""

    t_s: float
    kind: str  # "position" or "velocity"
    vector: np.ndarray
    yaw: float | None  # None: keep the current heading


@dataclass
class OffboardInput:
    """The setpoint being flown (the newest kind wins) and the age of its stream."""

    setpoint: Setpoint | None = None
    local_setpoint: LocalSetpoint | None = None
    stream_start_s: float | None = None
    last_sp_s: float = -math.inf

    def proof_of_life(self, t_s: float) -> None:
        """A gap over 0.5 s (< 2 Hz) restarts the stream age."""
        if self.stream_start_s is None or t_s - self.last_sp_s > 0.5:
            self.stream_start_s = t_s
        self.last_sp_s = t_s

    def fresh(self, t_s: float, loss_timeout_s: float, min_stream_s: float) -> bool:
        """PX4 offboard availability: proof of life for > 1 s at >= 2 Hz, not stale."""
        if self.stream_start_s is None:
            return False
        age = t_s - self.last_sp_s
        return age <= min(0.5, loss_timeout_s) and (
            t_s - self.stream_start_s >= min_stream_s)


@dataclass(frozen=True)
class AttitudeTarget:
    """A SET_ATTITUDE_TARGET's fields once checked (thrust not yet clamped or kept)."""

    type_mask: int
    q: np.ndarray
    rates: np.ndarray
    thrust: float


def check_attitude_target(msg, px4: bool) -> AttitudeTarget | None:
    """The target's numbers, or None if they are unusable (non-finite, not a unit
    quaternion, absurd rates, unreadable thrust_body)."""
    q = np.array(msg.q, dtype=float)
    rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
    thrust = float(msg.thrust)
    mask = int(msg.type_mask)
    norm = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(rates)) and math.isfinite(thrust)):
        return None
    if not mask & ATTITUDE_IGNORE:
        if px4 and not 0.9 < norm < 1.1:
            return None
        if not px4 and abs(norm - 1.0) > 1e-3:
            return None
        q = q / norm
    elif not norm > 0.5:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    if np.any(np.abs(rates) > 20.0):
        return None
    if px4 and mask & THRUST_BODY_SET:
        thrust_z = thrust_body_z(msg)
        if thrust_z is None:
            return None
        thrust = thrust_z
    return AttitudeTarget(mask, q, rates, thrust)


def thrust_body_z(msg) -> float | None:
    """Collective thrust from the `thrust_body` extension (bit 32, PX4 multicopter: the
    thrust vector's -z). pymavlink 2.4.50's SET_ATTITUDE_TARGET lacks the extension
    (docs/WIRE.md §6.6), so its three floats are read from the received payload bytes
    39..51 (absent or truncated bytes are zero, as MAVLink 2 receivers must assume)."""
    buf = bytes(msg.get_msgbuf() or b"")
    if len(buf) < 10 or buf[0] != 0xFD:
        return 0.0  # MAVLink 1 frame: no extensions, thrust_body is all zero
    payload = buf[10:10 + buf[1]]  # v2: 10-byte header, then `len` payload bytes
    ext = (payload[39:51] + bytes(12))[:12]
    _, _, z = struct.unpack("<3f", ext)
    return -z if math.isfinite(z) else None


def check_local_target(msg) -> tuple[str, np.ndarray, float | None] | None:
    """(kind, vector, yaw) of a MAV_FRAME_LOCAL_NED target, or None if unusable: position
    if its bits are clear, else velocity if its bits are clear; yaw unless bit 1024."""
    mask = int(msg.type_mask)
    pos = np.array([msg.x, msg.y, msg.z], dtype=float)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if not mask & 0b111 and np.all(np.isfinite(pos)) and np.all(np.abs(pos) < 1e4):
        kind, vector = "position", pos
    elif not mask & 0b111000 and np.all(np.isfinite(vel)) and np.all(np.abs(vel) < 50):
        kind, vector = "velocity", vel
    else:
        return None
    yaw = float(msg.yaw) if not mask & 1024 and math.isfinite(msg.yaw) else None
    return kind, vector, yaw
