"""The companion's safety state machine (pure): it never fights the pilot.

States: idle (link not open), waiting_for_autopilot, ready (in the air: the companion's
closed-loop hold from the local position, or nothing when there is none, so the autopilot's
own hold or its setpoint-loss action takes over; on the ground: level at zero thrust),
engaged (the visual servo flies), failsafe (level, the thrust braking the measured vertical
speed around hover, then ask the autopilot for its hold or land: `modes.failsafe_mode`).

Rules (docs/WIRE.md §4.5):
- Engaging needs the autopilot armed, in the attitude-control mode (PX4 OFFBOARD, ArduPilot
  GUIDED_NOGPS), no dialect blocker (ArduPilot GUID_OPTIONS / angle boost), a fresh
  attitude stream, all targets in view, and an explicit engage request or the configured
  engage-on-mode, which fires at most once per run.
- Engaged only while armed and in that mode: leaving it disengages at once, back to ready,
  and nothing ever re-engages by itself. "At once" is the HEARTBEAT's receipt
  (`on_mode_report`), not the next step.
- Failsafes while engaged: targets lost longer than a configured time, attitude stream stale,
  camera frames stale (every input has an age limit: a dead camera is a lost target),
  non-finite numbers or Q near singular (reported by the control loop), and leaving the
  runtime envelope: depth estimate out of bounds, height above the engagement point, climb
  or descent rate, or measured tilt over their limits (docs/SAFETY.md 12). The companion
  then levels and brakes the vertical speed for a configured time (companion/core/servo.py)
  and asks for the dialect's hold (PX4 AUTO.LOITER, ArduPilot BRAKE: neither reads the
  throttle stick; only with a valid position) or land, retrying until the autopilot changes
  mode (docs/SAFETY.md 13).
- A lost autopilot heartbeat stops all commanding (waiting_for_autopilot).

`step(machine, observation, config, request)` returns the next machine and a list of
actions (transitions to log and send as STATUSTEXT, mode requests, replies, resets). The
service does the I/O; this module only decides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

from companion.core.faults import ServoFault
from companion.core.hold import LocalPosition
from companion.dialect import Dialect
from companion.link.modes import failsafe_mode


class State(str, Enum):
    IDLE = "idle"
    WAITING_FOR_AUTOPILOT = "waiting_for_autopilot"
    READY = "ready"
    ENGAGED = "engaged"
    FAILSAFE = "failsafe"


class SetpointKind(str, Enum):
    NONE = "none"  # send nothing (ArduPilot outside GUIDED_NOGPS, no autopilot)
    NEUTRAL = "neutral"  # level, yaw held, thrust 0 on the ground (hover: docs/SAFETY.md 13)
    HOLD = "hold"  # the companion's closed-loop hold (companion/core/hold.py), in the air
    CONTROL = "control"  # the visual servo's command
    FAILSAFE_LEVEL = "failsafe_level"  # level, yaw held, thrust braking the vertical speed


class Request(str, Enum):
    ENGAGE = "engage"
    DISENGAGE = "disengage"


class FailsafeCause(str, Enum):
    """Why the companion failed safe while engaged."""

    ATTITUDE_STALE = "attitude_stale"  # the attitude stream stopped or was never heard
    CAMERA_STALE = "camera_stale"  # no camera frame within the frame timeout
    SERVO_FAULT = "servo_fault"  # the servo's numbers failed (a `ServoFault`)
    DEPTH_OUT_OF_RANGE = "depth_out_of_range"  # the depth estimate left the safe band
    TOO_HIGH = "too_high"  # the height above the engagement point over its limit
    CLIMBING_TOO_FAST = "climbing_too_fast"  # the measured climb rate over its limit
    DESCENDING_TOO_FAST = "descending_too_fast"  # the measured descent rate over its limit
    TOO_TILTED = "too_tilted"  # the measured tilt over its limit
    TARGETS_LOST = "targets_lost"  # not every target in view for too long

    __str__ = str.__str__


@dataclass(frozen=True)
class Failsafe:
    """A failsafe condition: its cause and the words the logs and STATUSTEXTs carry."""

    cause: FailsafeCause
    text: str


# MAVLink MAV_SEVERITY values for the STATUSTEXT of a transition.
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6


@dataclass(frozen=True)
class SafetyConfig:
    heartbeat_timeout_s: float = 3.0
    attitude_timeout_s: float = 0.5
    targets_lost_timeout_s: float = 0.5
    failsafe_hover_s: float = 2.0
    failsafe_action: str = "hold"  # "hold" (needs a valid position) or "land"
    failsafe_retry_s: float = 2.0
    engage_on_mode: bool = False
    min_depth_m: float = 0.3
    max_depth_m: float = 30.0
    frame_timeout_s: float = 0.5  # the newest camera frame may be this old while engaged
    max_height_above_engagement_m: float = 1.0
    max_climb_rate_m_s: float = 2.5  # LOCAL_POSITION_NED -vz
    max_descent_rate_m_s: float = 2.5  # LOCAL_POSITION_NED vz
    max_tilt_deg: float = 40.0  # the vehicle's measured tilt


@dataclass(frozen=True)
class Observation:
    """What the service knows at one instant (service clock, seconds)."""

    t_s: float
    link_open: bool = True
    heartbeat_age_s: float | None = None  # None: never heard
    armed: bool = False
    in_control_mode: bool = False  # OFFBOARD / GUIDED_NOGPS
    mode_name: str = "?"
    dialect: Dialect = Dialect.PX4
    landed: bool | None = None  # EXTENDED_SYS_STATE; None: unknown
    position_valid: bool = False
    system_critical: bool = False
    attitude_age_s: float | None = None
    targets_visible: bool = False  # the latest frame shows every target
    fault: ServoFault | None = None  # the control loop's numeric fault this step
    depth_estimate_m: float | None = None
    engage_blocker: str | None = None  # e.g. "GUID_OPTIONS bit 3 is not set"
    frame_age_s: float | None = None  # since the newest frame's exposure; None: never had one
    height_m: float | None = None  # up, from a fresh LOCAL_POSITION_NED; None: unknown
    climb_rate_m_s: float | None = None  # up, the same sample's -vz; None: unknown
    tilt_deg: float | None = None  # the vehicle's measured tilt (latest attitude)
    local_position: LocalPosition | None = None  # a fresh LOCAL_POSITION_NED; None: none


@dataclass(frozen=True)
class Machine:
    state: State = State.IDLE
    since_s: float = 0.0
    reason: str = "starting"
    engage_on_mode_fired: bool = False
    engage_on_mode_pending: bool = False
    was_armed_in_mode: bool = False
    targets_lost_since_s: float | None = None
    failsafe_request_s: float | None = None
    failsafe: Failsafe | None = None  # while in FAILSAFE: why
    engagement_height_m: float | None = None  # the height the servo started from


# ---------------------------------------------------------------------------------- actions


@dataclass(frozen=True)
class Transition:
    from_state: State
    to_state: State
    reason: str
    t_s: float
    severity: int = SEVERITY_INFO

    def text(self) -> str:
        return f"IBVS {self.to_state.value}: {self.reason}"


@dataclass(frozen=True)
class RequestMode:
    mode: str  # the dialect's mode name (`modes.failsafe_mode`): "hold", "brake", "land"
    reason: str


@dataclass(frozen=True)
class Reply:
    request: Request
    accepted: bool
    message: str


@dataclass(frozen=True)
class ResetEstimator:
    """Engagement starts dhat from its configured initial value and rhohat from 1."""


Action = Transition | RequestMode | Reply | ResetEstimator


@dataclass
class _Step:
    machine: Machine
    obs: Observation
    actions: list[Action] = field(default_factory=list)

    def go(self, to: State, reason: str, severity: int = SEVERITY_INFO, **changes) -> None:
        m = self.machine
        self.actions.append(Transition(m.state, to, reason, self.obs.t_s, severity))
        self.machine = replace(m, state=to, since_s=self.obs.t_s, reason=reason, **changes)


# ------------------------------------------------------------------------------------ logic


def _heartbeat_ok(obs: Observation, cfg: SafetyConfig) -> bool:
    return obs.heartbeat_age_s is not None and obs.heartbeat_age_s <= cfg.heartbeat_timeout_s


def _attitude_ok(obs: Observation, cfg: SafetyConfig) -> bool:
    return obs.attitude_age_s is not None and obs.attitude_age_s <= cfg.attitude_timeout_s


def _frames_ok(obs: Observation, cfg: SafetyConfig) -> bool:
    return obs.frame_age_s is not None and obs.frame_age_s <= cfg.frame_timeout_s


def _frame_age_words(obs: Observation) -> str:
    return "none received" if obs.frame_age_s is None else f"newest {obs.frame_age_s:.2f} s old"


def engage_refusal(obs: Observation, cfg: SafetyConfig) -> str | None:
    """Why engaging is not allowed now, in words; None when it is."""
    control_mode = "GUIDED_NOGPS" if obs.dialect == Dialect.ARDUPILOT else "OFFBOARD"
    if not _heartbeat_ok(obs, cfg):
        return "no autopilot heartbeat"
    if not obs.armed:
        return "the vehicle is not armed"
    if not obs.in_control_mode:
        return f"the autopilot is in {obs.mode_name}, not {control_mode}"
    if obs.engage_blocker:
        return obs.engage_blocker
    if obs.system_critical:
        return "the autopilot reports a critical state"
    if not _attitude_ok(obs, cfg):
        return "the attitude stream is stale"
    if not _frames_ok(obs, cfg):
        return f"the camera frames are stale ({_frame_age_words(obs)})"
    if not obs.targets_visible:
        return "not all targets are in view"
    return None


def failsafe_cause(machine: Machine, obs: Observation, cfg: SafetyConfig) -> Failsafe | None:
    """The failsafe condition that holds now while engaged, if any."""
    if not _attitude_ok(obs, cfg):
        age = "never received" if obs.attitude_age_s is None else f"{obs.attitude_age_s:.2f} s old"
        return Failsafe(FailsafeCause.ATTITUDE_STALE, f"attitude stream stale ({age})")
    if not _frames_ok(obs, cfg):
        return Failsafe(FailsafeCause.CAMERA_STALE, f"camera stream stale ({_frame_age_words(obs)})")
    if obs.fault is not None:
        return Failsafe(FailsafeCause.SERVO_FAULT, obs.fault.text)
    outside = envelope_breach(machine, obs, cfg)
    if outside is not None:
        return outside
    lost = machine.targets_lost_since_s
    if lost is not None and obs.t_s - lost > cfg.targets_lost_timeout_s:
        return Failsafe(FailsafeCause.TARGETS_LOST, f"targets lost for {obs.t_s - lost:.2f} s")
    return None


def envelope_breach(machine: Machine, obs: Observation, cfg: SafetyConfig) -> Failsafe | None:
    """The runtime envelope left while engaged (docs/SAFETY.md 12): the depth estimate, the
    height above where the servo started, the climb and descent rates, the measured tilt."""
    d = obs.depth_estimate_m
    if d is not None and (not math.isfinite(d) or not cfg.min_depth_m <= d <= cfg.max_depth_m):
        return Failsafe(FailsafeCause.DEPTH_OUT_OF_RANGE,
                        f"depth estimate {d:.2f} m outside [{cfg.min_depth_m}, {cfg.max_depth_m}] m")
    h0, h = machine.engagement_height_m, obs.height_m
    if h0 is not None and h is not None and h - h0 > cfg.max_height_above_engagement_m:
        return Failsafe(FailsafeCause.TOO_HIGH,
                        f"height {h - h0:.2f} m above the engagement point, over the "
                        f"{cfg.max_height_above_engagement_m:g} m limit")
    vz_up = obs.climb_rate_m_s
    if vz_up is not None and vz_up > cfg.max_climb_rate_m_s:
        return Failsafe(FailsafeCause.CLIMBING_TOO_FAST,
                        f"climbing at {vz_up:.2f} m/s, over the {cfg.max_climb_rate_m_s:g} m/s "
                        "limit")
    if vz_up is not None and -vz_up > cfg.max_descent_rate_m_s:
        return Failsafe(FailsafeCause.DESCENDING_TOO_FAST,
                        f"descending at {-vz_up:.2f} m/s, over the "
                        f"{cfg.max_descent_rate_m_s:g} m/s limit")
    tilt = obs.tilt_deg
    if tilt is not None and (not math.isfinite(tilt) or tilt > cfg.max_tilt_deg):
        return Failsafe(FailsafeCause.TOO_TILTED,
                        f"tilt {tilt:.1f} deg over the {cfg.max_tilt_deg:g} deg limit")
    return None


def step(
    machine: Machine, obs: Observation, cfg: SafetyConfig, request: Request | None = None
) -> tuple[Machine, list[Action]]:
    """Advance the machine by one observation (and at most one operator request)."""
    s = _Step(machine, obs)
    _track_targets(s)
    _track_engagement_height(s)
    _track_engage_on_mode(s, cfg)

    if not obs.link_open:
        if s.machine.state != State.IDLE:
            s.go(State.IDLE, "link closed")
        _reply_refused(s, request, "the link is closed")
        return s.machine, s.actions

    state = s.machine.state
    if state == State.IDLE:
        s.go(State.WAITING_FOR_AUTOPILOT, "link open, waiting for the autopilot")
        state = s.machine.state
    if not _heartbeat_ok(obs, cfg):
        if state != State.WAITING_FOR_AUTOPILOT:
            severity = SEVERITY_CRITICAL if state in (State.ENGAGED, State.FAILSAFE) else SEVERITY_WARNING
            s.go(State.WAITING_FOR_AUTOPILOT, "autopilot heartbeat lost", severity)
        if request == Request.DISENGAGE:
            # Nothing is engaged without an autopilot: a disengage is already satisfied.
            s.actions.append(Reply(request, True, "not engaged (no autopilot heartbeat)"))
        else:
            _reply_refused(s, request, "no autopilot heartbeat")
        return s.machine, s.actions
    if state == State.WAITING_FOR_AUTOPILOT:
        s.go(State.READY, f"autopilot found ({obs.dialect}, {obs.mode_name})")
        state = s.machine.state

    if state == State.READY:
        _ready(s, cfg, request)
    elif state == State.ENGAGED:
        _engaged(s, cfg, request)
    elif state == State.FAILSAFE:
        _failsafe(s, cfg, request)
    return s.machine, s.actions


def _track_targets(s: _Step) -> None:
    m, obs = s.machine, s.obs
    if obs.targets_visible:
        if m.targets_lost_since_s is not None:
            s.machine = replace(m, targets_lost_since_s=None)
    elif m.targets_lost_since_s is None:
        s.machine = replace(m, targets_lost_since_s=obs.t_s)


def _track_engagement_height(s: _Step) -> None:
    """The height the envelope is measured from: at engagement, or the first one known
    while engaged (a position stream that starts late)."""
    m = s.machine
    if m.state == State.ENGAGED and m.engagement_height_m is None and s.obs.height_m is not None:
        s.machine = replace(m, engagement_height_m=s.obs.height_m)


def _track_engage_on_mode(s: _Step, cfg: SafetyConfig) -> None:
    """Engage-on-mode arms on the rising edge of 'armed and in mode', once per run."""
    m, obs = s.machine, s.obs
    armed_in_mode = obs.armed and obs.in_control_mode and _heartbeat_ok(obs, cfg)
    pending = m.engage_on_mode_pending
    if cfg.engage_on_mode and not m.engage_on_mode_fired and armed_in_mode and not m.was_armed_in_mode:
        pending = True
    if not armed_in_mode:
        pending = False
    s.machine = replace(m, was_armed_in_mode=armed_in_mode, engage_on_mode_pending=pending)


def _reply_refused(s: _Step, request: Request | None, why: str) -> None:
    if request is not None:
        s.actions.append(Reply(request, False, why))


def _engage(s: _Step, reason: str, request: Request | None) -> None:
    s.go(State.ENGAGED, reason, SEVERITY_NOTICE, targets_lost_since_s=None,
         failsafe_request_s=None, engage_on_mode_pending=False,
         engagement_height_m=s.obs.height_m)
    s.actions.append(ResetEstimator())
    if request is not None:
        s.actions.append(Reply(request, True, "engaged"))


def _ready(s: _Step, cfg: SafetyConfig, request: Request | None) -> None:
    obs = s.obs
    if request == Request.DISENGAGE:
        s.actions.append(Reply(request, True, "not engaged"))
        return
    if request == Request.ENGAGE:
        why = engage_refusal(obs, cfg)
        if why is None:
            _engage(s, "engaged by operator", request)
        else:
            s.actions.append(Reply(request, False, f"cannot engage: {why}"))
        return
    if s.machine.engage_on_mode_pending and engage_refusal(obs, cfg) is None:
        s.machine = replace(s.machine, engage_on_mode_fired=True)
        _engage(s, f"engaged on entering {obs.mode_name}", None)


def _left_control(obs: Observation) -> str | None:
    if not obs.armed:
        return "vehicle disarmed"
    if not obs.in_control_mode:
        return f"autopilot left the control mode (now {obs.mode_name})"
    if obs.system_critical:
        return "autopilot reports a critical state"
    return None


def _operator_disengaged(s: _Step, request: Request | None, reason: str) -> bool:
    """An operator's DISENGAGE while servoing or in failsafe: back to READY, answered OK."""
    if request != Request.DISENGAGE:
        return False
    s.go(State.READY, reason, SEVERITY_NOTICE)
    s.actions.append(Reply(request, True, "disengaged"))
    return True


def _hand_back(s: _Step, left: str) -> None:
    """Out of the companion's control while engaged or in failsafe: back to READY."""
    failsafe = s.machine.state == State.FAILSAFE
    s.go(State.READY, f"failsafe over: {left}" if failsafe else left, SEVERITY_WARNING)


def _engaged(s: _Step, cfg: SafetyConfig, request: Request | None) -> None:
    obs = s.obs
    left = _left_control(obs)
    if left is not None:
        _hand_back(s, left)
        _reply_refused(s, request, left)
        return
    if _operator_disengaged(s, request, "disengaged by operator"):
        return
    if request == Request.ENGAGE:
        s.actions.append(Reply(request, True, "already engaged"))
    cause = failsafe_cause(s.machine, obs, cfg)
    if cause is not None:
        s.go(State.FAILSAFE, cause.text, SEVERITY_CRITICAL, failsafe_request_s=None, failsafe=cause)


def _failsafe(s: _Step, cfg: SafetyConfig, request: Request | None) -> None:
    obs = s.obs
    left = _left_control(obs)
    if left is not None:
        _hand_back(s, left)
        _reply_refused(s, request, left)
        return
    if _operator_disengaged(s, request, "failsafe cancelled by operator"):
        return
    if request == Request.ENGAGE:
        s.actions.append(Reply(request, False, f"cannot engage: in failsafe ({s.machine.reason})"))
    m = s.machine
    if obs.t_s - m.since_s < cfg.failsafe_hover_s:
        return
    if m.failsafe_request_s is not None and obs.t_s - m.failsafe_request_s < cfg.failsafe_retry_s:
        return
    reason = m.failsafe.text if m.failsafe is not None else ""
    if cfg.failsafe_action == "hold" and obs.position_valid:
        mode = failsafe_mode(obs.dialect, "hold")
        why = f"failsafe ({reason}): asking the autopilot to hold ({mode.upper()})"
    else:
        mode = failsafe_mode(obs.dialect, "land")
        no_pos = " (no valid position for hold)" if cfg.failsafe_action == "hold" else ""
        why = f"failsafe ({reason}): asking the autopilot to land{no_pos}"
    s.actions.append(RequestMode(mode, why))
    s.machine = replace(m, failsafe_request_s=obs.t_s)


@dataclass(frozen=True)
class ModeReport:
    """What one HEARTBEAT says of the vehicle's control, at its receipt (service clock)."""

    t_s: float
    armed: bool
    in_control_mode: bool
    mode_name: str
    system_critical: bool


def on_mode_report(machine: Machine, report: ModeReport) -> tuple[Machine, list[Action]]:
    """A HEARTBEAT that shows the vehicle out of the companion's control (disarmed, in
    another mode, critical) ends the servo or the failsafe when it arrives, with the step's
    own transition, so no control setpoint follows its receipt (the step would only see it
    at the next setpoint period). Any other report changes nothing."""
    if machine.state not in (State.ENGAGED, State.FAILSAFE):
        return machine, []
    s = _Step(machine, Observation(
        t_s=report.t_s, armed=report.armed, in_control_mode=report.in_control_mode,
        mode_name=report.mode_name, system_critical=report.system_critical))
    left = _left_control(s.obs)
    if left is not None:
        _hand_back(s, left)
    return s.machine, s.actions


def setpoint_kind(machine: Machine, obs: Observation) -> SetpointKind:
    """What the setpoint stream carries in this state (dialect semantics, docs/WIRE.md §4.3).

    PX4 needs the stream from `ready` on, so the switch to OFFBOARD is accepted. ArduPilot
    must not see a setpoint outside GUIDED_NOGPS: in GUIDED it would end position hold.
    Ready in the air, the companion holds in closed loop (docs/SAFETY.md 13); without a
    valid local position it sends nothing in the control mode (`hold_unavailable`).
    """
    state = machine.state
    if state in (State.IDLE, State.WAITING_FOR_AUTOPILOT):
        return SetpointKind.NONE
    if obs.dialect == Dialect.ARDUPILOT and not obs.in_control_mode:
        return SetpointKind.NONE
    if state == State.ENGAGED:
        return SetpointKind.CONTROL
    if state == State.FAILSAFE:
        return SetpointKind.FAILSAFE_LEVEL
    if obs.landed is not False:
        return SetpointKind.NEUTRAL
    if obs.local_position is not None:
        return SetpointKind.HOLD
    return SetpointKind.NONE if obs.in_control_mode else SetpointKind.NEUTRAL


def hold_unavailable(machine: Machine, obs: Observation) -> str | None:
    """Why the companion does not hold the vehicle although it should (ready, in the air
    and in the control mode, without a valid local position): the autopilot's own behaviour
    without setpoints takes over (docs/SAFETY.md 13). None when it holds or need not."""
    if machine.state != State.READY or obs.landed is not False or not obs.in_control_mode:
        return None
    if obs.local_position is not None:
        return None
    then = ("ArduPilot levels and holds its altitude after GUID_TIMEOUT"
            if obs.dialect == Dialect.ARDUPILOT
            else "PX4 takes its offboard-loss action (COM_OBL_RC_ACT) after COM_OF_LOSS_T")
    return f"no valid local position to hold on: setpoints stopped, {then}"
