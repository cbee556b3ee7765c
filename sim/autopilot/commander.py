"""The commander: flight modes, arming, land detection, auto-disarm and failsafes (pure).

Like PX4's commander state machine: it holds `CommanderState` and each event (a mode
request, an arm or disarm command, a takeoff command, a GCS heartbeat, a physics step) moves
that state on, given the moment it happens at (`Now`: simulated time and ground truth). It
has no sockets and no clock of its own; what it wants said comes back as STATUSTEXT notices
(`take_notices`), which the facade queues in order.

PX4 parity follows docs/WIRE.md §2.5-2.7 (mode changes always accepted while disarmed, OFFBOARD
needs a setpoint stream older than 1 s at >= 2 Hz once armed, COM_OF_LOSS_T loss ->
COM_OBL_RC_ACT failsafe with STATUSTEXT, auto-disarm). The ArduPilot personality follows
docs/WIRE.md §3.3-3.4 (FAILED results, GUID_TIMEOUT, GCS failsafe).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot import failsafe as fs
from sim.autopilot.failsafe import FailsafeAction as Action
from sim.autopilot.failsafe import FailsafeCause as Cause
from sim.autopilot.geometry import yaw_from_quat
from sim.autopilot.mavconst import (
    ACCEPTED,
    ACTIVE,
    CRITICAL,
    EMERGENCY,
    FAILED,
    FLIGHT_TERMINATION,
    IN_AIR,
    INFO,
    LANDING_STATE,
    ON_GROUND,
    STANDBY,
    STATE_CRITICAL,
    TAKEOFF_STATE,
    TEMPORARILY_REJECTED,
    WARNING,
)
from sim.autopilot.params import ParamStore
from sim.autopilot.ports import Now, Truth
from sim.autopilot.setpoints import OffboardInput

RTL_MODES = ("rtl", "smart_rtl", "auto_rtl")
# RTL phases (CommanderState.rtl_phase)
RTL_CLIMB, RTL_RETURN, RTL_DESCEND = 0, 1, 2


@dataclass
class TakeoffPlan:
    """A climb in progress: from (xy, z0) at t0 to target_z, keeping yaw."""

    t0: float
    z0: float
    xy: np.ndarray
    target_z: float
    yaw: float


@dataclass(frozen=True)
class CommanderRules:
    """What the commander's decisions depend on besides its state (fixed for a run)."""

    dialect: Dialect
    position_available: bool
    prearm_failure: str | None
    offboard_min_stream_s: float
    home_alt_m: float
    home_ned: np.ndarray

    @property
    def px4(self) -> bool:
        return self.dialect == Dialect.PX4


@dataclass
class CommanderState:
    """Mode, arming, landing and failsafe state, and the active mode's progress."""

    mode: modes.ModeInfo
    hold_pos: np.ndarray
    armed: bool = False
    armed_at_s: float = 0.0
    airborne_since_arming: bool = False
    landed: bool = True
    landed_since_s: float = 0.0
    terminated: bool = False
    failsafe: Cause | None = None  # the active failsafe's cause
    pending_failsafe: tuple[float, Action] | None = None  # (due time, action)
    hold_yaw: float = 0.0
    takeoff: TakeoffPlan | None = None
    takeoff_height: float | None = None  # PX4 takeoff commanded while disarmed
    last_gcs_s: float | None = None
    gcs_lost: bool = False
    rtl_phase: int = RTL_CLIMB
    ap_angle_mode: bool = False  # ArduPilot GUIDED: an attitude target ended position hold
    ap_climb_int: float = 0.0  # ArduPilot altitude controller's integrator
    notices: list[tuple[int, str]] = field(default_factory=list)


class Commander:
    """Moves `CommanderState` on, one event at a time; returns MAV_RESULTs."""

    def __init__(self, rules: CommanderRules, params: ParamStore, offboard: OffboardInput,
                 counters: Counter[str]) -> None:
        self.rules = rules
        self.px4 = rules.px4
        self.params = params
        self.offboard = offboard
        self.counters = counters
        initial = "hold" if self.px4 else "stabilize"
        self.state = CommanderState(mode=modes.resolve(rules.dialect, initial),
                                    hold_pos=rules.home_ned.copy())

    def take_notices(self) -> list[tuple[int, str]]:
        """The (severity, text) STATUSTEXTs the last events produced, in order."""
        out, self.state.notices = self.state.notices, []
        return out

    def _say(self, severity: int, text: str) -> None:
        self.state.notices.append((severity, text))

    # --------------------------------------------------------------------- queries

    def stream_fresh(self, t_s: float) -> bool:
        """PX4 offboard availability: proof of life for > 1 s at >= 2 Hz, not stale."""
        return self.offboard.fresh(t_s, self.of_loss_t(), self.rules.offboard_min_stream_s)

    def of_loss_t(self) -> float:
        return self.params.get("COM_OF_LOSS_T") if self.px4 else self.params.get("GUID_TIMEOUT")

    def arming_refusal(self, now: Now) -> str | None:
        """Why the vehicle may not arm now (None: it may)."""
        st = self.state
        if self.rules.prearm_failure:
            return self.rules.prearm_failure
        if now.truth is not None and not st.landed:
            return "vehicle not landed"
        name = st.mode.name
        if self.px4:
            if name in ("land", "rtl"):
                return f"not possible in {px4_name(st.mode)}"
            if name == "offboard" and not self.stream_fresh(now.t_s):
                return "offboard signal lost"
        elif name in ("land",) + RTL_MODES:
            return "Mode not armable"
        if st.mode.needs_manual_control:
            return "manual control lost" if self.px4 else "RC not found"
        if st.mode.needs_position and not self.rules.position_available:
            return "no position estimate" if self.px4 else "Need Position Estimate"
        return None

    # ---------------------------------------------------------------- mode changes

    def _mode_available(self, info: modes.ModeInfo, t_s: float) -> str | None:
        """Why `info` cannot run now (None: it can)."""
        if info.needs_position and not self.rules.position_available:
            return "no position estimate"
        if info.needs_manual_control:
            return "no manual control"
        if self.px4 and info.name == "offboard" and not self.stream_fresh(t_s):
            return "no offboard signal"
        return None

    def request_mode(self, info: modes.ModeInfo | None, now: Now) -> int:
        """Apply a mode request; returns the MAV_RESULT."""
        if info is None:
            if self.px4:
                return ACCEPTED  # PX4 quirk: unknown main modes are accepted, no change
            self._say(WARNING, "Flight mode change failed")
            return FAILED
        if info.name == self.state.mode.name:
            return ACCEPTED  # re-selecting is idempotent (retransmissions)
        if self.px4:
            if info.name == "land" or not self.state.armed:
                self._enter(info, now)
                return ACCEPTED
            why = self._mode_available(info, now.t_s)
            if why:
                self._say(CRITICAL, f"Switching to {px4_name(info)} is currently not "
                                    "available")
                return TEMPORARILY_REJECTED
            self._enter(info, now)
            return ACCEPTED
        # ArduPilot: a mode's init refuses regardless of the arming state.
        if info.needs_position and not self.rules.position_available:
            self._say(WARNING, "Flight mode change failed: requires position")
            return FAILED
        self._enter(info, now)
        return ACCEPTED

    def _enter(self, info: modes.ModeInfo, now: Now) -> None:
        st = self.state
        previous = st.mode
        st.mode = info
        st.failsafe = None if previous.name != info.name else st.failsafe
        st.pending_failsafe = None
        st.takeoff = None if info.name != "takeoff" else st.takeoff
        st.rtl_phase = RTL_CLIMB
        st.ap_angle_mode = False
        st.ap_climb_int = 0.0
        self.capture_hold(now)
        if info.name != "takeoff":
            st.takeoff_height = None
        elif st.armed and st.takeoff is None:
            if st.landed:  # AUTO.TAKEOFF selected while armed on the floor: climb
                self._start_takeoff(self.params.get("MIS_TAKEOFF_ALT"), now)
            else:  # already flying: nothing to take off from, loiter here
                st.mode = modes.resolve(Dialect.PX4, "hold")
        if info.name == "land" and self.px4:  # (ArduPilot prints nothing here)
            self._say(INFO, "Landing at current position")

    def capture_hold(self, now: Now) -> None:
        capture_hold(self.state, now.truth)

    # ----------------------------------------------------------------------- arming

    def arm(self, force: bool, now: Now) -> int:
        st = self.state
        if st.armed:
            return ACCEPTED
        fail = FAILED if not self.px4 else TEMPORARILY_REJECTED
        if not force:
            why = self.arming_refusal(now)
            if why:
                prefix = "Arming denied: " if self.px4 else "PreArm: "
                self._say(CRITICAL, prefix + why)
                return fail
        st.armed = True
        st.armed_at_s = now.t_s
        st.airborne_since_arming = False
        st.landed_since_s = now.t_s
        st.terminated = False
        st.failsafe = None
        self.capture_hold(now)
        if st.mode.name == "takeoff":
            height = st.takeoff_height or self.params.get("MIS_TAKEOFF_ALT")
            self._start_takeoff(height, now)
        self._say(INFO, "Armed by external command" if self.px4 else "Arming motors")
        return ACCEPTED

    def disarm(self, force: bool, reason: str = "Disarmed by external command") -> int:
        if not self.state.armed:
            return ACCEPTED
        if not force and not self.state.landed:
            self._say(CRITICAL, "Disarming denied: not landed" if self.px4
                      else "Disarm: vehicle not landed")
            return TEMPORARILY_REJECTED if self.px4 else FAILED
        self._do_disarm(reason)
        return ACCEPTED

    def _do_disarm(self, reason: str) -> None:
        st = self.state
        st.armed = False
        st.takeoff = None
        st.failsafe = None
        st.pending_failsafe = None
        self._say(INFO, reason)
        if st.mode.name in ("land", "rtl", "mission") and self.px4:
            st.mode = modes.resolve(Dialect.PX4, "hold")  # PX4 returns to Hold after auto-disarm

    def terminate(self) -> None:
        """MAV_CMD_DO_FLIGHTTERMINATION: motors off at once, for good."""
        self.state.terminated = True
        self.state.armed = False
        self._say(EMERGENCY, "Flight termination active")

    # ---------------------------------------------------------------------- takeoff

    def _start_takeoff(self, height_m: float, now: Now) -> None:
        truth = now.truth
        pos = truth.position_ned if truth is not None else self.rules.home_ned
        yaw = yaw_from_quat(truth.quat_wxyz) if truth is not None else 0.0
        self.state.takeoff = TakeoffPlan(
            t0=now.t_s, z0=float(pos[2]), xy=np.array(pos[:2], dtype=float),
            target_z=float(self.rules.home_ned[2] - height_m), yaw=yaw)

    def takeoff_command(self, p7: float, now: Now) -> int:
        """MAV_CMD_NAV_TAKEOFF with param 7 (PX4: AMSL altitude, ArduPilot: height)."""
        st = self.state
        if not self.rules.position_available:
            self._say(CRITICAL, "Takeoff denied: no position estimate" if self.px4
                      else "Takeoff: Need Position Estimate")
            return TEMPORARILY_REJECTED if self.px4 else FAILED
        if self.px4:
            height = self.params.get("MIS_TAKEOFF_ALT")
            if math.isfinite(p7):
                rel = p7 - self.rules.home_alt_m
                # p7 is AMSL for PX4; a value below home is read as a height (MAVProxy's
                # `takeoff 3` sends 3) rather than refused.
                height = rel if rel >= 0.5 else (p7 if p7 >= 0.5 else height)
            height = min(max(height, 0.5), 100.0)
            if not st.landed and st.armed:
                return TEMPORARILY_REJECTED  # already flying
            self._enter(modes.resolve(Dialect.PX4, "takeoff"), now)
            if st.armed:
                self._start_takeoff(height, now)
            else:
                st.takeoff_height = height  # used when it arms in this mode
            return ACCEPTED
        # ArduPilot: armed, in GUIDED, on the ground; p7 = altitude above home in m
        if not st.armed or st.mode.name != "guided" or not st.landed:
            self._say(WARNING, "Takeoff: must be armed in GUIDED on the ground")
            return FAILED
        height = p7 if math.isfinite(p7) and 0.3 <= p7 <= 100.0 else None
        if height is None:
            return FAILED
        self._start_takeoff(height, now)
        return ACCEPTED

    def takeoff_reached(self) -> None:
        """The climb reached its height: hold there (PX4 COM_TAKEOFF_ACT 0: Hold)."""
        st = self.state
        to = st.takeoff
        st.takeoff = None
        st.hold_pos = np.array([to.xy[0], to.xy[1], to.target_z])
        st.hold_yaw = to.yaw
        st.airborne_since_arming = True
        if self.px4 and st.mode.name == "takeoff":
            st.mode = modes.resolve(Dialect.PX4, "hold")

    # --------------------------------------------------------------------- the step

    def step(self, now: Now, fc_landed: bool) -> None:
        """Land detection, failsafes and auto-disarm for the physics step starting now."""
        self._update_land_state(now, fc_landed)
        if self.state.armed:
            self._failsafe_checks(now)
            self._auto_disarm(now.t_s)

    def _update_land_state(self, now: Now, fc_landed: bool) -> None:
        st = self.state
        t_s, truth = now
        landed = bool(fc_landed)
        if st.takeoff is not None and t_s - st.takeoff.t0 < 1.0:
            landed = landed and truth.on_ground  # give the climb-out a moment
        if landed and not st.landed:
            st.landed_since_s = t_s
            if st.armed and self.px4:
                self._say(INFO, "Landing detected")
        if not landed and st.landed and st.armed:
            st.airborne_since_arming = True
            if self.px4:
                self._say(INFO, "Takeoff detected")
        st.landed = landed

    def _auto_disarm(self, t_s: float) -> None:
        st = self.state
        if not st.landed or st.takeoff is not None:
            return
        on_ground_s = t_s - max(st.landed_since_s, st.armed_at_s)
        if self.px4:
            if st.airborne_since_arming:
                limit = self.params.get("COM_DISARM_LAND")
                reason = "Disarmed by landing"
            else:
                limit = self.params.get("COM_DISARM_PRFLT")
                reason = "Disarmed by auto preflight disarming"
        else:
            limit = 1.0 if (st.mode.name == "land" and st.airborne_since_arming) else (
                self.params.get("DISARM_DELAY"))
            reason = "Disarming motors"
        if limit > 0 and on_ground_s > limit:
            self._do_disarm(reason)

    # -------------------------------------------------------------------- failsafes

    def gcs_heartbeat(self, t_s: float) -> None:
        """A ground station's HEARTBEAT: data-link liveness (COM_DL_LOSS_T / FS_GCS)."""
        st = self.state
        st.last_gcs_s = t_s
        if st.gcs_lost:
            st.gcs_lost = False
            self._say(INFO, "Data link regained" if self.px4 else "GCS OK")

    def _failsafe_checks(self, now: Now) -> None:
        st, t_s = self.state, now.t_s
        if (self.px4 and st.mode.name == "offboard" and st.failsafe is None
                and t_s - self.offboard.last_sp_s > self.params.get("COM_OF_LOSS_T")):
            self._offboard_lost(now)
        if st.pending_failsafe is not None and t_s >= st.pending_failsafe[0]:
            action = st.pending_failsafe[1]
            st.pending_failsafe = None
            self._failsafe_action(action, Cause.OFFBOARD, now)
        self._gcs_link_check(now)

    def _gcs_link_check(self, now: Now) -> None:
        """Ground-station link loss (PX4 NAV_DLL_ACT after COM_DL_LOSS_T, ArduPilot
        FS_GCS_ENABLE after 5 s): only once a GCS has been heard, only while flying."""
        st, t_s = self.state, now.t_s
        if st.last_gcs_s is None or st.gcs_lost or st.landed:
            return
        if self.px4:
            timeout = self.params.get("COM_DL_LOSS_T")
            action = fs.data_link_loss_action(True, self.params.get("NAV_DLL_ACT"))
        else:
            timeout = fs.AP_GCS_TIMEOUT_S
            action = fs.data_link_loss_action(False, self.params.get("FS_GCS_ENABLE"))
        if t_s - st.last_gcs_s <= timeout:
            return
        st.gcs_lost = True
        self.counters["gcs_link_loss"] += 1
        if action is None:
            self._say(WARNING, "Data link lost" if self.px4 else "GCS Failsafe: off")
            return
        action = fs.without_position(action, self.rules.position_available)
        self._say(CRITICAL, "Data link lost" if self.px4 else "GCS Failsafe")
        self._failsafe_action(action, Cause.GCS, now)

    def _offboard_lost(self, now: Now) -> None:
        t_s = now.t_s
        self.counters["offboard_loss"] += 1
        self._say(CRITICAL, "Offboard control lost")
        action = fs.offboard_loss_action(self.params.get("COM_OBL_RC_ACT"))
        # PX4 falls through to Land/Descend without a position
        action = fs.without_position(action, self.rules.position_available)
        delay = self.params.get("COM_FAIL_ACT_T")
        if action in (Action.RTL, Action.LAND) and delay > 0 and self.rules.position_available:
            self._switch_failsafe(Action.HOLD, f"Failsafe: holding, then {action} in {delay:g} s",
                                  Cause.OFFBOARD, now)
            self.state.pending_failsafe = (t_s + delay, action)
        else:
            self._failsafe_action(action, Cause.OFFBOARD, now)

    def _failsafe_action(self, action: Action, cause: Cause, now: Now) -> None:
        if action == Action.TERMINATE:
            self.state.terminated = True
            self.state.armed = False
            self.state.failsafe = cause
            self._say(EMERGENCY, "Failsafe: flight termination")
        elif action == Action.DISARM:
            self._do_disarm("Failsafe: disarming")
        else:
            label = fs.ACTION_LABELS[action]
            self._switch_failsafe(action, f"Failsafe activated: switching to {label}", cause,
                                  now)

    def _switch_failsafe(self, name: Action, text: str, cause: Cause, now: Now) -> None:
        self._enter(modes.resolve(self.rules.dialect, name), now)
        self.state.failsafe = cause
        if self.px4:  # ArduPilot has already said "GCS Failsafe"
            self._say(CRITICAL, text)


def landed_state(st: CommanderState) -> int:
    """MAV_LANDED_STATE of the commander's state."""
    if not st.armed or (st.landed and st.takeoff is None):
        return ON_GROUND
    if st.takeoff is not None:
        return TAKEOFF_STATE
    if st.mode.name == "land" or (st.mode.name in RTL_MODES and st.rtl_phase == RTL_DESCEND):
        return LANDING_STATE
    return IN_AIR


def system_status(st: CommanderState) -> int:
    """MAV_STATE of the commander's state."""
    if st.terminated:
        return FLIGHT_TERMINATION
    if not st.armed:
        return STANDBY
    return STATE_CRITICAL if st.failsafe else ACTIVE


def capture_hold(state: CommanderState, truth: Truth | None) -> None:
    """Hold where the vehicle is, facing where it faces."""
    if truth is not None:
        state.hold_pos = np.array(truth.position_ned, dtype=float)
        state.hold_yaw = yaw_from_quat(truth.quat_wxyz)


def px4_name(info: modes.ModeInfo) -> str:
    """A mode's name as PX4's STATUSTEXTs spell it."""
    return {"offboard": "Offboard", "hold": "Hold", "position": "Position",
            "altctl": "Altitude", "manual": "Manual", "stabilized": "Stabilized",
            "takeoff": "Takeoff", "land": "Land", "rtl": "Return", "mission": "Mission",
            "acro": "Acro"}.get(info.name, info.label)
