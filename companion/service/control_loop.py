"""The control loop: frames and attitude in, attitude setpoints out (no I/O, no clock).

Per camera frame (exposure time t on the autopilot clock):
1. attitude R(t) and Omega(t) interpolated from the time-stamped ATTITUDE(_QUATERNION)
   stream (slerp between the two samples around t),
2. the body-frame rays paired with R(t): eta = R^T e3, q and Q (eq. 9, 11),
   delta = q - R^T q*_A (eq. 12),
3. W by differencing this frame's features against the previous frame's (inertial form by
   default, FLIGHT-NOTES item 5), optionally low-passed,
4. the law's U and F (eq. 22), and F turned into a limited thrust vector in NED.

Per setpoint tick (>= 20 Hz and >= the camera rate): dhat and rhohat are integrated on the
autopilot clock with the latest frame's W, eta and U held; the latest frame's thrust vector
is held fixed in the inertial frame and re-sent (the attitude re-derived), through the
tilt/thrust rate limiter. Outside `engaged` the tick produces the neutral or failsafe
setpoint. HIGHRES_IMU samples feed the hover-thrust estimator.

Numerical trouble is never a NaN on the wire: it becomes a `fault` (in words) that the
state machine turns into a failsafe.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from companion.core import features as feat
from companion.core import flow as flowmod
from companion.core import hover_estimator as hover
from companion.core import input_gain as gain_id
from companion.core import law
from companion.core.actuation import (
    ActuationLimits,
    AttitudeCommand,
    force_to_attitude,
    level_command,
    quaternion_to_rotation,
    rate_limit,
    thrust_vector_to_attitude,
    yaw_of,
)
from companion.core.errors import CoreError, DegenerateTargets, NonFiniteInput, TargetAboveHorizon
from companion.core.quaternion import quat_from_euler, slerp
from companion.service.state_machine import SetpointKind

log = logging.getLogger(__name__)

E3 = np.array([0.0, 0.0, 1.0])
MAX_FRAME_GAP_S = 0.5  # a longer gap between frames restarts the W differencing
MAX_ATTITUDE_EXTRAPOLATION_S = 0.05


# -------------------------------------------------------------------------- attitude buffer


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX Euler angles (ATTITUDE message) to [w, x, y, z] body->NED."""
    return np.array(quat_from_euler(roll, pitch, yaw))


class AttitudeBuffer:
    """Time-stamped attitude samples; interpolation at any recent time."""

    def __init__(self, capacity: int = 400) -> None:
        self.capacity = capacity
        self._t: list[float] = []
        self._q: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._R_latest: np.ndarray | None = None  # the newest sample's rotation, once needed

    def add(self, t_s: float, q_wxyz, omega_body) -> bool:
        """Add a sample; refuse (False) non-finite or non-increasing ones."""
        q = np.asarray(q_wxyz, float).reshape(4)
        w = np.asarray(omega_body, float).reshape(3)
        n = float(np.linalg.norm(q))
        if not (math.isfinite(t_s) and np.all(np.isfinite(q)) and np.all(np.isfinite(w))):
            return False
        if abs(n - 1.0) > 0.01:
            return False
        if self._t and t_s <= self._t[-1]:
            if t_s < self._t[-1] - 1.0:
                self.clear()  # the autopilot rebooted
            else:
                return False
        self._t.append(t_s)
        self._q.append(q / n)
        self._w.append(w)
        self._R_latest = None
        if len(self._t) > self.capacity:
            del self._t[0], self._q[0], self._w[0]
        return True

    def clear(self) -> None:
        self._t.clear()
        self._q.clear()
        self._w.clear()
        self._R_latest = None

    @property
    def latest_time(self) -> float | None:
        return self._t[-1] if self._t else None

    def latest(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self._t:
            return None
        if self._R_latest is None:  # every tick asks (yaw); the stream adds at ~100 Hz
            self._R_latest = quaternion_to_rotation(self._q[-1])
        return self._R_latest, self._w[-1]

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(R body->NED, Omega body) at t, or None when t is outside what the buffer covers."""
        if not self._t or t_s < self._t[0]:
            return None
        if t_s >= self._t[-1]:
            ahead = t_s - self._t[-1]
            if ahead > MAX_ATTITUDE_EXTRAPOLATION_S:
                return None
            # Short extrapolation with the body rates (first order): R exp(Omega dt)
            R = quaternion_to_rotation(self._q[-1])
            om = self._w[-1]
            angle = float(np.linalg.norm(om)) * ahead
            if angle > 1e-12:
                axis = om / np.linalg.norm(om)
                K = law.skew(axis)
                R = R @ (np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)
            return R, om
        i = bisect.bisect_right(self._t, t_s)
        t0, t1 = self._t[i - 1], self._t[i]
        s = (t_s - t0) / (t1 - t0)
        q = slerp(self._q[i - 1], self._q[i], s)
        w = (1 - s) * self._w[i - 1] + s * self._w[i]
        return quaternion_to_rotation(q), w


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
            trim_compensation=svc.trim_compensation,
            trim_time_constant_s=svc.trim_time_constant_s,
            trim_max_m_s2=svc.trim_max_m_s2,
            input_gain=gain_id.InputGainParams(
                window_s=cfg.estimator.input_gain_window_s,
                min_excitation=cfg.estimator.input_gain_min_excitation,
            ) if cfg.estimator.input_gain_from_imu else None,
            input_gain_reapply_change=cfg.estimator.input_gain_reapply_change,
        )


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
class FrameRecord:
    """What one frame produced (for the log and the next frame's differencing)."""

    t_s: float
    q: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    delta: np.ndarray | None = None
    W_body: np.ndarray | None = None
    terms: law.LawTerms | None = None
    eta_body: np.ndarray | None = None
    command: AttitudeCommand | None = None
    q_eig_min: float = 0.0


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


class ControlLoop:
    """The servo's state between I/O events. Every method takes the autopilot time."""

    def __init__(self, settings: LoopSettings) -> None:
        self.s = settings
        self.attitude = AttitudeBuffer()
        self.adaptive = law.AdaptiveState(settings.dhat0_m, settings.rhohat0)
        self._lowpass = flowmod.LowPassFilter(settings.flow_lowpass_hz)
        self._prev: FrameRecord | None = None
        self.latest: FrameRecord | None = None
        self._t_integrated: float | None = None
        self._held_thrust_ned: np.ndarray | None = None
        self._frame_hover_u = math.nan  # the hover thrust the frame's command was derived with
        self.last_command: AttitudeCommand | None = None
        # From a setpoint's time stamp to the moment the autopilot flies it: 0 on hardware
        # (a few ms, below the IMU's period), one tick behind a pipelined lockstep stand-in
        # (docs/LOCKSTEP.md). The hover estimator pairs each IMU sample with the thrust in
        # effect when it was measured.
        self.actuation_delay_s = 0.0
        self._thrust_history: deque[tuple[float, float | None]] = deque(maxlen=32)
        self._last_tick_t: float | None = None
        self.yaw_ref: float = 0.0
        self.targets_visible = False
        self.fault: str | None = None
        self.hover_est = (
            hover.initial_estimate(settings.hover_thrust, settings.hover_estimator)
            if settings.hover_estimator is not None
            else None
        )
        self.telemetry = LoopTelemetry(hover_thrust=settings.hover_thrust)
        self.accel_bias_z = 0.0  # accelerometer z bias measured on the ground, m/s^2
        self.accel_bias_xy = np.zeros(2)
        self.accel_bias_samples = 0
        self.trim_xy = np.zeros(2)  # body-frame horizontal specific force of the thrust axis
        self._trim_t: float | None = None
        self.gain_id = (gain_id.InputGainIdentifier(settings.input_gain)
                        if settings.input_gain is not None else None)
        self.input_gain_applied: float | None = None  # the a whose 1/a rhohat was set to

    # ------------------------------------------------------------------------- inputs

    @property
    def hover_thrust(self) -> float:
        return self.hover_est.hover_thrust if self.hover_est is not None else self.s.hover_thrust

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
               flying_our_setpoints: bool = False) -> None:
        """A HIGHRES_IMU sample: refine the hover thrust (and the trim) while flying the servo.

        The hover thrust is refined whenever the vehicle flies our setpoints: engaged, and also
        in the control mode before engaging (`flying_our_setpoints`), where the neutral
        setpoint holds the hover value. A vehicle 15 % lighter than the configured hover
        thrust assumes otherwise climbs at 1.7 m/s^2 in the second between the switch to
        OFFBOARD and the engagement (seen in `ibvs sweep`, seed 78).

        Resting on the ground with the motors off, the specific force is exactly -g R^T e3,
        so those samples measure the accelerometer's bias; it is removed from the flight
        samples. Otherwise a 0.02 m/s^2 z bias (a typical turn-on bias) would bias the hover
        estimate by 0.2 %, a constant force error the law cannot reject.
        """
        fxy = None if specific_force_xy is None else np.asarray(specific_force_xy, float)
        if on_ground_idle:
            self._calibrate_on_ground(specific_force_z, fxy)
            return
        thrust = self.thrust_in_effect(t_s)
        if thrust is None:
            return
        flying = airborne and engaged
        if self.hover_est is not None:
            self.hover_est = hover.update(
                self.hover_est, self.s.hover_estimator, t_s, thrust,
                specific_force_z - self.accel_bias_z,
                airborne=airborne and (engaged or flying_our_setpoints),
            )
            self.telemetry.hover_thrust = self.hover_est.hover_thrust
        if self.s.trim_compensation and fxy is not None and flying:
            self._update_trim(t_s, fxy - self.accel_bias_xy)
        if self.gain_id is not None and fxy is not None and flying:
            pose = self.attitude.at(t_s)
            if pose is not None:
                f = np.array([fxy[0] - self.accel_bias_xy[0], fxy[1] - self.accel_bias_xy[1],
                              specific_force_z - self.accel_bias_z])
                self.gain_id.on_imu(t_s, gain_id.acceleration_ned(pose[0], f),
                                    self.adaptive.dhat)

    def thrust_in_effect(self, t_s: float) -> float | None:
        """The commanded thrust the vehicle flew just before `t_s` (None: no command then):
        the newest command that took effect (its time + actuation_delay_s) before t_s."""
        thrust = None
        for t_effect, u in self._thrust_history:
            if t_effect < t_s - 1e-9:
                thrust = u
            else:
                break
        return thrust

    def _calibrate_on_ground(self, f_z: float, f_xy: np.ndarray | None) -> None:
        if not self.s.accel_bias_calibration or not math.isfinite(f_z):
            return
        latest = self.attitude.latest()
        if latest is None:
            return
        down_body = latest[0][2, :]  # R^T e3: gravity's direction in the body frame
        sample_z = f_z + hover.GRAVITY * float(down_body[2])
        if abs(sample_z) >= 1.0:  # a bump or a hand on the vehicle is no bias
            return
        self.accel_bias_samples += 1
        n = min(self.accel_bias_samples, 1000)  # running mean, then a slow average
        self.accel_bias_z += (sample_z - self.accel_bias_z) / n
        if f_xy is not None and np.all(np.isfinite(f_xy)):
            sample_xy = f_xy + hover.GRAVITY * down_body[:2]
            self.accel_bias_xy = self.accel_bias_xy + (sample_xy - self.accel_bias_xy) / n

    def _update_trim(self, t_s: float, f_xy: np.ndarray) -> None:
        """Low-pass the body-frame horizontal specific force in steady flight: it is the trim.

        In steady flight the rotor drag vanishes, so what the accelerometer measures sideways
        in the body frame is the tilt of the thrust axis against body z (whatever attitude
        the law holds); samples while the image shows motion are skipped.
        """
        prev_t, self._trim_t = self._trim_t, t_s
        rec = self.latest
        if prev_t is None or not 0.0 < t_s - prev_t < 0.5 or rec is None or rec.W_body is None:
            return
        if float(np.linalg.norm(rec.W_body)) > self.s.trim_max_flow_per_s:
            return
        if not np.all(np.isfinite(f_xy)):
            return
        alpha = 1.0 - math.exp(-(t_s - prev_t) / self.s.trim_time_constant_s)
        trim = self.trim_xy + alpha * (f_xy - self.trim_xy)
        norm = float(np.linalg.norm(trim))
        if norm > self.s.trim_max_m_s2:
            trim *= self.s.trim_max_m_s2 / norm
        self.trim_xy = trim

    def engage(self, t_s: float) -> None:
        """Start the servo: dhat from its initial value, rhohat from 1 (its configured start)."""
        self.adaptive = law.AdaptiveState(self.s.dhat0_m, self.s.rhohat0)
        self._lowpass.reset()
        self._prev = None
        self.latest = None
        self._held_thrust_ned = None
        self._t_integrated = t_s
        self.fault = None
        if self.gain_id is not None:
            self.gain_id.reset()
        self.input_gain_applied = None
        latest = self.attitude.latest()
        current_yaw = yaw_of(latest[0]) if latest is not None else 0.0
        self.yaw_ref = self.s.yaw_rad if self.s.yaw_mode == "fixed" else current_yaw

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
        eta = R.T @ E3
        try:
            f = feat.rays_to_features(rays_body, eta)
        except TargetAboveHorizon:
            self.targets_visible = False
            self.telemetry.frames_rejected += 1
            return None
        except DegenerateTargets as exc:
            self.targets_visible = False
            if engaged:
                self.fault = f"Q near singular ({exc})"
            return None
        except NonFiniteInput as exc:
            self.targets_visible = False
            if engaged:
                self.fault = f"non-finite numbers in the rays ({exc})"
            return None
        self.targets_visible = True
        eig_min = float(np.linalg.eigvalsh(f.Q)[0])
        rec = FrameRecord(t_s=t_s, q=f.q, Q=f.Q, R=R, omega=omega, eta_body=eta, q_eig_min=eig_min)
        rec.delta = feat.image_error(f.q, self.s.goal.q_star_A, R)
        self.telemetry.q = f.q.tolist()
        self.telemetry.delta = rec.delta.tolist()
        self.telemetry.delta_norm = float(np.linalg.norm(rec.delta))
        if engaged:
            if eig_min < self.s.q_min_eigenvalue:
                self.fault = f"Q near singular (smallest eigenvalue {eig_min:.2e})"
            else:
                try:
                    self._control_from_frame(rec)
                except CoreError as exc:
                    self.fault = f"non-finite numbers in the law ({exc})"
        self._prev = rec
        self.latest = rec
        return rec

    def _flow(self, rec: FrameRecord) -> np.ndarray:
        prev = self._prev
        if prev is None or not 0.0 < rec.t_s - prev.t_s <= MAX_FRAME_GAP_S:
            self._lowpass.reset()
            return np.zeros(3)  # first frame: assume at rest (the paper's start)
        dt = rec.t_s - prev.t_s
        if self.s.flow == "inertial":
            est = flowmod.flow_inertial(prev.q, prev.R, prev.Q, rec.q, rec.R, rec.Q, dt, t_curr=rec.t_s)
        else:
            est = flowmod.flow_body(prev.q, prev.Q, rec.q, rec.Q, rec.omega, dt,
                                    literal=self.s.flow == "literal", R_ned_body=rec.R, t_curr=rec.t_s)
        if self.gain_id is not None:
            self.gain_id.on_flow(est.t_s, est.W_A)  # unfiltered: the filter's lag would bias a
            self._apply_input_gain()
        # Low-pass in the inertial frame (the body frame turns between frames), use in the body.
        W_A = self._lowpass.update(est.W_A, est.t_s)
        return rec.R.T @ W_A

    def _apply_input_gain(self) -> None:
        """rhohat = 1/a once a = dhat/d is identified (again if a later estimate differs)."""
        a = self.gain_id.estimate()
        if a is None:
            return
        applied = self.input_gain_applied
        if applied is not None and abs(a / applied - 1.0) <= self.s.input_gain_reapply_change:
            return
        lo, hi = self.s.rhohat_bounds
        self.adaptive = replace(self.adaptive, rhohat=min(max(1.0 / a, lo), hi))
        self.input_gain_applied = a
        self.telemetry.input_gain = a
        log.info("input gain identified: dhat/d = %.3f, rhohat set to %.3f", a,
                 self.adaptive.rhohat)

    def _control_from_frame(self, rec: FrameRecord) -> None:
        W = self._flow(rec)
        terms = law.compute_law(self.s.gains, rec.delta, W, rec.Q, rec.eta_body, rec.omega,
                                self.s.goal.Q0_inv)
        F = law.force(self.adaptive, terms, self.s.mass_kg)
        if self.s.trim_compensation:
            # Cancel the thrust axis's tilt: the actual force is the commanded one plus m trim.
            F = F - self.s.mass_kg * np.array([self.trim_xy[0], self.trim_xy[1], 0.0])
        cmd = force_to_attitude(F, rec.R, self.yaw_ref, self.s.mass_kg, self.hover_thrust,
                                self.s.limits)
        rec.W_body, rec.terms, rec.command = W, terms, cmd
        self._held_thrust_ned = cmd.thrust_ned
        self._frame_hover_u = self.hover_thrust
        self.telemetry.W = W.tolist()
        self.telemetry.lyapunov_measurable = law.lyapunov_measurable(self.s.gains, terms)

    # --------------------------------------------------------------------------- ticks

    def _integrate(self, t_s: float) -> None:
        rec = self.latest
        if self._t_integrated is None:
            self._t_integrated = t_s
            return
        dt = t_s - self._t_integrated
        self._t_integrated = t_s
        if rec is None or rec.terms is None or dt <= 0.0:
            return
        dt = min(dt, MAX_FRAME_GAP_S)
        # The tick re-derives its command from the frame's thrust vector, which the frame
        # already clipped: that re-derived command never reads as saturated again, so the
        # frame's own command says whether the law's demand sat on a limit.
        frame_saturated = rec.command is not None and rec.command.saturated
        tick_limited = self.last_command is not None and self.last_command.limited
        freeze = self.s.freeze_adaptation_when_saturated and (frame_saturated or tick_limited)
        self.adaptive = law.integrate_adaptation(
            self.adaptive, self.s.gains, rec.W_body, rec.eta_body, rec.terms, dt,
            freeze_rhohat=freeze, rhohat_bounds=self.s.rhohat_bounds,
        )

    def _held_command(self, hover_u: float) -> AttitudeCommand:
        """The held thrust vector's command at the current yaw reference and hover thrust.

        The tick right after a frame (setpoint_on_frame) would re-derive exactly the frame's
        own command: same vector, yaw and hover thrust, and a vector within the limits is
        left as it is by limiting it again. That command is reused then (it is on the
        frame-to-setpoint path); a saturated one is re-derived, as its flag would differ.
        """
        rec = self.latest
        frame_cmd = rec.command if rec is not None else None
        if (frame_cmd is not None and frame_cmd.thrust_ned is self._held_thrust_ned
                and not frame_cmd.saturated and frame_cmd.yaw_rad == self.yaw_ref
                and self._frame_hover_u == hover_u):
            return frame_cmd
        return thrust_vector_to_attitude(self._held_thrust_ned, self.yaw_ref, self.s.mass_kg,
                                         hover_u, self.s.limits)

    def tick(self, t_s: float, kind: SetpointKind, landed: bool | None) -> AttitudeCommand | None:
        """One setpoint period: the command to send now (None: send nothing)."""
        dt = 0.0 if self._last_tick_t is None else max(0.0, t_s - self._last_tick_t)
        self._last_tick_t = t_s
        hover_u = self.hover_thrust
        latest = self.attitude.latest()
        current_yaw = yaw_of(latest[0]) if latest is not None else 0.0
        if kind == SetpointKind.NONE:
            self.last_command = None
            self._thrust_history.append((t_s + self.actuation_delay_s, None))
            return None
        if kind == SetpointKind.CONTROL:
            try:
                self._integrate(t_s)
            except CoreError as exc:
                self.fault = f"non-finite numbers in the adaptation ({exc})"
            if self._held_thrust_ned is None:
                desired = level_command(self.yaw_ref, hover_u)  # no frame yet since engaging
            else:
                desired = self._held_command(hover_u)
        elif kind == SetpointKind.FAILSAFE_LEVEL:
            desired = level_command(self.yaw_ref, hover_u)
        else:  # neutral: level, the current yaw, 0 on the ground and hover in the air
            self.yaw_ref = current_yaw if self.s.yaw_mode == "hold" else self.s.yaw_rad
            desired = level_command(self.yaw_ref, hover_u if landed is False else 0.0)
        cmd = rate_limit(self.last_command, desired, dt, self.s.mass_kg, hover_u, self.s.limits)
        if not (np.all(np.isfinite(cmd.q_wxyz)) and math.isfinite(cmd.thrust)):
            self.fault = "non-finite setpoint"
            cmd = level_command(self.yaw_ref, hover_u)
        self.last_command = cmd
        self._thrust_history.append((t_s + self.actuation_delay_s, cmd.thrust))
        self.telemetry.dhat = self.adaptive.dhat
        self.telemetry.rhohat = self.adaptive.rhohat
        return cmd

    def wire_thrust(self, cmd: AttitudeCommand, dialect: str) -> float:
        """The `thrust` field for the wire: clamped, angle boost compensated if asked."""
        u = cmd.thrust
        if dialect == "ardupilot" and self.s.compensate_angle_boost:
            u *= math.cos(cmd.tilt_rad)  # ArduPilot divides by cos(tilt) again
        return float(min(max(u, 0.0), 1.0))

    def take_fault(self) -> str | None:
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
