"""The visual servo task: set up once, then stepped purely, frame by frame and tick by tick.

A `ServoTask` holds what does not change during a flight: the gains and law variant
(`law.Gains`), the goal feature q*_A and Q0 (`features.GoalFeature`), the mass, the actuation
limits and the extension switches. `ServoTask.step(state, input)` returns the next
`ServoState` and what the input produced; it reads no clock, logs nothing and changes
nothing it is given.

Frames and units. Times are on the autopilot clock (s). R is the attitude body (FRD) -> NED
at the input's time, Omega the body rates (rad/s); rays, q, Q, delta, W, eta, U and F are in
the body frame unless a name ends in `_A` / `_ned` (inertial, NED). Thrusts are normalized
(0..1); the held thrust vector is in NED, N.

Inputs:
- `FrameInput` (rays at the exposure time, with R and Omega interpolated there): eta = R^T e3,
  q and Q (eq. 9, 11), delta = q - R^T q*_A (eq. 12); when engaged, W by differencing against
  the previous frame (`flow_differencing`), optionally low-passed, the law's U and F (eq. 22),
  and F turned into a limited thrust vector fixed in NED from then on. With
  `flow_estimator = "imu"` W is instead the IMU-driven filter's at the exposure time
  (`flow_estimator.py`; the differenced W only when the filter has none), through the same
  low-pass.
- `SetpointTick` (>= 20 Hz and >= the camera rate): dhat and rhohat integrated with the
  latest frame's W, eta and U held; the held thrust vector re-sent (the attitude re-derived)
  through the tilt/thrust rate limiter; or the neutral / failsafe setpoint (level, the
  thrust braking the tick's measured climb rate: `braking_thrust`); or the hold's (brake,
  then hold where the vehicle stopped, from the tick's local position: `hold.py`).
- `ImuSample` (the IMU's specific force and attitude): the input-gain identification's
  samples, and the flow filter's prediction (`flow_estimator = "imu"`).
- `Engage`: start the servo (dhat and rhohat from their configured start).

Numerical trouble is never a NaN on the wire: it is an outcome's `fault` (a `ServoFault`).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import overload

import numpy as np

from companion.core import features as feat
from companion.core import flow_estimator as imu_flow
from companion.core import hold as hold_loop
from companion.core import input_gain as gain_id
from companion.core import integral_action, law
from companion.core import reference as ref
from companion.core.actuation import (
    ActuationLimits,
    AttitudeCommand,
    force_to_attitude,
    level_command,
    rate_limit,
    thrust_vector_to_attitude,
)
from companion.core.braking import FAILSAFE_THRUST_RATE_PER_S, braking_thrust
from companion.core.errors import CoreError, DegenerateTargets, NonFiniteInput, TargetAboveHorizon
from companion.core.faults import FaultKind, ServoFault
from companion.core.flow import LowPassState, check_cutoff, low_pass
from companion.core.flow_differencing import MAX_FRAME_GAP_S, check_flow_form, flow_between

E3 = np.array([0.0, 0.0, 1.0])
YAW_MODES = ("hold", "fixed")
FLOW_ESTIMATORS = ("differenced", "imu")  # W by differencing frames, or the IMU-driven filter



class SetpointMode(str, Enum):
    """What a tick sends (the safety state machine decides)."""

    NONE = "none"  # nothing
    NEUTRAL = "neutral"  # level at the current yaw: 0 thrust on the ground, hover in the air
    CONTROL = "control"  # the servo's command
    FAILSAFE_LEVEL = "failsafe_level"  # level at the yaw reference, braking thrust
    HOLD = "hold"  # the companion's closed-loop hold (companion/core/hold.py)


# ------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class FrameInput:
    t_s: float  # exposure time
    rays_body: np.ndarray  # (n, 3) unit rays to the targets, every target found
    R: np.ndarray  # attitude at t_s
    omega: np.ndarray  # body rates at t_s
    engaged: bool
    hover_thrust: float  # the hover thrust the command is derived with
    trim_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))  # m/s^2, body x, y
    disturbance_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2, NED


@dataclass(frozen=True)
class SetpointTick:
    t_s: float
    mode: SetpointMode
    landed: bool | None  # None: unknown
    hover_thrust: float
    current_yaw: float  # rad, of the newest attitude sample (0 without one)
    climb_rate_m_s: float | None = None  # up, measured (LOCAL_POSITION_NED); None: unknown
    position: hold_loop.LocalPosition | None = None  # fresh LOCAL_POSITION_NED; None: unknown


@dataclass(frozen=True)
class ImuSample:
    t_s: float
    R: np.ndarray  # attitude at t_s
    specific_force_body: np.ndarray  # bias-corrected, m/s^2


@dataclass(frozen=True)
class Engage:
    t_s: float
    current_yaw: float  # rad, of the newest attitude sample (0 without one)


# ------------------------------------------------------------------------ state, outputs


@dataclass(frozen=True)
class FrameRecord:
    """What one frame produced (for the log and the next frame's differencing)."""

    t_s: float
    q: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    delta: np.ndarray
    eta_body: np.ndarray
    q_eig_min: float
    W_body: np.ndarray | None = None  # these three once the law ran on the frame
    terms: law.LawTerms | None = None
    command: AttitudeCommand | None = None


@dataclass(frozen=True)
class ServoState:
    """Everything the servo remembers between steps; a step returns a new one."""

    adaptive: law.AdaptiveState
    yaw_ref: float = 0.0  # rad
    latest: FrameRecord | None = None  # the newest frame with features: W's previous frame
    lowpass: LowPassState = LowPassState()  # of W, inertial frame
    held_thrust_ned: np.ndarray | None = None  # the newest frame's limited thrust vector
    frame_hover_u: float = math.nan  # the hover thrust that frame's command was derived with
    last_command: AttitudeCommand | None = None  # the rate limiter's memory
    last_tick_t: float | None = None
    t_integrated: float | None = None  # dhat and rhohat are integrated up to this time
    gain: gain_id.InputGainState = gain_id.InputGainState()
    input_gain_applied: float | None = None  # the a whose 1/a rhohat was set to
    plan: ref.ApproachPlan | None = None  # the approach reference, from the first engaged frame
    integral_A: np.ndarray = field(default_factory=lambda: np.zeros(3))  # integral action's z_A
    flow_filter: imu_flow.FlowFilterState | None = None  # flow_estimator "imu" only
    hold: hold_loop.HoldState | None = None  # while the ticks hold (SetpointMode.HOLD)


@dataclass(frozen=True)
class FrameOutcome:
    record: FrameRecord | None  # None: the frame gave no features
    targets_visible: bool
    rejected: bool = False  # the frame could not be used (a target above the horizon)
    fault: ServoFault | None = None
    lyapunov_measurable: float | None = None  # once the law ran on the frame
    input_gain: float | None = None  # a, when this frame set rhohat = 1/a


@dataclass(frozen=True)
class TickOutcome:
    command: AttitudeCommand | None  # None: send nothing
    fault: ServoFault | None = None


# ---------------------------------------------------------------------------------- task


@dataclass(frozen=True)
class ServoTask:
    """The servo set up for a flight (mass in kg, dhat in m, yaw in rad); see the module's
    docstring for the step's inputs, frames and units."""

    gains: law.Gains
    goal: feat.GoalFeature
    mass_kg: float
    limits: ActuationLimits
    dhat0_m: float
    rhohat0: float
    flow: str = "inertial"  # `flow_differencing.FLOW_FORMS`
    flow_lowpass_hz: float = 0.0
    freeze_adaptation_when_saturated: bool = False
    rhohat_bounds: tuple[float, float] | None = None
    q_min_eigenvalue: float = 0.0
    yaw_mode: str = "hold"  # "hold" (the yaw when engaging) or "fixed" (yaw_rad)
    yaw_rad: float = 0.0
    trim_compensation: bool = False  # subtract m trim from F (the frame's trim_xy)
    # subtract the observed unmodelled force from F (the frame's disturbance_ned)
    disturbance_compensation: bool = False
    input_gain: gain_id.InputGainParams | None = None  # None: no identification
    input_gain_reapply_change: float = 0.15  # relative change of a that sets rhohat again
    # The approach reference (an extension, docs/SHAPING.md): None tracks the fixed goal q*
    # as the paper does; otherwise the law tracks a planned straight, speed-limited approach
    # over these targets (NED, the layout q* comes from) until the plan ends.
    approach: ref.ApproachLimits | None = None
    targets_ned: np.ndarray | None = None
    # With the approach reference: set rhohat = h/dhat when the plan is made, h the height the
    # engagement frame's rays give over the configured pattern (docs/SHAPING.md 4), so a poor
    # depth guess does not scale the loop gain while the plan is flown.
    rhohat_from_plan: bool = False
    # Integral action on the tracking error (an extension, docs/SHAPING.md 5); None: none.
    integral: integral_action.IntegralParams | None = None
    flow_estimator: str = "differenced"  # `FLOW_ESTIMATORS`
    flow_filter: imu_flow.FlowFilterParams = imu_flow.FlowFilterParams()
    # With the flow filter: run the law on the frame's features and W replayed to the newest
    # IMU sample instead of at the frame's exposure (`_at_arrival`).
    predict_to_arrival: bool = False
    hold: hold_loop.HoldParams = hold_loop.HoldParams()

    def __post_init__(self) -> None:
        check_flow_form(self.flow)
        if self.flow_estimator not in FLOW_ESTIMATORS:
            raise CoreError(f"flow estimator must be one of {FLOW_ESTIMATORS}, got "
                            f"{self.flow_estimator!r}")
        check_cutoff(self.flow_lowpass_hz)
        if self.yaw_mode not in YAW_MODES:
            raise CoreError(f"yaw mode must be one of {YAW_MODES}, got {self.yaw_mode!r}")
        if self.approach is not None and self.targets_ned is None:
            raise CoreError("the approach reference needs the targets' positions")

    @property
    def needs_imu(self) -> bool:
        """Whether the flow filter wants every IMU sample in flight, engaged or not."""
        return self.flow_estimator == "imu"

    def initial_state(self) -> ServoState:
        return ServoState(adaptive=law.AdaptiveState(self.dhat0_m, self.rhohat0),
                          flow_filter=self._fresh_filter(None))

    @overload
    def step(self, state: ServoState, inputs: FrameInput) -> tuple[ServoState, FrameOutcome]: ...
    @overload
    def step(self, state: ServoState, inputs: SetpointTick) -> tuple[ServoState, TickOutcome]: ...
    @overload
    def step(self, state: ServoState, inputs: ImuSample | Engage) -> tuple[ServoState, None]: ...

    def step(self, state: ServoState, inputs: FrameInput | SetpointTick | ImuSample | Engage
             ) -> tuple[ServoState, FrameOutcome | TickOutcome | None]:
        """The next state and what the input produced (a tick's command, a frame's record)."""
        if isinstance(inputs, SetpointTick):
            return self._tick(state, inputs)
        if isinstance(inputs, FrameInput):
            return self._frame(state, inputs)
        if isinstance(inputs, ImuSample):
            return self._imu(state, inputs), None
        return self._engage(state, inputs), None

    # ------------------------------------------------------------------------ frames

    def _frame(self, state: ServoState, x: FrameInput) -> tuple[ServoState, FrameOutcome]:
        eta = x.R.T @ E3
        try:
            f = feat.rays_to_features(x.rays_body, eta)
        except TargetAboveHorizon:
            return state, FrameOutcome(None, targets_visible=False, rejected=True)
        except DegenerateTargets as exc:
            fault = (ServoFault(FaultKind.Q_SINGULAR, f"Q near singular ({exc})")
                     if x.engaged else None)
            return state, FrameOutcome(None, targets_visible=False, fault=fault)
        except NonFiniteInput as exc:
            fault = (ServoFault(FaultKind.NON_FINITE_RAYS, f"non-finite numbers in the rays ({exc})")
                     if x.engaged else None)
            return state, FrameOutcome(None, targets_visible=False, fault=fault)
        eig_min = float(np.linalg.eigvalsh(f.Q)[0])
        rec = FrameRecord(t_s=x.t_s, q=f.q, Q=f.Q, R=x.R, omega=x.omega,
                          delta=feat.image_error(f.q, self.goal.q_star_A, x.R), eta_body=eta,
                          q_eig_min=eig_min)
        if not x.engaged:
            return replace(state, latest=rec), FrameOutcome(rec, targets_visible=True)
        if eig_min < self.q_min_eigenvalue:
            fault = ServoFault(FaultKind.Q_SINGULAR,
                               f"Q near singular (smallest eigenvalue {eig_min:.2e})")
            return replace(state, latest=rec), FrameOutcome(rec, targets_visible=True, fault=fault)
        return self._control(state, x, rec)

    def _control(self, state: ServoState, x: FrameInput, rec: FrameRecord
                 ) -> tuple[ServoState, FrameOutcome]:
        """The law on an engaged frame. A CoreError part-way keeps what was updated before
        it (the identification's samples, rhohat, the low-pass) and becomes the fault."""
        gain, adaptive, applied, lowpass = (state.gain, state.adaptive, state.input_gain_applied,
                                            state.lowpass)
        newly_applied = None
        plan = state.plan
        try:
            est = flow_between(self.flow, state.latest, rec)
            if est is None:
                lowpass = LowPassState()
                W = np.zeros(3)  # first frame: assume at rest (the paper's start)
            else:
                if self.input_gain is not None:
                    # unfiltered: the filter's lag would bias a
                    gain = gain_id.add_flow(gain, self.input_gain, est.t_s, est.W_A)
                    a = self._gain_to_apply(gain, applied)
                    if a is not None:
                        adaptive = replace(adaptive, rhohat=self._rhohat_for(a))
                        applied = newly_applied = a
            W_in = None if est is None else (est.W_A, est.t_s)
            t_law, q_law = rec.t_s, rec.q  # the law acts on the frame as it was exposed
            if self.flow_estimator == "imu":
                filt, W_filtered = self._filtered_flow(state.flow_filter, rec,
                                                       len(x.rays_body))
                state = replace(state, flow_filter=filt)
                if W_filtered is not None:  # else the differenced W, for this frame
                    W_in = (W_filtered, rec.t_s)
                    arrived = self._at_arrival(filt, rec.t_s)
                    if arrived is not None:  # ... or as it is now, the latency replayed
                        t_law, q_law = arrived.t_s, rec.R.T @ arrived.q_A
                        W_in = (arrived.W_A, arrived.t_s)
            if W_in is not None:
                # Low-pass in the inertial frame (the body frame turns between frames),
                # use in the body. The filter's W goes through it too: its lag is part of
                # the tuned gains' design (docs/GAINS.md 7).
                lowpass, W_A = low_pass(lowpass, self.flow_lowpass_hz, *W_in)
                W = rec.R.T @ W_A
            if self.approach is not None and plan is None:
                plan = ref.plan_approach(self.targets_ned, x.rays_body @ rec.R.T, self.goal,
                                         rec.t_s, self.approach, rec.R)
                if self.rhohat_from_plan:
                    a = adaptive.dhat / plan.start_height_m
                    adaptive = replace(adaptive, rhohat=self._rhohat_for(a))
                    applied = newly_applied = a
            delta, rates = self._tracking_error(plan, rec, t_law, q_law)
            u_integral = (None if self.integral is None else
                          integral_action.correction(self.integral, state.integral_A, rec.R,
                                                     self.goal.Q0_inv))
            terms = law.compute_law(self.gains, delta, W, rec.Q, rec.eta_body, rec.omega,
                                    self.goal.Q0_inv, rates, u_integral)
            F = law.force(adaptive, terms, self.mass_kg)
            if self.trim_compensation:
                # Cancel the thrust axis's tilt: the actual force is the commanded one plus m trim.
                F = F - self.mass_kg * np.array([x.trim_xy[0], x.trim_xy[1], 0.0])
            if self.disturbance_compensation:
                # The vehicle feels F plus m a_d: command F - m a_d (docs/SHAPING.md 7).
                F = F - self.mass_kg * (rec.R.T @ x.disturbance_ned)
            cmd = force_to_attitude(F, rec.R, state.yaw_ref, self.mass_kg, x.hover_thrust,
                                    self.limits)
        except CoreError as exc:
            state = replace(state, latest=rec, gain=gain, adaptive=adaptive,
                            input_gain_applied=applied, lowpass=lowpass, plan=plan)
            return state, FrameOutcome(rec, targets_visible=True, input_gain=newly_applied,
                                       fault=ServoFault(FaultKind.NON_FINITE_LAW,
                                                        f"non-finite numbers in the law ({exc})"))
        rec = replace(rec, W_body=W, terms=terms, command=cmd)
        state = replace(state, latest=rec, gain=gain, adaptive=adaptive, input_gain_applied=applied,
                        lowpass=lowpass, held_thrust_ned=cmd.thrust_ned,
                        frame_hover_u=x.hover_thrust, plan=plan)
        return state, FrameOutcome(rec, targets_visible=True, input_gain=newly_applied,
                                   lyapunov_measurable=law.lyapunov_measurable(self.gains, terms))

    def _tracking_error(self, plan: ref.ApproachPlan | None, rec: FrameRecord, t_s: float,
                        q: np.ndarray) -> tuple[np.ndarray, law.ReferenceRates | None]:
        """delta of the feature q at time t_s (body frame of the frame's attitude) against the
        reference there, and the reference's rates in that frame; once the plan is over (or
        without one), the paper's delta to q*."""
        if plan is not None:
            r = ref.reference_at(plan, t_s)
            if not r.finished:
                RT = rec.R.T
                return q - RT @ r.q_A, law.ReferenceRates(
                    feature_rate=RT @ r.q_rate_A, flow=RT @ r.W_A, flow_rate=RT @ r.W_rate_A)
        if q is rec.q:
            return rec.delta, None
        return feat.image_error(q, self.goal.q_star_A, rec.R), None

    def _at_arrival(self, filt: imu_flow.FlowFilterState, t_exposure: float
                    ) -> imu_flow.FlowFilterEstimate | None:
        """The filter's q_A and W_A replayed through the IMU from the exposure to the newest
        sample, when the frame arrived (`predict_to_arrival`; None: off or nothing newer).

        The frame is 40-80 ms old when it arrives, and the autopilot's attitude pipeline adds
        its own delay to whatever the law commands; acting on the frame as it is now rather
        than as it was exposed takes the camera's latency out of the loop (docs/GAINS.md 7).
        The law then runs in the exposure's body frame (R of the frame), on features and flow
        of the arrival time: every term is rotated consistently, and the command is turned
        into NED with that same R."""
        if not self.predict_to_arrival:
            return None
        t_now = imu_flow.newest_imu_time(filt)
        if t_now is None or t_now <= t_exposure:
            return None
        horizon = t_exposure + self.flow_filter.history_s
        return imu_flow.predict(filt, self.flow_filter, min(t_now, horizon))

    def _gain_to_apply(self, gain: gain_id.InputGainState, applied: float | None) -> float | None:
        """a = dhat/d once identified, unless rhohat was already set from an estimate this
        close to it."""
        a = gain_id.estimate(gain, self.input_gain)
        if a is None:
            return None
        if applied is not None and abs(a / applied - 1.0) <= self.input_gain_reapply_change:
            return None
        return a

    def _rhohat_for(self, a: float) -> float:
        """rhohat = 1/a (restores the designed loop gain a rhohat = 1), within its bounds."""
        rhohat = 1.0 / a
        if self.rhohat_bounds is not None:
            lo, hi = self.rhohat_bounds
            rhohat = min(max(rhohat, lo), hi)
        return rhohat

    def _filtered_flow(self, filt: imu_flow.FlowFilterState | None, rec: FrameRecord,
                       n_targets: int) -> tuple[imu_flow.FlowFilterState, np.ndarray | None]:
        """(the filter after this frame, its W_A at the exposure time, or None: use the
        differenced W). A frame older than the filter's record is skipped; any other
        trouble restarts the filter, keeping its IMU record."""
        filt = self._fresh_filter(None) if filt is None else filt
        try:
            filt, est = imu_flow.add_frame(filt, self.flow_filter, rec.t_s, rec.q, rec.Q,
                                              rec.R, n_targets)
        except imu_flow.StaleFrame:
            return filt, None
        except CoreError:
            return self._fresh_filter(filt), None
        return filt, est.W_A

    def _fresh_filter(self, old: imu_flow.FlowFilterState | None
                      ) -> imu_flow.FlowFilterState | None:
        """The flow filter with no frame yet (the IMU record of `old` kept), or None when
        W is differenced."""
        if self.flow_estimator != "imu":
            return None
        fresh = imu_flow.initial_state(self.dhat0_m)
        return fresh if old is None else replace(fresh, imu=old.imu)

    def _imu(self, state: ServoState, x: ImuSample) -> ServoState:
        if self.input_gain is not None:
            A = gain_id.acceleration_ned(x.R, x.specific_force_body)
            state = replace(state, gain=gain_id.add_imu(state.gain, self.input_gain, x.t_s, A,
                                                        state.adaptive.dhat))
        if self.flow_estimator == "imu":
            filt = state.flow_filter if state.flow_filter is not None else self._fresh_filter(None)
            # a non-finite sample is left out: the filter propagates over it as a dropout
            with contextlib.suppress(CoreError):
                filt = imu_flow.add_imu(filt, self.flow_filter, x.t_s, x.R,
                                        x.specific_force_body)
            state = replace(state, flow_filter=filt)
        return state

    def _engage(self, state: ServoState, x: Engage) -> ServoState:
        """dhat and rhohat from their start, no frame, no held vector, the yaw reference set."""
        return replace(
            state, adaptive=law.AdaptiveState(self.dhat0_m, self.rhohat0),
            lowpass=LowPassState(), latest=None, held_thrust_ned=None, t_integrated=x.t_s,
            gain=gain_id.InputGainState(), input_gain_applied=None, plan=None,
            integral_A=np.zeros(3),
            flow_filter=self._fresh_filter(state.flow_filter),
            yaw_ref=self.yaw_rad if self.yaw_mode == "fixed" else x.current_yaw,
        )

    # ------------------------------------------------------------------------- ticks

    def _tick(self, state: ServoState, x: SetpointTick) -> tuple[ServoState, TickOutcome]:
        t_s, hover_u = x.t_s, x.hover_thrust
        dt = 0.0 if state.last_tick_t is None else max(0.0, t_s - state.last_tick_t)
        if x.mode == SetpointMode.NONE:
            return replace(state, last_tick_t=t_s, last_command=None, hold=None), TickOutcome(None)
        fault, limits = None, self.limits
        adaptive, t_integrated, yaw_ref = state.adaptive, state.t_integrated, state.yaw_ref
        integral_A, held = state.integral_A, None
        if x.mode == SetpointMode.HOLD and x.position is not None and x.position.is_finite():
            if state.hold is None:  # a new hold keeps the heading it starts with
                yaw_ref = self._heading(x)
            held, desired = hold_loop.command(state.hold, self.hold, x.position, t_s, yaw_ref,
                                              self.mass_kg, hover_u, limits)
        elif x.mode == SetpointMode.CONTROL:
            t_integrated, adaptive, integral_A, fault = self._integrate(state, t_s)
            desired = (level_command(yaw_ref, hover_u) if state.held_thrust_ned is None
                       else self._held_command(state, hover_u))  # level: no frame yet
        elif x.mode == SetpointMode.FAILSAFE_LEVEL:
            desired = level_command(yaw_ref, braking_thrust(hover_u, x.climb_rate_m_s,
                                                            self.limits))
            limits = replace(limits, max_thrust_rate_per_s=max(
                limits.max_thrust_rate_per_s, FAILSAFE_THRUST_RATE_PER_S))
        else:  # neutral (or a hold without a position): level, 0 on the ground, hover above
            yaw_ref = self._heading(x)
            desired = level_command(yaw_ref, hover_u if x.landed is False else 0.0)
        cmd = rate_limit(state.last_command, desired, dt, self.mass_kg, hover_u, limits)
        if not (np.all(np.isfinite(cmd.q_wxyz)) and math.isfinite(cmd.thrust)):
            fault = ServoFault(FaultKind.NON_FINITE_SETPOINT, "non-finite setpoint")
            cmd = level_command(yaw_ref, hover_u)
        state = replace(state, last_tick_t=t_s, t_integrated=t_integrated, adaptive=adaptive,
                        yaw_ref=yaw_ref, last_command=cmd, integral_A=integral_A, hold=held)
        return state, TickOutcome(cmd, fault)

    def _heading(self, x: SetpointTick) -> float:
        """The yaw a neutral or a new hold setpoint flies: the current one, or the fixed."""
        return x.current_yaw if self.yaw_mode == "hold" else self.yaw_rad

    def _integrate(self, state: ServoState, t_s: float
                   ) -> tuple[float, law.AdaptiveState, np.ndarray, ServoFault | None]:
        """(time integrated to, dhat and rhohat there, the integral action's z_A, fault):
        from the last integrated time to t_s with the latest frame's W, eta, U and delta held
        (a gap counts as MAX_FRAME_GAP_S at most)."""
        rec = state.latest
        z_A = state.integral_A
        if state.t_integrated is None:
            return t_s, state.adaptive, z_A, None
        dt = t_s - state.t_integrated
        if rec is None or rec.terms is None or dt <= 0.0:
            return t_s, state.adaptive, z_A, None
        dt = min(dt, MAX_FRAME_GAP_S)
        # The tick re-derives its command from the frame's thrust vector, which the frame
        # already clipped: that re-derived command never reads as saturated again, so the
        # frame's own command says whether the law's demand sat on a limit.
        frame_saturated = rec.command is not None and rec.command.saturated
        tick_limited = state.last_command is not None and state.last_command.limited
        freeze = self.freeze_adaptation_when_saturated and (frame_saturated or tick_limited)
        try:
            adaptive = law.integrate_adaptation(
                state.adaptive, self.gains, rec.W_body, rec.eta_body, rec.terms, dt,
                freeze_rhohat=freeze, rhohat_bounds=self.rhohat_bounds,
            )
        except CoreError as exc:
            return t_s, state.adaptive, z_A, ServoFault(
                FaultKind.NON_FINITE_ADAPTATION, f"non-finite numbers in the adaptation ({exc})")
        # anti-wind-up: the integral holds while the demand sits on a limit
        if self.integral is not None and not (frame_saturated or tick_limited):
            z_A = integral_action.integrate(self.integral, z_A, rec.terms.delta, rec.R,
                                            self.goal.Q0_inv, dt)
        return t_s, adaptive, z_A, None

    def _held_command(self, state: ServoState, hover_u: float) -> AttitudeCommand:
        """The held thrust vector's command at the current yaw reference and hover thrust.

        The tick right after a frame (setpoint_on_frame) would re-derive exactly the frame's
        own command: same vector, yaw and hover thrust, and a vector within the limits is
        left as it is by limiting it again. That command is reused then (it is on the
        frame-to-setpoint path); a saturated one is re-derived, as its flag would differ.
        """
        rec = state.latest
        frame_cmd = rec.command if rec is not None else None
        if (frame_cmd is not None and frame_cmd.thrust_ned is state.held_thrust_ned
                and not frame_cmd.saturated and frame_cmd.yaw_rad == state.yaw_ref
                and state.frame_hover_u == hover_u):
            return frame_cmd
        return thrust_vector_to_attitude(state.held_thrust_ned, state.yaw_ref, self.mass_kg,
                                         hover_u, self.limits)

