"""The approach reference: the feature a direct, speed-limited flight to the goal would see.

An extension beyond the paper (docs/SHAPING.md derives it). Left to itself the law drives
the feature error straight to zero in image space, and the spherical centroid's straight
line is not the vehicle's: off the pattern's axis the error reads "too close", and the
vehicle climbs before it descends. Instead of detuning the law, the servo tracks a moving
reference q_r(t): the feature seen from a virtual camera that flies a straight line from
where the vehicle engaged to the goal, on a minimum-jerk time law whose duration keeps the
planned speeds and acceleration a margin inside the pilot's envelope. When the plan ends
the reference is q*_A itself and the law is the paper's, unchanged.

Frames and units: NED inertial (the floor at the targets' z), metres, seconds on the
autopilot clock; q and Q inertial here (the servo rotates them into the body frame);
W = V / h with h the height above the floor (the paper's W, inertial).

What the plan uses: the targets' layout (the same configuration that gives q*), the rays of
the engagement frame and the attitude there. From them, the engagement position follows by
linear least squares (the pattern's size fixes the scale). Both ends are exact: the
reference starts at the measured feature and ends at q*_A, whatever the measurement's
noise or the goal feature's bias (a residual, blended out linearly along the plan).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.errors import CoreError, DegenerateTargets, require_finite
from companion.core.features import E3, GoalFeature, features_at
from companion.core.thrust_model import GRAVITY

# Minimum jerk s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5: its peak speed is 15/8 of the mean
# and its peak acceleration 10 / sqrt(3) times D / T^2.
MIN_JERK_PEAK_SPEED = 15.0 / 8.0
MIN_JERK_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class FieldBorder:
    """Where the image ends, seen from the camera: for rays at azimuths `azimuths_rad` about
    the optical axis (from the camera's x axis towards its y axis, sorted, over a full turn),
    the angle from the axis to the image's border, inset by the tracker's margin. An image
    is wider than its inscribed cone: 73 degrees along the long side of the default 640x480
    fisheye against 55 along the short one."""

    axis_body: tuple[float, float, float]
    x_body: tuple[float, float, float]  # the camera's x axis in the body frame (azimuth 0)
    azimuths_rad: tuple[float, ...]
    angles_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        az, ang = np.asarray(self.azimuths_rad, float), np.asarray(self.angles_rad, float)
        if (az.ndim != 1 or az.shape != ang.shape or len(az) < 4 or not np.all(np.isfinite(az))
                or not np.all(np.diff(az) > 0) or az[-1] - az[0] >= 2.0 * math.pi
                or not np.all((ang > 0) & (ang < math.pi))):
            raise CoreError("field border needs >= 4 sorted azimuths within one turn and "
                            "angles in (0, pi)")

    def room_rad(self, rays_body: np.ndarray) -> float:
        """The smallest angle between a ray and the border in its own azimuth."""
        axis, x = np.asarray(self.axis_body, float), np.asarray(self.x_body, float)
        y = np.cross(axis, x)
        rays = np.asarray(rays_body, float)
        theta = np.arccos(np.clip(rays @ axis, -1.0, 1.0))
        azimuth = np.arctan2(rays @ y, rays @ x)
        border = np.interp(azimuth, np.asarray(self.azimuths_rad, float),
                           np.asarray(self.angles_rad, float), period=2.0 * math.pi)
        return float(np.min(border - theta))


@dataclass(frozen=True)
class ApproachLimits:
    """The envelope a plan is timed for (SI units). The plan's own peaks are `margin` of
    these, leaving the rest for the tracking error and disturbances."""

    max_speed_horizontal_m_s: float = 2.0
    max_speed_vertical_m_s: float = 1.5
    max_acceleration_m_s2: float = 1.5
    margin: float = 0.6
    min_duration_s: float = 1.0
    # Visibility: accelerating towards the pattern tilts the camera away from it. With the
    # half-angle of the cone inscribed in the image (about the camera's axis, body frame),
    # the plan's peak acceleration tilts the vehicle by at most `field_fraction` of the
    # angle between the engagement frame's outermost ray and that cone (docs/SHAPING.md 2).
    field_half_angle_rad: float | None = None
    camera_axis_body: tuple[float, float, float] = (0.0, 0.0, 1.0)
    field_fraction: float = 0.6
    # The image's border per azimuth: with it the room is each ray's own to the border in
    # its direction, not to the inscribed cone (which it replaces).
    field_border: FieldBorder | None = None

    def __post_init__(self) -> None:
        for name in ("max_speed_horizontal_m_s", "max_speed_vertical_m_s",
                     "max_acceleration_m_s2", "min_duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CoreError(f"approach limit {name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.margin) and 0 < self.margin <= 1):
            raise CoreError(f"approach margin must be in (0, 1], got {self.margin!r}")
        if self.field_half_angle_rad is not None and not (
                math.isfinite(self.field_half_angle_rad) and 0 < self.field_half_angle_rad < math.pi):
            raise CoreError("approach field half-angle must be in (0, pi) rad, got "
                            f"{self.field_half_angle_rad!r}")
        if not (math.isfinite(self.field_fraction) and 0 < self.field_fraction <= 1):
            raise CoreError(f"approach field fraction must be in (0, 1], got {self.field_fraction!r}")


@dataclass(frozen=True)
class ApproachPlan:
    """A straight line from `start_ned` to `goal_ned`, flown on a minimum-jerk time law."""

    t0_s: float
    duration_s: float
    start_ned: np.ndarray  # (3,) the engagement position the frame's rays imply
    goal_ned: np.ndarray  # (3,)
    points_ned: np.ndarray  # (n, 3) the targets
    start_residual_A: np.ndarray  # measured q at engagement minus the model's
    goal_residual_A: np.ndarray  # q*_A minus the model's q at the goal
    floor_z: float

    @property
    def start_height_m(self) -> float:
        return self.floor_z - float(self.start_ned[2])

    def peak_speeds(self) -> tuple[float, float]:
        """(horizontal, vertical) peak speeds of the plan itself, m/s."""
        d = self.goal_ned - self.start_ned
        scale = MIN_JERK_PEAK_SPEED / self.duration_s
        return float(np.hypot(d[0], d[1]) * scale), float(abs(d[2]) * scale)


@dataclass(frozen=True)
class FeatureReference:
    """The reference at one time: inertial frame, per second."""

    q_A: np.ndarray  # q_r
    q_rate_A: np.ndarray  # dq_r/dt
    W_A: np.ndarray  # the planned image flow V / h
    W_rate_A: np.ndarray  # its time derivative
    progress: float  # s in [0, 1]; 1: the plan is over, q_r = q*_A

    @property
    def finished(self) -> bool:
        return self.progress >= 1.0


def min_jerk(tau: float) -> tuple[float, float, float]:
    """s, ds/dtau, d2s/dtau2 of the minimum-jerk profile at tau (clipped to [0, 1])."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    s = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return s, ds, dds


def feature_at(points_ned: np.ndarray, position_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q, Q) seen from a position, inertial frame (the ideal spherical camera, eqs. 9, 11)."""
    f = features_at(points_ned, position_ned, np.eye(3))
    return f.q, f.Q


def position_from_rays(points_ned: np.ndarray, rays_A: np.ndarray) -> np.ndarray:
    """The camera position whose rays to the (horizontal) pattern are `rays_A` (inertial unit
    rays, one per target, same order), by linear least squares.

    Each target satisfies P_i = X + h p_i / <p_i, e3> with h the height above the floor; its
    horizontal components are linear in (X_x, X_y, h).
    """
    points = np.asarray(points_ned, float)
    rays = np.asarray(rays_A, float)
    require_finite("rays for the approach plan", rays)
    if rays.shape != points.shape:
        raise CoreError(f"need one ray per target: {rays.shape} rays for {points.shape} targets")
    down = rays @ E3
    if down.min() <= 0.0:
        raise DegenerateTargets("a ray to a target points at or above the horizon")
    Y = rays[:, :2] / down[:, None]
    n = len(points)
    A = np.zeros((2 * n, 3))
    A[0::2, 0] = 1.0
    A[1::2, 1] = 1.0
    A[0::2, 2] = Y[:, 0]
    A[1::2, 2] = Y[:, 1]
    b = points[:, :2].reshape(-1)
    (x, y, h), *_ = np.linalg.lstsq(A, b, rcond=None)
    if not (math.isfinite(h) and h > 0.0):
        raise DegenerateTargets(f"the rays put the camera {h:.3g} m above the floor")
    return np.array([x, y, float(points[:, 2].mean()) - h])


# The smallest tilt the visibility bound allows (a pattern at the very edge of the image
# still gets a plan, slow: 1 degree is 0.17 m/s^2)
MIN_VISIBLE_TILT_RAD = math.radians(1.0)


def visible_acceleration(rays_A: np.ndarray, R: np.ndarray, limits: ApproachLimits
                         ) -> float | None:
    """The largest horizontal acceleration whose tilt keeps the engagement frame's rays
    inside the image by the limits' field fraction of their room: to the border in each
    ray's direction (`field_border`), else to the inscribed cone (None: no field given)."""
    R = np.asarray(R, float)
    if limits.field_border is not None:
        room = limits.field_border.room_rad(np.asarray(rays_A, float) @ R)  # rays in the body
    elif limits.field_half_angle_rad is not None:
        axis_A = R @ np.asarray(limits.camera_axis_body, float)
        cos_off = np.clip(np.asarray(rays_A, float) @ axis_A, -1.0, 1.0)
        room = limits.field_half_angle_rad - float(np.arccos(cos_off.min()))
    else:
        return None
    tilt = max(limits.field_fraction * room, MIN_VISIBLE_TILT_RAD)
    return GRAVITY * math.tan(tilt)


def plan_approach(points_ned: np.ndarray, rays_A: np.ndarray, goal: GoalFeature, t0_s: float,
                  limits: ApproachLimits, R: np.ndarray | None = None) -> ApproachPlan:
    """The plan from the engagement frame (its inertial rays and attitude R, at its exposure
    time t0_s; R only matters with a field half-angle, None: level)."""
    points = np.asarray(points_ned, float)
    if np.ptp(points[:, 2]) > 1e-9:
        raise CoreError("the approach plan needs the targets on one horizontal floor")
    rays = np.asarray(rays_A, float)
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    start = position_from_rays(points, rays)
    goal_ned = np.asarray(goal.position_ned, float)
    delta = goal_ned - start
    horizontal, vertical, length = math.hypot(delta[0], delta[1]), abs(delta[2]), float(
        np.linalg.norm(delta))
    m = limits.margin
    duration = max(
        limits.min_duration_s,
        MIN_JERK_PEAK_SPEED * horizontal / (m * limits.max_speed_horizontal_m_s),
        MIN_JERK_PEAK_SPEED * vertical / (m * limits.max_speed_vertical_m_s),
        math.sqrt(MIN_JERK_PEAK_ACCELERATION * length / (m * limits.max_acceleration_m_s2)),
    )
    visible = visible_acceleration(rays, np.eye(3) if R is None else R, limits)
    if visible is not None:  # only the horizontal acceleration tilts the vehicle
        duration = max(duration, math.sqrt(MIN_JERK_PEAK_ACCELERATION * horizontal / visible))
    q_start, _ = feature_at(points, start)
    q_goal, _ = feature_at(points, goal_ned)
    return ApproachPlan(
        t0_s=float(t0_s), duration_s=duration, start_ned=start, goal_ned=goal_ned,
        points_ned=points, start_residual_A=rays.sum(axis=0) - q_start,
        goal_residual_A=np.asarray(goal.q_star_A, float) - q_goal,
        floor_z=float(points[:, 2].mean()),
    )


def reference_at(plan: ApproachPlan, t_s: float) -> FeatureReference:
    """q_r, its rate, the planned W and its rate at time t_s (exact derivatives)."""
    T = plan.duration_s
    s, ds, dds = min_jerk((t_s - plan.t0_s) / T)
    s_dot, s_ddot = ds / T, dds / (T * T)
    line = plan.goal_ned - plan.start_ned
    X = plan.start_ned + s * line
    V = s_dot * line
    A = s_ddot * line
    h = plan.floor_z - X[2]
    W = V / h
    # d/dt (V / h) with dh/dt = -V_z
    W_rate = A / h + V * (V[2] / (h * h))
    q_model, Q_model = feature_at(plan.points_ned, X)
    residual = (1.0 - s) * plan.start_residual_A + s * plan.goal_residual_A
    # dq/dt = -Q W for fixed targets (the paper's eq. 10 in the inertial frame)
    q_rate = -Q_model @ W + s_dot * (plan.goal_residual_A - plan.start_residual_A)
    return FeatureReference(q_A=q_model + residual, q_rate_A=q_rate, W_A=W, W_rate_A=W_rate,
                            progress=s)
