"""The simulator's true state of a real SITL, in the pattern frame (pure).

ArduPilot SITL reports its physics in SIM_STATE (ardupilotmega.xml; no time stamp: each
sample takes the newest `time_boot_ms` the same link carried before it, ATTITUDE at the same
rate, so it is late by at most one of its periods); PX4 SIH publishes its ground truth, which
PX4's mavlink module streams as HIL_STATE_QUATERNION (`time_usec` on PX4's boot clock, the
clock of its `time_boot_ms`). Both give the position as latitude and longitude in 1e-7 degree
steps (1.1 cm): rendered as is, the camera would jump by pixels. `TruePoseTracker` therefore
integrates the true velocity and pulls the sum toward the reported position with a time
constant of `blend_s`, which keeps the position within the reporting step of the truth and
smooth between steps.

The pattern frame (docs/CONVENTIONS.md): NED, floor at z = 0. The vehicle's first sample at
rest on the floor (before it is armed) lies at `spawn_ned_m` (x, y; z = 0), the scenario's
spawn point, as the stand-in spawns its vehicle (`[scenario] spawn_ned_m`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# WGS-84 (the autopilots' own constants)
_A = 6378137.0
_E2 = 6.69437999014e-3
DEG_E7 = 1e-7
MAX_BLEND_STEP_S = 0.5  # a gap longer than this restarts the tracker at the reported position


@dataclass(frozen=True)
class Geodetic:
    lat_deg: float
    lon_deg: float
    alt_m: float  # above mean sea level, m


@dataclass(frozen=True)
class TrueSample:
    """One report of the simulator's state, as it came (geodetic position)."""

    t_s: float  # the autopilot's boot clock
    where: Geodetic
    quat_wxyz: np.ndarray  # body FRD -> NED
    velocity_ned: np.ndarray  # m/s
    rates_frd: np.ndarray  # rad/s


@dataclass(frozen=True)
class TrueState:
    """The true state in the pattern frame."""

    t_s: float
    position_ned: np.ndarray
    quat_wxyz: np.ndarray
    velocity_ned: np.ndarray
    rates_frd: np.ndarray


def local_ned(origin: Geodetic, where: Geodetic) -> np.ndarray:
    """NED offset (m) of `where` from `origin`: the local tangent plane, with the ellipsoid's
    radii of curvature at the origin (below 1 mm of error within 100 m)."""
    lat0 = math.radians(origin.lat_deg)
    s = math.sin(lat0)
    w = math.sqrt(1.0 - _E2 * s * s)
    meridian = _A * (1.0 - _E2) / w**3 + origin.alt_m
    normal = _A / w + origin.alt_m
    dlat = math.radians(where.lat_deg - origin.lat_deg)
    dlon = math.radians(where.lon_deg - origin.lon_deg)
    return np.array([dlat * meridian, dlon * normal * math.cos(lat0),
                     origin.alt_m - where.alt_m])


def _unit(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def from_sim_state(msg, t_s: float) -> TrueSample:
    """ArduPilot's SIM_STATE (its integer latitude and longitude; `t_s`: the link's newest
    boot time)."""
    return TrueSample(t_s, Geodetic(msg.lat_int * DEG_E7, msg.lon_int * DEG_E7, msg.alt),
                      _unit((msg.q1, msg.q2, msg.q3, msg.q4)),
                      np.array([msg.vn, msg.ve, msg.vd], dtype=float),
                      np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float))


def from_hil_state_quaternion(msg) -> TrueSample:
    """PX4's HIL_STATE_QUATERNION (ground truth; alt in mm, velocity in cm/s)."""
    return TrueSample(msg.time_usec * 1e-6,
                      Geodetic(msg.lat * DEG_E7, msg.lon * DEG_E7, msg.alt * 1e-3),
                      _unit(msg.attitude_quaternion),
                      np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01,
                      np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float))


class TruePoseTracker:
    """True samples -> `TrueState` in the pattern frame.

    The origin is taken from the first sample (the vehicle at rest on the floor, where the
    scenario spawns it); every later position is relative to it, plus `spawn_ned_m`.
    """

    def __init__(self, spawn_ned_m: tuple[float, float] = (0.0, 0.0),
                 blend_s: float = 0.3) -> None:
        if not blend_s > 0:
            raise ValueError("blend_s must be > 0")
        self.spawn = np.array([float(spawn_ned_m[0]), float(spawn_ned_m[1]), 0.0])
        self.blend_s = float(blend_s)
        self.origin: Geodetic | None = None
        self._last: TrueState | None = None

    def reset(self) -> None:
        """Forget the origin and the filter (the simulator restarted)."""
        self.origin = None
        self._last = None

    def reported_position(self, sample: TrueSample) -> np.ndarray:
        """The sample's position in the pattern frame as reported (in its 1e-7 degree steps)."""
        if self.origin is None:
            self.origin = sample.where
        return local_ned(self.origin, sample.where) + self.spawn

    def update(self, sample: TrueSample) -> TrueState | None:
        """The state at the sample's time; None when it is not newer than the last one."""
        reported = self.reported_position(sample)
        last = self._last
        if last is not None and sample.t_s <= last.t_s:
            return None
        if last is None or sample.t_s - last.t_s > MAX_BLEND_STEP_S:
            position = reported
        else:
            dt = sample.t_s - last.t_s
            predicted = last.position_ned + 0.5 * (last.velocity_ned + sample.velocity_ned) * dt
            gain = 1.0 - math.exp(-dt / self.blend_s)
            position = predicted + gain * (reported - predicted)
        self._last = TrueState(sample.t_s, position, sample.quat_wxyz, sample.velocity_ned,
                               sample.rates_frd)
        return self._last
