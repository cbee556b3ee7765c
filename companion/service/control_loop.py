"""The control loop's shell: it keeps the servo's state between I/O events (no I/O, no clock).

Everything it computes is a pure step of the core; this adapter only holds the results:
- `companion.core.attitude_history`: the ATTITUDE(_QUATERNION) stream, R and Omega at any
  recent time (slerp at the exposure time);
- `companion.core.servo.ServoTask`: per frame, the features, W, the law and the held thrust
  vector; per setpoint tick, the adaptation and the rate-limited command (docs/ARCHITECTURE.md);
- `companion.core.hover_estimator`: the hover thrust from HIGHRES_IMU, each sample paired with
  the thrust in effect when it was measured;
- `companion.core.trim_estimator`: the accelerometer bias on the ground and the thrust axis's
  trim in flight;
- `companion.core.input_gain` (inside the servo task): a = dhat/d, then rhohat = 1/a.

Every method takes the autopilot time. Numerical trouble is never a NaN on the wire: it
becomes a `ServoFault` that the state machine turns into a failsafe.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from companion.core import attitude_history as history
from companion.core import disturbance_observer as dob
from companion.core import features as feat
from companion.core import flow_estimator as imu_flow
from companion.core import hover_estimator as hover
from companion.core import input_gain as gain_id
from companion.core import integral_action, law
from companion.core import reference as ref
from companion.core import trim_estimator as trim
from companion.core.actuation import ActuationLimits, AttitudeCommand, yaw_of
from companion.core.faults import ServoFault
from companion.core.hold import HoldParams, LocalPosition
from companion.core.quaternion import quat_from_euler
from companion.core.servo import (
    Engage,
    FrameInput,
    FrameRecord,
    ImuSample,
    ServoState,
    ServoTask,
    SetpointMode,
    SetpointTick,
)
from companion.dialect import Dialect
from companion.service.state_machine import SetpointKind

log = logging.getLogger(__name__)

__all__ = ["AttitudeBuffer", "ControlLoop", "FrameRecord", "LoopSettings", "LoopTelemetry",
           "OverrunWatchdog", "euler_to_quaternion"]


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX Euler angles (ATTITUDE message) to [w, x, y, z] body->NED."""
    return np.array(quat_from_euler(roll, pitch, yaw))


class AttitudeBuffer:
    """The attitude stream's history, kept; interpolation at any recent time."""

    def __init__(self, capacity: int = history.DEFAULT_CAPACITY) -> None:
        self.history = history.AttitudeHistory(capacity=capacity)
        self._latest: tuple[np.ndarray, np.ndarray] | None = None  # the newest, once needed

    def add(self, t_s: float, q_wxyz, omega_body) -> bool:
        """Add a sample; refuse (False) non-finite or non-increasing ones."""
        self.history, added = history.add_sample(self.history, t_s, q_wxyz, omega_body)
        if added:
            self._latest = None
        return added

    def clear(self) -> None:
        self.history = self.history.cleared()
        self._latest = None

    @property
    def latest_time(self) -> float | None:
        return self.history.latest_time

    def latest(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._latest is None:  # every tick asks (yaw); the stream adds at ~100 Hz
            self._latest = history.latest_attitude(self.history)
        return self._latest

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(R body->NED, Omega body) at t, or None when t is outside what the buffer covers."""
        return history.attitude_at(self.history, t_s)


# ----------------------------------------------------------------------------- the loop


@dataclass(frozen=True)
class LoopSettings:
    mass_kg: float
    hover_thrust: float
    limits: ActuationLimits
    gains: law.Gains
    goal: feat.GoalFeature
    dhat0_m: float
    rhohat0: float
    flow: str  # "inertial", "body", "literal"
    flow_lowpass_hz: float
    freeze_adaptation_when_saturated: bool
    rhohat_bounds: tuple[float, float]
    q_min_eigenvalue: float
    yaw_mode: str = "hold"  # "hold" or "fixed"
    yaw_rad: float = 0.0
    hover_estimator: hover.HoverEstimatorParams | None = None
    compensate_angle_boost: bool = False
    accel_bias_calibration: bool = True
    # Trim compensation (an extension beyond the paper): the thrust axis's tilt against the
    # body z axis (motor mounting, CG offset) read from the accelerometer in steady flight.
    trim_compensation: bool = False
    trim_time_constant_s: float = 5.0
    trim_max_m_s2: float = 0.3
    trim_max_flow_per_s: float = 0.05
    # Input-gain identification (an extension beyond the paper, docs/GAINS.md 4a).
    input_gain: gain_id.InputGainParams | None = None
    input_gain_reapply_change: float = 0.15
    # The approach reference (an extension beyond the paper, docs/SHAPING.md); None: off.
    approach: ref.ApproachLimits | None = None
    targets_ned: np.ndarray | None = None
    rhohat_from_plan: bool = False
    integral: integral_action.IntegralParams | None = None  # docs/SHAPING.md 5; None: off
    disturbance: dob.DisturbanceParams | None = None  # docs/SHAPING.md 7; None: off
    # W from the IMU-driven filter instead of differencing (docs/GAINS.md 7).
    flow_estimator: str = "differenced"
    flow_filter: imu_flow.FlowFilterParams = imu_flow.FlowFilterParams()
    flow_filter_predict_to_arrival: bool = False  # the law on the frame as it is on arrival
    hold: HoldParams = HoldParams()  # ready in the air (docs/SAFETY.md 13)

    @classmethod
    def from_config(cls, cfg, hover_thrust: float | None = None) -> LoopSettings:
        """From a `companion.service.config.CompanionConfig`."""
        points = cfg.targets.points_inertial()
        if cfg.goal.position_m is not None:
            goal = _goal_as_measured(cfg, np.array(cfg.goal.position_m))
        else:
            goal = feat.goal_from_q_star(np.array(cfg.goal.q_star), points)
        svc = cfg.service
        he = svc.hover_estimator
        params = None
        if he.enabled:
            params = hover.HoverEstimatorParams(
                accel_noise_m_s2=he.accel_noise_m_s2,
                process_noise_per_s=he.process_noise_per_s,
                initial_std=he.initial_std,
                motor_time_constant_s=cfg.vehicle.motor_time_constant_ms / 1000.0,
                motor_curve_factor=svc.motor_curve_factor,
                min_thrust_for_update=he.min_thrust_for_update,
                max_offset_from_hover=he.max_offset_from_hover,
                max_vertical_speed_m_s=he.max_vertical_speed_m_s,
                settle_s=he.settle_s,
            )
        return cls(
            mass_kg=cfg.vehicle.mass_kg,
            hover_thrust=cfg.vehicle.hover_thrust if hover_thrust is None else hover_thrust,
            limits=ActuationLimits.from_config(cfg.limits, svc.motor_curve_factor),
            gains=law.Gains.from_config(cfg.gains),
            goal=goal,
            dhat0_m=cfg.estimator.dhat0_m,
            rhohat0=cfg.estimator.rhohat0,
            flow=cfg.estimator.flow,
            flow_lowpass_hz=cfg.estimator.flow_lowpass_hz,
            freeze_adaptation_when_saturated=cfg.estimator.freeze_adaptation_when_saturated,
            rhohat_bounds=(cfg.estimator.rhohat_min, cfg.estimator.rhohat_max),
            q_min_eigenvalue=svc.q_min_eigenvalue,
            yaw_mode=svc.yaw_mode,
            yaw_rad=math.radians(svc.yaw_deg),
            hover_estimator=params,
            compensate_angle_boost=svc.ardupilot_compensate_angle_boost,
            accel_bias_calibration=he.accel_bias_calibration,
            # the disturbance observer's estimate includes the trim: never both
            trim_compensation=svc.trim_compensation and not cfg.disturbance_observer.enabled,
            trim_time_constant_s=svc.trim_time_constant_s,
            trim_max_m_s2=svc.trim_max_m_s2,
            input_gain=gain_id.InputGainParams(
                window_s=cfg.estimator.input_gain_window_s,
                min_excitation=cfg.estimator.input_gain_min_excitation,
            ) if cfg.estimator.input_gain_from_imu else None,
            input_gain_reapply_change=cfg.estimator.input_gain_reapply_change,
            approach=_approach_limits(cfg.approach, cfg.camera),
            targets_ned=points,
            rhohat_from_plan=cfg.approach.enabled and cfg.approach.rhohat_from_plan,
            integral=integral_action.IntegralParams(cfg.integral.gain, cfg.integral.limit)
            if cfg.integral.enabled else None,
            disturbance=dob.DisturbanceParams(cfg.disturbance_observer.time_constant_s,
                                              cfg.disturbance_observer.max_m_s2,
                                              cfg.disturbance_observer.vertical,
                                              cfg.disturbance_observer.lead_s)
            if cfg.disturbance_observer.enabled else None,
            flow_estimator=cfg.estimator.flow_estimator,
            flow_filter=imu_flow.FlowFilterParams(
                ray_noise_rad=cfg.estimator.flow_filter_ray_noise_rad,
                accel_noise_m_s2=cfg.estimator.flow_filter_accel_noise_m_s2),
            flow_filter_predict_to_arrival=cfg.estimator.flow_filter_predict_to_arrival,
            hold=HoldParams(**svc.hold.model_dump()),
        )


def _approach_limits(cfg, camera_cfg) -> ref.ApproachLimits | None:
    """The approach reference's limits from `[approach]` (None when it is off), with the
    camera's inscribed field for the visibility bound (none for the spherical camera)."""
    if not cfg.enabled:
        return None
    half_angle, axis = _inscribed_field(camera_cfg)
    border = _field_border(camera_cfg)
    return ref.ApproachLimits(
        max_speed_horizontal_m_s=cfg.max_speed_horizontal_m_s,
        max_speed_vertical_m_s=cfg.max_speed_vertical_m_s,
        max_acceleration_m_s2=cfg.max_acceleration_m_s2, margin=cfg.margin,
        min_duration_s=cfg.min_duration_s, field_half_angle_rad=half_angle, field_border=border,
        camera_axis_body=axis, field_fraction=cfg.field_fraction,
    )


def _inscribed_field(camera_cfg) -> tuple[float | None, tuple[float, float, float]]:
    """The half-angle of the largest cone about the optical axis inside the image (the angle
    to the nearest edge's midpoint) and that axis in the body frame."""
    from companion.core.camera_model import CameraModel

    if camera_cfg.model == "sphere":
        return None, (0.0, 0.0, 1.0)
    camera = CameraModel.from_config(camera_cfg)
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    edges = np.array([[0.0, cy], [camera.width - 1.0, cy], [cx, 0.0], [cx, camera.height - 1.0]])
    axis = camera.R_body_cam @ np.array([0.0, 0.0, 1.0])
    rays = camera.pixels_to_rays_body(edges)
    half = float(np.arccos(np.clip(rays @ axis, -1.0, 1.0)).min())
    return half, (float(axis[0]), float(axis[1]), float(axis[2]))


FIELD_BORDER_INSET_PX = 16.0  # a disc's radius at the start heights and the tracker's margin
FIELD_BORDER_AZIMUTHS = 720  # a quarter degree: the corners, where the border kinks


def _field_border(camera_cfg) -> ref.FieldBorder | None:
    """The image's border, inset, as angles from the optical axis per azimuth (body frame);
    None for the spherical camera, which sees everything."""
    from companion.core.camera_model import CameraModel

    if camera_cfg.model == "sphere":
        return None
    camera = CameraModel.from_config(camera_cfg)
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    lo_u, hi_u = FIELD_BORDER_INSET_PX, camera.width - 1.0 - FIELD_BORDER_INSET_PX
    lo_v, hi_v = FIELD_BORDER_INSET_PX, camera.height - 1.0 - FIELD_BORDER_INSET_PX
    phi = np.linspace(-math.pi, math.pi, FIELD_BORDER_AZIMUTHS, endpoint=False)
    du, dv = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore"):  # the first side of the inset box each direction meets
        t_u = np.where(du > 0, (hi_u - cx) / du, np.where(du < 0, (lo_u - cx) / du, np.inf))
        t_v = np.where(dv > 0, (hi_v - cy) / dv, np.where(dv < 0, (lo_v - cy) / dv, np.inf))
    t = np.minimum(t_u, t_v)
    rays = camera.pixels_to_rays_body(np.column_stack([cx + t * du, cy + t * dv]))
    axis = camera.R_body_cam @ np.array([0.0, 0.0, 1.0])
    x_cam = camera.R_body_cam @ np.array([1.0, 0.0, 0.0])
    azimuth = np.arctan2(rays @ np.cross(axis, x_cam), rays @ x_cam)
    angle = np.arccos(np.clip(rays @ axis, -1.0, 1.0))
    order = np.argsort(azimuth)
    return ref.FieldBorder(tuple(float(v) for v in axis), tuple(float(v) for v in x_cam),
                           tuple(float(v) for v in azimuth[order]),
                           tuple(float(v) for v in angle[order]))


def _goal_as_measured(cfg, goal_ned: np.ndarray) -> feat.GoalFeature:
    """q*_A and Q0 from what the vision will measure at the goal (the area centroids of the
    projected discs, not their centres), so q* carries the same bias as the flight features;
    the ideal point features for the spherical camera or a goal where a disc is cut off."""
    if cfg.camera.model == "sphere":
        return feat.goal_feature(cfg.targets.points_inertial(), goal_ned)
    from companion.core.camera_model import CameraModel
    from companion.core.disc_projection import DiscNotVisible, measured_rays_body

    try:
        rays = measured_rays_body(CameraModel.from_config(cfg.camera), cfg.targets, goal_ned,
                                  np.eye(3))
    except DiscNotVisible:
        return feat.goal_feature(cfg.targets.points_inertial(), goal_ned)
    return feat.goal_from_rays(rays, goal_ned)


@dataclass
class LoopTelemetry:
    dhat: float = float("nan")
    rhohat: float = float("nan")
    delta_norm: float = float("nan")
    lyapunov_measurable: float = float("nan")
    hover_thrust: float = float("nan")
    W: list[float] = field(default_factory=lambda: [float("nan")] * 3)
    delta: list[float] = field(default_factory=lambda: [float("nan")] * 3)
    q: list[float] = field(default_factory=lambda: [float("nan")] * 3)
    frames: int = 0
    frames_rejected: int = 0
    input_gain: float | None = None  # dhat/d identified from the IMU (None: not yet / off)


def servo_task(s: LoopSettings) -> ServoTask:
    """The servo task of these settings (what stays fixed during a flight)."""
    return ServoTask(
        gains=s.gains, goal=s.goal, mass_kg=s.mass_kg, limits=s.limits, dhat0_m=s.dhat0_m,
        rhohat0=s.rhohat0, flow=s.flow, flow_lowpass_hz=s.flow_lowpass_hz,
        freeze_adaptation_when_saturated=s.freeze_adaptation_when_saturated,
        rhohat_bounds=s.rhohat_bounds, q_min_eigenvalue=s.q_min_eigenvalue,
        yaw_mode=s.yaw_mode, yaw_rad=s.yaw_rad, trim_compensation=s.trim_compensation,
        input_gain=s.input_gain, input_gain_reapply_change=s.input_gain_reapply_change,
        approach=s.approach, targets_ned=s.targets_ned, rhohat_from_plan=s.rhohat_from_plan,
        integral=s.integral, disturbance_compensation=s.disturbance is not None,
        flow_estimator=s.flow_estimator, flow_filter=s.flow_filter,
        predict_to_arrival=s.flow_filter_predict_to_arrival, hold=s.hold,
    )


class ControlLoop:
    """The servo's state between I/O events. Every method takes the autopilot time."""

    def __init__(self, settings: LoopSettings) -> None:
        self.s = settings
        self.task = servo_task(settings)
        self.state: ServoState = self.task.initial_state()
        self.attitude = AttitudeBuffer()
        # From a setpoint's time stamp to the moment the autopilot flies it: 0 on hardware
        # (a few ms, below the IMU's period), one tick behind a pipelined lockstep stand-in
        # (docs/LOCKSTEP.md). The hover estimator pairs each IMU sample with the thrust in
        # effect when it was measured.
        self.actuation_delay_s = 0.0
        # (time it takes effect, thrust, whether a limit clipped or rate-limited it)
        self._thrust_history: deque[tuple[float, float | None, bool]] = deque(maxlen=32)
        self.targets_visible = False
        self.fault: ServoFault | None = None
        self.hover_est = (
            hover.initial_estimate(settings.hover_thrust, settings.hover_estimator)
            if settings.hover_estimator is not None
            else None
        )
        self.telemetry = LoopTelemetry(hover_thrust=settings.hover_thrust)
        self.accel_bias = trim.AccelBias()
        self.trim = trim.TrimEstimate()
        self.disturbance = dob.DisturbanceEstimate()
        self._trim_params = trim.TrimParams(settings.trim_time_constant_s, settings.trim_max_m_s2,
                                            settings.trim_max_flow_per_s)

    # ----------------------------------------------------------------- the state, read

    @property
    def adaptive(self) -> law.AdaptiveState:
        return self.state.adaptive

    @adaptive.setter
    def adaptive(self, adaptive: law.AdaptiveState) -> None:
        self.state = replace(self.state, adaptive=adaptive)

    @property
    def latest(self) -> FrameRecord | None:
        return self.state.latest

    @property
    def last_command(self) -> AttitudeCommand | None:
        return self.state.last_command

    @property
    def yaw_ref(self) -> float:
        return self.state.yaw_ref

    @property
    def input_gain_applied(self) -> float | None:
        return self.state.input_gain_applied

    @property
    def accel_bias_z(self) -> float:
        """The accelerometer's z bias measured on the ground, m/s^2."""
        return self.accel_bias.z

    @property
    def trim_xy(self) -> np.ndarray:
        """Body-frame horizontal specific force of the thrust axis, m/s^2."""
        return self.trim.xy

    @property
    def hover_thrust(self) -> float:
        return self.hover_est.hover_thrust if self.hover_est is not None else self.s.hover_thrust

    # ------------------------------------------------------------------------- inputs

    def set_hover_thrust(self, hover_thrust: float) -> None:
        """A better starting hover value (the autopilot's parameter): restart the estimate."""
        self.s = replace(self.s, hover_thrust=hover_thrust)
        if self.s.hover_estimator is not None:
            self.hover_est = hover.initial_estimate(hover_thrust, self.s.hover_estimator)
        self.telemetry.hover_thrust = hover_thrust

    def on_attitude(self, t_s: float, q_wxyz, omega_body) -> bool:
        return self.attitude.add(t_s, q_wxyz, omega_body)

    def on_imu(self, t_s: float, specific_force_z: float, airborne: bool, engaged: bool,
               on_ground_idle: bool = False,
               specific_force_xy: tuple[float, float] | None = None,
               flying_our_setpoints: bool = False,
               vertical_speed_m_s: float | None = None) -> None:
        """A HIGHRES_IMU sample: refine the hover thrust (and the trim) while flying the servo.

        The hover thrust is refined whenever the vehicle flies our setpoints: engaged, and also
        in the control mode before engaging (`flying_our_setpoints`), where the companion's
        hold flies (docs/SAFETY.md 13). A vehicle 15 % lighter than the configured hover
        thrust assumes otherwise climbs at 1.7 m/s^2 in the second between the switch to
        OFFBOARD and the engagement (seen in `ibvs sweep`, seed 78). Only where the thrust
        model holds (`hover_estimator`: near hover, unclipped, slow vertically; the vertical
        speed from LOCAL_POSITION_NED, None: unknown). Resting on the ground
        with the motors off, the samples measure the accelerometer's bias
        (`companion.core.trim_estimator`).
        """
        fxy = None if specific_force_xy is None else np.asarray(specific_force_xy, float)
        if on_ground_idle:
            latest = self.attitude.latest()
            if self.s.accel_bias_calibration and latest is not None:
                # R^T e3: gravity's direction in the body frame
                self.accel_bias = trim.calibrate_on_ground(self.accel_bias, specific_force_z,
                                                           fxy, latest[0][2, :])
            return
        thrust, limited = self._command_in_effect(t_s)
        if thrust is None:
            return
        flying = airborne and engaged
        ours = airborne and (engaged or flying_our_setpoints)  # our setpoints are flown
        bias = self.accel_bias
        if self.hover_est is not None:
            self.hover_est = hover.update(
                self.hover_est, self.s.hover_estimator, t_s, thrust,
                specific_force_z - bias.z, airborne=ours,
                command_limited=limited, vertical_speed_m_s=vertical_speed_m_s,
            )
            self.telemetry.hover_thrust = self.hover_est.hover_thrust
        if self.s.trim_compensation and fxy is not None and flying:
            rec = self.state.latest
            self.trim = trim.update_trim(self.trim, self._trim_params, t_s, fxy - bias.xy,
                                         rec.W_body if rec is not None else None)
        f = None if fxy is None else np.array([fxy[0] - bias.xy[0], fxy[1] - bias.xy[1],
                                               specific_force_z - bias.z])
        observe = self.s.disturbance is not None and ours and f is not None
        # The identification takes the engaged flight's samples; the flow filter every
        # airborne one (its record must cover a frame's exposure before the engagement).
        wanted = flying if not self.task.needs_imu else airborne
        step = (self.s.input_gain is not None or self.task.needs_imu) and f is not None and wanted
        pose = self.attitude.at(t_s) if observe or step else None  # one slerp for both
        if self.s.disturbance is not None:
            self._observe_disturbance(t_s, f if observe else None,
                                      None if pose is None else pose[0], thrust)
        if step and pose is not None:
            self.state, _ = self.task.step(self.state, ImuSample(t_s, pose[0], f))

    def _observe_disturbance(self, t_s: float, f_body: np.ndarray | None, R: np.ndarray | None,
                             thrust: float) -> None:
        """The unmodelled acceleration while the vehicle flies our setpoints (a bias-corrected
        sample and its attitude); zero otherwise. The vertical residual is against the thrust
        the motors produce now (the hover estimator's lagged command) at the current hover
        estimate."""
        if f_body is None or R is None:
            self.disturbance = dob.DisturbanceEstimate()
            return
        applied = self.hover_est.applied_thrust if self.hover_est is not None else thrust
        curve = self.s.hover_estimator.motor_curve_factor if self.s.hover_estimator else 0.0
        vertical = f_body[2] - dob.thrust_specific_force_z(applied, self.hover_thrust, curve)
        self.disturbance = dob.update(self.disturbance, self.s.disturbance, t_s, R, f_body[:2],
                                      vertical)

    def thrust_in_effect(self, t_s: float) -> float | None:
        """The commanded thrust the vehicle flew just before `t_s` (None: no command then):
        the newest command that took effect (its time + actuation_delay_s) before t_s."""
        return self._command_in_effect(t_s)[0]

    def _command_in_effect(self, t_s: float) -> tuple[float | None, bool]:
        """(thrust, limited) of the newest command that took effect before t_s (the history
        is in time order: stop at the first one still to come)."""
        found: tuple[float | None, bool] = (None, False)
        for t_effect, u, lim in self._thrust_history:
            if t_effect >= t_s - 1e-9:
                break
            found = (u, lim)
        return found

    def _current_yaw(self) -> float:
        latest = self.attitude.latest()
        return yaw_of(latest[0]) if latest is not None else 0.0

    def engage(self, t_s: float) -> None:
        """Start the servo: dhat from its initial value, rhohat from 1 (its configured start)."""
        self.fault = None
        self.state, _ = self.task.step(self.state, Engage(t_s, self._current_yaw()))

    def on_frame(self, t_s: float, rays_body: np.ndarray | None, all_found: bool,
                 engaged: bool) -> FrameRecord | None:
        """A frame's rays (body frame, unit) at exposure time t. Returns what it produced."""
        self.telemetry.frames += 1
        if rays_body is None or not all_found:
            self.targets_visible = False
            return None
        pose = self.attitude.at(t_s)
        if pose is None:
            # No attitude for this exposure: the frame cannot be used, but the targets are not
            # known to be lost; the stale-attitude failsafe owns this case.
            self.telemetry.frames_rejected += 1
            return None
        R, omega = pose
        frame = FrameInput(t_s, rays_body, R, omega, engaged, self.hover_thrust, self.trim.xy,
                           self.disturbance.accel_ned)
        self.state, out = self.task.step(self.state, frame)
        self.targets_visible = out.targets_visible
        if out.rejected:
            self.telemetry.frames_rejected += 1
        if out.fault is not None:
            self.fault = out.fault
        if out.input_gain is not None:
            self.telemetry.input_gain = out.input_gain
            log.info("input gain identified: dhat/d = %.3f, rhohat set to %.3f",
                     out.input_gain, self.state.adaptive.rhohat)
        rec = out.record
        if rec is not None:
            self.telemetry.q = rec.q.tolist()
            self.telemetry.delta = rec.delta.tolist()
            self.telemetry.delta_norm = float(np.linalg.norm(rec.delta))
            if out.lyapunov_measurable is not None:
                self.telemetry.W = rec.W_body.tolist()
                self.telemetry.lyapunov_measurable = out.lyapunov_measurable
        return rec

    # --------------------------------------------------------------------------- ticks

    def tick(self, t_s: float, kind: SetpointKind, landed: bool | None,
             climb_rate_m_s: float | None = None, position: LocalPosition | None = None,
             autopilot_follows: bool = True) -> AttitudeCommand | None:
        """One setpoint period: the command to send now (None: send nothing). A failsafe
        brakes the climb rate (m/s up), a hold holds on the local position; before the
        autopilot flies our setpoints (PX4 before OFFBOARD) a hold restarts every tick."""
        if not autopilot_follows:
            self.state = replace(self.state, hold=None)
        tick = SetpointTick(t_s, SetpointMode(kind.value), landed, self.hover_thrust,
                            self._current_yaw(), climb_rate_m_s, position)
        self.state, out = self.task.step(self.state, tick)
        if out.fault is not None:
            self.fault = out.fault
        cmd = out.command
        self._thrust_history.append((t_s + self.actuation_delay_s,
                                     cmd.thrust if cmd is not None else None,
                                     cmd is not None and cmd.limited))
        if cmd is not None:
            self.telemetry.dhat = self.state.adaptive.dhat
            self.telemetry.rhohat = self.state.adaptive.rhohat
        return cmd

    def wire_thrust(self, cmd: AttitudeCommand, dialect: Dialect) -> float:
        """The `thrust` field for the wire: clamped, angle boost compensated if asked."""
        u = cmd.thrust
        if dialect == Dialect.ARDUPILOT and self.s.compensate_angle_boost:
            u *= math.cos(cmd.tilt_rad)  # ArduPilot divides by cos(tilt) again
        return float(min(max(u, 0.0), 1.0))

    def take_fault(self) -> ServoFault | None:
        """The fault of this step (cleared once read)."""
        fault, self.fault = self.fault, None
        return fault


class OverrunWatchdog:
    """Counts control steps that overran their period (never silently late)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.steps = 0
        self.overruns = 0
        self.worst_s = 0.0

    def record(self, duration_s: float) -> bool:
        self.steps += 1
        self.worst_s = max(self.worst_s, duration_s)
        if duration_s > self.period_s:
            self.overruns += 1
            return True
        return False
