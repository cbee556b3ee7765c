"""The autopilot emulation: modes, arming, failsafes, commands, parameters, telemetry.

A pure state machine with no sockets and no clock of its own: the runner feeds it the
simulated time, the ground truth and the IMU (`observe`), the messages it received
(`handle`) and asks it once per physics step to drive the flight controller (`step`) and
for the telemetry that fell due on each link (`telemetry_due`). Everything it wants sent
comes back as `Outgoing(msg, link)` where `link=None` means every link.

PX4 parity follows MAVLINK.md 2.5-2.7 (mode changes always accepted while disarmed, OFFBOARD
needs a setpoint stream older than 1 s at >= 2 Hz once armed, COM_OF_LOSS_T loss ->
COM_OBL_RC_ACT failsafe with STATUSTEXT, auto-disarm). The ArduPilot personality follows
MAVLINK.md 3.3-3.4 (FAILED results, GUIDED_NOGPS thrust semantics, GUID_TIMEOUT).

Offboard setpoints: SET_ATTITUDE_TARGET (the companion's; type_mask honoured, bit 32 read
from the thrust_body extension) and SET_POSITION_TARGET_LOCAL_NED (position or velocity, for
MAVSDK-style scripts).

The autopilot may use ground truth for its own position hold and takeoff (as if it had GPS);
with `position_available=False` (`--no-position`) the modes that need a position refuse.
"""

from __future__ import annotations

import math
import struct
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import modes
from sim.autopilot import telemetry as tel
from sim.autopilot.geometry import cos_tilt, euler_from_quat, quat_from_euler, yaw_from_quat
from sim.autopilot.params import ParamStore

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
EMERGENCY, ALERT, CRITICAL, ERROR, WARNING, NOTICE, INFO = 0, 1, 2, 3, 4, 5, 6
# MAV_LANDED_STATE
ON_GROUND, IN_AIR, TAKEOFF_STATE, LANDING_STATE = 1, 2, 3, 4
# MAV_STATE
STANDBY, ACTIVE, STATE_CRITICAL, FLIGHT_TERMINATION = 3, 4, 5, 8

# MAV_CMD ids the stand-in knows
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_FLIGHTTERMINATION = 185
CMD_DO_LAND_START = 189
CMD_DO_REPOSITION = 192
CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_PROTOCOL_VERSION = 519
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

PROTOCOL_VERSION_ID = 300  # not in pymavlink 2.4.50: sim.mavlink_io.extra_dialect
PX4_FORCE = 21196
AP_FORCE_ARM = 2989

# SET_ATTITUDE_TARGET type_mask bits
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
THRUST_BODY_SET, THROTTLE_IGNORE, ATTITUDE_IGNORE = 32, 64, 128

PX4_CAPABILITIES = 58575  # MAVLINK.md 2.4 without FTP (not implemented)
AP_CAPABILITIES = 195021  # MAVLINK.md 3.6 without FTP
PX4_SW_VERSION = (1 << 24) | (15 << 16) | (4 << 8) | 255  # v1.15.4 official
AP_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255  # 4.5.7 official
CUSTOM_VERSION = list(b"1bvs51m0")  # 8 bytes, a made-up hash prefix

# SYS_STATUS sensor bits (MAVLINK.md 2.4)
_SENSORS_BASE = (0x1 | 0x2 | 0x4 | 0x8 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x8000 | 0x100000
                 | 0x200000 | 0x2000000)
_SENSOR_GPS = 0x20 | 0x4000
_SENSOR_PREARM = 0x10000000

MAX_STATUSTEXT = 50


@dataclass
class Outgoing:
    msg: mavlink.MAVLink_message
    link: int | None  # None: every link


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
class AutopilotSettings:
    dialect: str = "px4"
    sysid: int = 1
    position_available: bool = True
    hover_thrust: float = 0.5
    mav_type: int = 2
    param_overrides: dict[str, float] = field(default_factory=dict)
    ap_streams: str = "mavproxy"
    prearm_failure: str | None = None  # fault: a pre-arm check that fails, with this text
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    rate_overrides_hz: dict[str, dict[int, float]] = field(default_factory=dict)
    # wire faults for client tests (MAVLINK.md 6.4)
    no_ack_commands: frozenset[int] = frozenset()
    forced_results: dict[int, int] = field(default_factory=dict)
    ack_wrong_target: bool = False
    offboard_min_stream_s: float = 1.0
    silent_ftp: bool = False


class Autopilot:
    """Mode/arming state machine, command and parameter handling, telemetry builder."""

    COMPID = 1

    def __init__(self, settings: AutopilotSettings, flight_controller, home_ned=(0.0, 0.0, 0.0)):
        self.s = settings
        self.dialect: modes.Dialect = modes.check_dialect(settings.dialect)
        self.px4 = self.dialect == "px4"
        self.sysid = int(settings.sysid)
        self.fc = flight_controller
        overrides = dict(settings.param_overrides)
        if self.px4 and "MAV_TYPE" not in overrides:
            overrides["MAV_TYPE"] = settings.mav_type  # the configured airframe type
        self.params = ParamStore.for_dialect(
            self.dialect, settings.hover_thrust, self.sysid, overrides)
        self.home_ned = np.array(home_ned, dtype=float)
        self.counters: Counter[str] = Counter()
        self.t_s = 0.0
        self.truth = None
        self.imu = None
        self.armed = False
        self.armed_at_s = 0.0
        self.airborne_since_arming = False
        self.landed = True
        self.landed_since_s = 0.0
        self.terminated = False
        self.failsafe: str | None = None
        self._pending_failsafe: tuple[float, str] | None = None
        initial = "hold" if self.px4 else "stabilize"
        self.mode: modes.ModeInfo = modes.resolve(self.dialect, initial)
        self.setpoint: Setpoint | None = None
        self.local_setpoint: LocalSetpoint | None = None
        self._stream_start_s: float | None = None
        self._last_sp_s = -math.inf
        self._hold_pos = self.home_ned.copy()
        self._hold_yaw = 0.0
        self._hold_source: np.ndarray | None = None
        self._hold_tuple: tuple[float, ...] = ()
        self._takeoff: dict | None = None
        self._takeoff_height: float | None = None
        self._last_gcs_s: float | None = None
        self._gcs_lost = False
        self._rtl_phase = 0
        self._ap_angle_mode = False  # GUIDED: an attitude target ended position hold
        self._ap_climb_int = 0.0
        self._last_step_s = 0.0
        self._outbox: list[Outgoing] = []
        self._text_id = 0
        self._battery_dt = 0.0
        self._t_cached, self._t_us = 0.0, 0
        self._kin_cache: _Kinematics | None = None
        lat0 = math.radians(settings.home_lat_deg)
        # flat-earth degrees per metre north and east of home (GPS-like messages)
        self._deg_per_m = (math.degrees(1.0 / 6378137.0),
                           math.degrees(1.0 / (6378137.0 * math.cos(lat0))))
        self.battery = tel.BatteryModel()
        self.links: dict[int, tel.StreamTable] = {}
        self._builder_map = self._builders()
        self._supported = frozenset(self._builder_map)
        self._boot_wall = time.time()
        self.lockstep_clock = False  # True: SYSTEM_TIME reports no wall clock
        self.imu_source = None  # callable -> ImuSample, sampled when HIGHRES_IMU is built

    # ------------------------------------------------------------------------ plumbing

    def add_link(self, link_id: int, profile: str) -> None:
        """Register a link; `profile` is "onboard" (API) or "normal" (GCS)."""
        defaults = tel.PX4_RATES_HZ[profile] if self.px4 else tel.ap_rates(self.s.ap_streams)
        defaults = {**defaults, **self.s.rate_overrides_hz.get(profile, {})}
        if not self.s.position_available:
            defaults = {m: r for m, r in defaults.items() if m not in tel.POSITION_MESSAGES}
        self.links[link_id] = tel.StreamTable(defaults, self._supported)

    @property
    def has_outbox(self) -> bool:
        """Whether anything waits in the outbox (checked every physics step)."""
        return bool(self._outbox)

    def take_outbox(self) -> list[Outgoing]:
        out, self._outbox = self._outbox, []
        return out

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for every link (and count it)."""
        self.counters["statustext"] += 1
        data = text.encode("ascii", "replace")[:4 * MAX_STATUSTEXT]
        if len(data) <= MAX_STATUSTEXT:
            self._outbox.append(Outgoing(mavlink.MAVLink_statustext_message(severity, data),
                                         None))
            return
        # MAVLink 2 chunking: same id, chunk_seq 0.., the last chunk shorter than 50 bytes
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + MAX_STATUSTEXT] for i in range(0, len(data), MAX_STATUSTEXT)]
        if len(chunks[-1]) == MAX_STATUSTEXT:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._outbox.append(Outgoing(mavlink.MAVLink_statustext_message(
                severity, chunk, self._text_id, seq), None))

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.t_s * 1000.0))

    @property
    def time_usec(self) -> int:
        if self._t_cached != self.t_s:  # once per step, not once per message
            self._t_cached = self.t_s
            self._t_us = int(round(self.t_s * 1e6))
        return self._t_us

    def observe(self, t_s: float, truth, imu=None) -> None:
        """Latest simulated time, ground truth and IMU sample."""
        self.t_s = float(t_s)
        self.truth = truth
        if imu is not None:
            self.imu = imu

    # --------------------------------------------------------------------------- state

    @property
    def landed_state(self) -> int:
        if not self.armed or (self.landed and not self._climbing_out()):
            return ON_GROUND
        if self._takeoff is not None:
            return TAKEOFF_STATE
        if self.mode.name == "land" or (self.mode.name in ("rtl", "smart_rtl", "auto_rtl")
                                        and self._rtl_phase == 2):
            return LANDING_STATE
        return IN_AIR

    def _motor_mean(self) -> float:
        kin = self._kin()
        if kin is None or not kin.motor:
            return 0.0
        return sum(kin.motor) / len(kin.motor)

    def _kin(self) -> _Kinematics | None:
        """The truth's numbers as plain floats, worked out once per physics step: several
        messages a step read the same attitude, position and Euler angles."""
        truth = self.truth
        if truth is None:
            return None
        kin = self._kin_cache
        if kin is None or kin.truth is not truth:
            kin = _Kinematics(truth)
            # only an immutable TruthState may be reused (a test's stand-in may change)
            self._kin_cache = kin if hasattr(truth, "floats") else None
        return kin

    def _climbing_out(self) -> bool:
        return self._takeoff is not None

    @property
    def system_status(self) -> int:
        if self.terminated:
            return FLIGHT_TERMINATION
        if not self.armed:
            return STANDBY
        return STATE_CRITICAL if self.failsafe else ACTIVE

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        base = self.mode.base_mode(self.armed)
        if self.px4 and self.mode.name == "offboard" and self.setpoint is not None and (
                self.setpoint.type_mask & ATTITUDE_IGNORE):
            base = 1 | (128 if self.armed else 0)  # body-rate offboard (MAVLINK.md 2.1)
        autopilot = modes.MAV_AUTOPILOT_PX4 if self.px4 else modes.MAV_AUTOPILOT_ARDUPILOTMEGA
        return mavlink.MAVLink_heartbeat_message(
            self.s.mav_type, autopilot, base, self.mode.custom_mode, self.system_status, 3)

    def stream_fresh(self) -> bool:
        """PX4 offboard availability: proof of life for > 1 s at >= 2 Hz, not stale."""
        if self._stream_start_s is None:
            return False
        age = self.t_s - self._last_sp_s
        return age <= min(0.5, self._of_loss_t()) and (
            self.t_s - self._stream_start_s >= self.s.offboard_min_stream_s)

    def _of_loss_t(self) -> float:
        return self.params.get("COM_OF_LOSS_T") if self.px4 else self.params.get("GUID_TIMEOUT")

    # ------------------------------------------------------------------- mode changes

    def _mode_available(self, info: modes.ModeInfo) -> str | None:
        """Why `info` cannot run now (None: it can)."""
        if info.needs_position and not self.s.position_available:
            return "no position estimate"
        if info.needs_manual_control:
            return "no manual control"
        if self.px4 and info.name == "offboard" and not self.stream_fresh():
            return "no offboard signal"
        return None

    def request_mode(self, info: modes.ModeInfo | None, source: str = "command") -> int:
        """Apply a mode request; returns the MAV_RESULT."""
        if info is None:
            if self.px4:
                return ACCEPTED  # PX4 quirk: unknown main modes are accepted, no change
            self.statustext(WARNING, "Flight mode change failed")
            return FAILED
        if info.name == self.mode.name:
            return ACCEPTED  # re-selecting is idempotent (retransmissions)
        if self.px4:
            if info.name == "land" or not self.armed:
                self._enter(info)
                return ACCEPTED
            why = self._mode_available(info)
            if why:
                self.statustext(CRITICAL, f"Switching to {_px4_name(info)} is currently not "
                                          "available")
                return TEMPORARILY_REJECTED
            self._enter(info)
            return ACCEPTED
        # ArduPilot: a mode's init refuses regardless of the arming state.
        why = self._ap_mode_refusal(info)
        if why:
            self.statustext(WARNING, f"Flight mode change failed: {why}")
            return FAILED
        self._enter(info)
        return ACCEPTED

    def _ap_mode_refusal(self, info: modes.ModeInfo) -> str | None:
        if info.needs_position and not self.s.position_available:
            return "requires position"
        return None

    def _enter(self, info: modes.ModeInfo) -> None:
        previous = self.mode
        self.mode = info
        self.failsafe = None if previous.name != info.name else self.failsafe
        self._pending_failsafe = None
        self._takeoff = None if info.name != "takeoff" else self._takeoff
        self._rtl_phase = 0
        self._ap_angle_mode = False
        self._ap_climb_int = 0.0
        self._capture_hold()
        if info.name != "takeoff":
            self._takeoff_height = None
        elif self.armed and self._takeoff is None:
            if self.landed:  # AUTO.TAKEOFF selected while armed on the floor: climb
                self._start_takeoff(self.params.get("MIS_TAKEOFF_ALT"))
            else:  # already flying: nothing to take off from, loiter here
                self.mode = modes.resolve("px4", "hold")
        if info.name == "land" and self.px4:  # (ArduPilot prints nothing here)
            self.statustext(INFO, "Landing at current position")

    def _capture_hold(self) -> None:
        if self.truth is not None:
            self._hold_pos = np.array(self.truth.position_ned, dtype=float)
            self._hold_yaw = yaw_from_quat(self.truth.quat_wxyz)

    # ------------------------------------------------------------------------- arming

    def arm(self, force: bool) -> int:
        if self.armed:
            return ACCEPTED
        fail = FAILED if not self.px4 else TEMPORARILY_REJECTED
        if not force:
            why = self._arming_refusal()
            if why:
                prefix = "Arming denied: " if self.px4 else "PreArm: "
                self.statustext(CRITICAL, prefix + why)
                return fail
        self.armed = True
        self.armed_at_s = self.t_s
        self.airborne_since_arming = False
        self.landed_since_s = self.t_s
        self.terminated = False
        self.failsafe = None
        self._capture_hold()
        if self.mode.name == "takeoff":
            height = self._takeoff_height or self.params.get("MIS_TAKEOFF_ALT")
            self._start_takeoff(height)
        self.statustext(INFO, "Armed by external command" if self.px4 else "Arming motors")
        return ACCEPTED

    def _arming_refusal(self) -> str | None:
        if self.s.prearm_failure:
            return self.s.prearm_failure
        if self.truth is not None and not self.landed:
            return "vehicle not landed"
        name = self.mode.name
        if self.px4:
            if name in ("land", "rtl"):
                return f"not possible in {_px4_name(self.mode)}"
            if name == "offboard" and not self.stream_fresh():
                return "offboard signal lost"
        elif name in ("land", "rtl", "smart_rtl", "auto_rtl"):
            return "Mode not armable"
        if self.mode.needs_manual_control:
            return "manual control lost" if self.px4 else "RC not found"
        if self.mode.needs_position and not self.s.position_available:
            return "no position estimate" if self.px4 else "Need Position Estimate"
        return None

    def disarm(self, force: bool, reason: str = "Disarmed by external command") -> int:
        if not self.armed:
            return ACCEPTED
        if not force and not self.landed:
            self.statustext(CRITICAL, "Disarming denied: not landed" if self.px4
                            else "Disarm: vehicle not landed")
            return TEMPORARILY_REJECTED if self.px4 else FAILED
        self._do_disarm(reason)
        return ACCEPTED

    def _do_disarm(self, reason: str) -> None:
        self.armed = False
        self._takeoff = None
        self.failsafe = None
        self._pending_failsafe = None
        self.statustext(INFO, reason)
        if self.mode.name in ("land", "rtl", "mission") and self.px4:
            self.mode = modes.resolve("px4", "hold")  # PX4 returns to Hold after auto-disarm

    # ------------------------------------------------------------------- takeoff etc.

    def _start_takeoff(self, height_m: float) -> None:
        pos = (self.truth.position_ned if self.truth is not None else self.home_ned)
        yaw = yaw_from_quat(self.truth.quat_wxyz) if self.truth is not None else 0.0
        self._takeoff = {
            "t0": self.t_s, "z0": float(pos[2]), "xy": np.array(pos[:2], dtype=float),
            "target_z": float(self.home_ned[2] - height_m), "yaw": yaw,
        }

    def takeoff_command(self, p7: float) -> int:
        if not self.s.position_available:
            self.statustext(CRITICAL, "Takeoff denied: no position estimate" if self.px4
                            else "Takeoff: Need Position Estimate")
            return TEMPORARILY_REJECTED if self.px4 else FAILED
        if self.px4:
            height = self.params.get("MIS_TAKEOFF_ALT")
            if math.isfinite(p7):
                rel = p7 - self.s.home_alt_m
                # p7 is AMSL for PX4; a value below home is read as a height (MAVProxy's
                # `takeoff 3` sends 3) rather than refused.
                height = rel if rel >= 0.5 else (p7 if p7 >= 0.5 else height)
            height = min(max(height, 0.5), 100.0)
            if not self.landed and self.armed:
                return TEMPORARILY_REJECTED  # already flying
            self._enter(modes.resolve("px4", "takeoff"))
            if self.armed:
                self._start_takeoff(height)
            else:
                self._takeoff_height = height  # used when it arms in this mode
            return ACCEPTED
        # ArduPilot: armed, in GUIDED, on the ground; p7 = altitude above home in m
        if not self.armed or self.mode.name != "guided" or not self.landed:
            self.statustext(WARNING, "Takeoff: must be armed in GUIDED on the ground")
            return FAILED
        height = p7 if math.isfinite(p7) and 0.3 <= p7 <= 100.0 else None
        if height is None:
            return FAILED
        self._start_takeoff(height)
        return ACCEPTED

    # --------------------------------------------------------------------- the step

    def step(self, t_s: float, truth) -> None:
        """Mode logic and flight-controller setpoints for the physics step starting at t_s."""
        dt = max(0.0, t_s - self._last_step_s)
        self._last_step_s = t_s
        self.t_s = t_s
        self.truth = truth
        self._update_land_state(truth)
        self._battery_dt += dt
        if self._battery_dt >= 0.1:  # 10 Hz is plenty for a battery
            self.battery.update(self._battery_dt, self._motor_mean())
            self._battery_dt = 0.0
        if self.armed:
            self._failsafe_checks()
            self._auto_disarm()
        self._drive(dt)

    def _update_land_state(self, truth) -> None:
        fc_landed = getattr(self.fc, "landed", None)
        landed = bool(truth.on_ground) if fc_landed is None else bool(fc_landed)
        if self._takeoff is not None and self.t_s - self._takeoff["t0"] < 1.0:
            landed = landed and truth.on_ground  # give the climb-out a moment
        if landed and not self.landed:
            self.landed_since_s = self.t_s
            if self.armed and self.px4:
                self.statustext(INFO, "Landing detected")
        if not landed and self.landed and self.armed:
            self.airborne_since_arming = True
            if self.px4:
                self.statustext(INFO, "Takeoff detected")
        self.landed = landed

    def _auto_disarm(self) -> None:
        if not self.landed or self._takeoff is not None:
            return
        on_ground_s = self.t_s - max(self.landed_since_s, self.armed_at_s)
        if self.px4:
            if self.airborne_since_arming:
                limit = self.params.get("COM_DISARM_LAND")
                reason = "Disarmed by landing"
            else:
                limit = self.params.get("COM_DISARM_PRFLT")
                reason = "Disarmed by auto preflight disarming"
        else:
            limit = 1.0 if (self.mode.name == "land" and self.airborne_since_arming) else (
                self.params.get("DISARM_DELAY"))
            reason = "Disarming motors"
        if limit > 0 and on_ground_s > limit:
            self._do_disarm(reason)

    def _failsafe_checks(self) -> None:
        if (self.px4 and self.mode.name == "offboard" and self.failsafe is None
                and self.t_s - self._last_sp_s > self.params.get("COM_OF_LOSS_T")):
            self._offboard_lost()
        if self._pending_failsafe is not None and self.t_s >= self._pending_failsafe[0]:
            action = self._pending_failsafe[1]
            self._pending_failsafe = None
            self._failsafe_action(action)
        self._gcs_link_check()

    def _gcs_link_check(self) -> None:
        """Ground-station link loss (PX4 NAV_DLL_ACT after COM_DL_LOSS_T, ArduPilot
        FS_GCS_ENABLE after 5 s): only once a GCS has been heard, only while flying."""
        if self._last_gcs_s is None or self._gcs_lost or self.landed:
            return
        if self.px4:
            timeout, act = self.params.get("COM_DL_LOSS_T"), int(self.params.get("NAV_DLL_ACT"))
            action = {1: "hold", 2: "rtl", 3: "land", 5: "terminate"}.get(act)
        else:
            timeout, act = 5.0, int(self.params.get("FS_GCS_ENABLE"))
            action = {1: "rtl", 2: "rtl", 3: "rtl", 4: "land", 5: "land", 6: "rtl",
                      7: "land"}.get(act)
        if self.t_s - self._last_gcs_s <= timeout:
            return
        self._gcs_lost = True
        self.counters["gcs_link_loss"] += 1
        if action is None:
            self.statustext(WARNING, "Data link lost" if self.px4 else "GCS Failsafe: off")
            return
        if action in ("hold", "rtl") and not self.s.position_available:
            action = "land"
        self.statustext(CRITICAL, "Data link lost" if self.px4 else "GCS Failsafe")
        self._failsafe_action(action, "gcs")

    def _offboard_lost(self) -> None:
        self.counters["offboard_loss"] += 1
        self.statustext(CRITICAL, "Offboard control lost")
        action = {0: "hold", 1: "hold", 2: "hold", 3: "rtl", 4: "land", 5: "hold",
                  6: "terminate", 7: "disarm"}.get(int(self.params.get("COM_OBL_RC_ACT")),
                                                   "hold")
        if action in ("hold", "rtl") and not self.s.position_available:
            action = "land"  # PX4 falls through to Land/Descend without a position
        delay = self.params.get("COM_FAIL_ACT_T")
        if action in ("rtl", "land") and delay > 0 and self.s.position_available:
            self._switch_failsafe("hold", f"Failsafe: holding, then {action} in {delay:g} s")
            self._pending_failsafe = (self.t_s + delay, action)
        else:
            self._failsafe_action(action)

    def _failsafe_action(self, action: str, reason: str = "offboard") -> None:
        if action == "terminate":
            self.terminated = True
            self.armed = False
            self.failsafe = reason
            self.statustext(EMERGENCY, "Failsafe: flight termination")
        elif action == "disarm":
            self._do_disarm("Failsafe: disarming")
        else:
            label = {"hold": "Hold", "rtl": "Return", "land": "Land"}[action]
            self._switch_failsafe(action, f"Failsafe activated: switching to {label}",
                                  reason)

    def _switch_failsafe(self, name: str, text: str, reason: str = "offboard") -> None:
        self._enter(modes.resolve(self.dialect, name))
        self.failsafe = reason
        if self.px4:  # ArduPilot has already said "GCS Failsafe"
            self.statustext(CRITICAL, text)

    # ------------------------------------------------------------ flight controller

    def _drive(self, dt: float) -> None:
        fc = self.fc
        if not self.armed:
            fc.idle()
            return
        name = self.mode.name
        if self._takeoff is not None:
            self._drive_takeoff()
            return
        if name == "land":
            fc.land(self._land_speed())
            return
        if name in ("rtl", "smart_rtl", "auto_rtl"):
            self._drive_rtl()
            return
        if self.px4 and name == "offboard":
            self._drive_px4_offboard()
            return
        if not self.px4 and (name == "guided_nogps" or (name == "guided" and
                                                         self._ap_angle_mode)):
            self._drive_ap_attitude(dt)
            return
        if self.landed and not self.airborne_since_arming:
            fc.idle()  # armed on the floor in a hold mode: spin at idle
            return
        if self.mode.needs_manual_control and name not in ("position", "poshold"):
            # no pilot: keep wings level and hold height (never happens without RC)
            self._level_hold_altitude(dt)
            return
        fc.position_setpoint(self._hold_floats(), self._hold_yaw)

    def _hold_floats(self) -> tuple[float, ...]:
        """The hold position as a tuple, converted once per new hold (`_hold_pos` is only
        ever replaced, never changed in place): the flight controller skips re-checking an
        unchanged tuple setpoint."""
        if self._hold_source is not self._hold_pos:
            self._hold_source = self._hold_pos
            self._hold_tuple = tuple(float(v) for v in self._hold_pos)
        return self._hold_tuple

    def _land_speed(self) -> float:
        if self.px4:
            return self.params.get("MPC_LAND_SPEED")
        return self.params.get("LAND_SPEED") / 100.0

    def _drive_takeoff(self) -> None:
        to = self._takeoff
        speed = self.params.get("MPC_TKO_SPEED") if self.px4 else (
            self.params.get("WPNAV_SPEED_UP") / 100.0)
        z_sp = max(to["target_z"], to["z0"] - speed * (self.t_s - to["t0"]))
        target = np.array([to["xy"][0], to["xy"][1], z_sp])
        self.fc.position_setpoint(target, to["yaw"])
        z = float(self.truth.position_ned[2]) if self.truth is not None else z_sp
        if z <= to["target_z"] + 0.15:
            self._takeoff = None
            self._hold_pos = np.array([to["xy"][0], to["xy"][1], to["target_z"]])
            self._hold_yaw = to["yaw"]
            self.airborne_since_arming = True
            if self.px4 and self.mode.name == "takeoff":
                self.mode = modes.resolve("px4", "hold")  # COM_TAKEOFF_ACT 0: Hold

    def _drive_rtl(self) -> None:
        pos = np.asarray(self.truth.position_ned, dtype=float)
        rtl_alt = (self.params.get("RTL_RETURN_ALT") if self.px4
                   else self.params.get("RTL_ALT") / 100.0)
        return_z = min(float(self._hold_pos[2]), float(self.home_ned[2] - rtl_alt))
        if self._rtl_phase == 0:  # climb
            self.fc.position_setpoint(np.array([self._hold_pos[0], self._hold_pos[1],
                                                return_z]), self._hold_yaw)
            if pos[2] <= return_z + 0.3:
                self._rtl_phase = 1
        elif self._rtl_phase == 1:  # fly home
            target = np.array([self.home_ned[0], self.home_ned[1], return_z])
            self.fc.position_setpoint(target, self._hold_yaw)
            if np.linalg.norm(pos[:2] - self.home_ned[:2]) < 0.3:
                self._rtl_phase = 2
        else:
            self.fc.land(self._land_speed())

    def _drive_px4_offboard(self) -> None:
        if self.local_setpoint is not None:
            self._drive_local_setpoint()
            return
        sp = self.setpoint
        if sp is None:  # selected while disarmed, before any setpoint: stay put
            if self.landed:
                self.fc.idle()
            else:
                self.fc.position_setpoint(self._hold_pos, self._hold_yaw)
            return
        mask = sp.type_mask
        rates = sp.rates.copy()
        if mask & IGNORE_ROLL_RATE:
            rates[0] = 0.0
        if mask & IGNORE_PITCH_RATE:
            rates[1] = 0.0
        if mask & IGNORE_YAW_RATE:
            rates[2] = 0.0
        ignore_rates = (mask & 7) == 7
        self.fc.attitude_setpoint(
            sp.q, sp.thrust, body_rates=rates, ignore_attitude=bool(mask & ATTITUDE_IGNORE),
            ignore_rates=ignore_rates, ignore_thrust=bool(mask & THROTTLE_IGNORE))

    def _ap_guid_option_thrust(self) -> bool:
        return bool(int(self.params.get("GUID_OPTIONS")) & 8)

    def _boost(self, throttle: float) -> float:
        """ArduPilot angle boost: throttle / cos(tilt), faded out when nearly inverted."""
        if int(self.params.get("ATC_ANGLE_BOOST")) == 0 or self.truth is None:
            return throttle
        c = cos_tilt(self.truth.quat_wxyz)
        inverted_factor = min(max(10.0 * c, 0.0), 1.0)
        return throttle * inverted_factor / min(max(c, 0.1), 1.0)

    def _climb_rate_throttle(self, climb_m_s: float, dt: float) -> float:
        """ArduPilot's altitude controller: climb-rate demand -> throttle (before boost)."""
        vz_up = -float(self.truth.velocity_ned[2]) if self.truth is not None else 0.0
        err = climb_m_s - vz_up
        self._ap_climb_int = min(max(self._ap_climb_int + err * dt, -2.0), 2.0)
        accel = 3.0 * err + 1.0 * self._ap_climb_int
        hover = self.params.get("MOT_THST_HOVER")
        return min(max(hover * (1.0 + accel / 9.80665), 0.0), 1.0)

    def _level_hold_altitude(self, dt: float) -> None:
        yaw = self._hold_yaw
        q = quat_from_euler(0.0, 0.0, yaw)
        throttle = self._boost(self._climb_rate_throttle(0.0, dt))
        self.fc.attitude_setpoint(q, throttle)

    def _drive_ap_attitude(self, dt: float) -> None:
        if self.local_setpoint is not None and self.mode.name == "guided":
            self._drive_local_setpoint()
            return
        sp = self.setpoint
        timed_out = sp is None or self.t_s - sp.t_s > self.params.get("GUID_TIMEOUT")
        if timed_out or (sp.type_mask & THROTTLE_IGNORE):
            # GUID_TIMEOUT: level the vehicle, zero rates, hold altitude
            if self.landed and not self.airborne_since_arming:
                self.fc.idle()
                return
            self._level_hold_altitude(dt)
            return
        if self._ap_guid_option_thrust():
            throttle = min(max(sp.thrust, 0.0), 1.0)
        else:
            t = min(max(sp.thrust, 0.0), 1.0)
            if t >= 0.5:
                climb = (t - 0.5) * 2.0 * self.params.get("WPNAV_SPEED_UP") / 100.0
            else:
                climb = -(0.5 - t) * 2.0 * self.params.get("WPNAV_SPEED_DN") / 100.0
            if self.landed and climb <= 0.0 and not self.airborne_since_arming:
                self.fc.idle()
                return
            throttle = self._climb_rate_throttle(climb, dt)
        throttle = self._boost(throttle)
        rates_only = bool(sp.type_mask & ATTITUDE_IGNORE)
        use_rates = (sp.type_mask & 7) == 0
        self.fc.attitude_setpoint(sp.q, throttle, body_rates=sp.rates.copy(),
                                  ignore_attitude=rates_only,
                                  ignore_rates=not (use_rates or rates_only))

    # ---------------------------------------------------------------- incoming messages

    def handle(self, msg, link: int) -> None:
        """Handle one message received on `link` (replies go to the outbox)."""
        mtype = msg.get_type()
        if msg.get_srcSystem() == 0:
            self.counters["invalid_source"] += 1
            return
        handler = _HANDLERS.get(mtype)
        if handler is None:
            self.counters["unhandled"] += 1
            return
        try:
            handler(self, msg, link)
        except (ValueError, OverflowError, TypeError) as exc:
            # absurd field values: count and ignore, never crash
            self.counters["bad_values"] += 1
            self.counters[f"bad_{mtype}"] += 1
            del exc

    def addressed_to_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.COMPID)

    def _reply(self, msg, link: int, reply) -> None:
        self._outbox.append(Outgoing(reply, link))

    def _ack(self, msg, link: int, command: int, result: int) -> None:
        self.counters[f"ack_{result}"] += 1
        target = (99, 99) if self.s.ack_wrong_target else (msg.get_srcSystem(),
                                                            msg.get_srcComponent())
        ack = mavlink.MAVLink_command_ack_message(command, result, 0, 0, *target)
        self._reply(msg, link, ack)

    def _on_heartbeat(self, msg, link: int) -> None:
        self.counters["peer_heartbeats"] += 1
        if msg.type == 6:  # MAV_TYPE_GCS: data-link liveness (COM_DL_LOSS_T / FS_GCS)
            self._last_gcs_s = self.t_s
            if self._gcs_lost:
                self._gcs_lost = False
                self.statustext(INFO, "Data link regained" if self.px4 else "GCS OK")

    def _on_set_mode(self, msg, link: int) -> None:
        if msg.target_system not in (0, self.sysid):
            return
        if self.px4:
            if not msg.base_mode & modes.MODE_FLAG_CUSTOM_MODE_ENABLED:
                info = modes.from_set_mode_command("px4", msg.base_mode, math.nan, math.nan)
            else:
                info = modes.from_custom_mode("px4", msg.custom_mode)
            result = self._px4_mode_result(info, msg.custom_mode)
            self._ack(msg, link, CMD_DO_SET_MODE, result)
        else:
            info = modes.from_custom_mode("ardupilot", msg.custom_mode)
            result = self.request_mode(info) if info else UNSUPPORTED
            self._ack(msg, link, 11, result)

    def _px4_mode_result(self, info: modes.ModeInfo | None, custom_mode: int) -> int:
        main, sub = modes.px4_decode(custom_mode)
        if info is None and main == modes.PX4_MAIN_AUTO:
            self.statustext(CRITICAL, "Unsupported auto mode")
            return TEMPORARILY_REJECTED
        return self.request_mode(info)

    def _on_set_attitude_target(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        q = np.array(msg.q, dtype=float)
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
        thrust = float(msg.thrust)
        mask = int(msg.type_mask)
        norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(rates)) and math.isfinite(thrust)):
            self.counters["bad_setpoint"] += 1
            return
        if not mask & ATTITUDE_IGNORE:
            if self.px4 and not 0.9 < norm < 1.1:
                self.counters["bad_setpoint"] += 1
                return
            if not self.px4 and abs(norm - 1.0) > 1e-3:
                self.counters["bad_setpoint"] += 1
                return
            q = q / norm
        elif not norm > 0.5:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        if np.any(np.abs(rates) > 20.0):
            self.counters["bad_setpoint"] += 1
            return
        if self.px4 and mask & THRUST_BODY_SET:
            thrust = self._thrust_body_z(msg)
            if thrust is None:
                self.counters["bad_setpoint"] += 1
                return
        if self.px4:
            thrust = min(max(thrust, 0.0), 1.0)
        if not self.px4 and self.mode.name not in ("guided", "guided_nogps"):
            self.counters["setpoint_ignored_mode"] += 1  # ArduPilot drops them silently
            return
        self._proof_of_life()
        if mask & THROTTLE_IGNORE and self.setpoint is not None and self.px4:
            thrust = self.setpoint.thrust
        self.setpoint = Setpoint(self.t_s, mask, q, rates, thrust)
        self.local_setpoint = None  # the newest kind of setpoint is the one flown
        self.counters["setpoints"] += 1
        if not self.px4 and self.mode.name == "guided":
            self._ap_angle_mode = True  # a setpoint in GUIDED ends position hold

    def _proof_of_life(self) -> None:
        """Offboard stream bookkeeping: a gap over 0.5 s (< 2 Hz) restarts the stream age."""
        if self._stream_start_s is None or self.t_s - self._last_sp_s > 0.5:
            self._stream_start_s = self.t_s
        self._last_sp_s = self.t_s

    def _on_set_position_target_local_ned(self, msg, link: int) -> None:
        """Position or velocity offboard (MAVSDK set_position_ned / set_velocity_ned).

        Only MAV_FRAME_LOCAL_NED (1); position if its bits are clear, else velocity if its
        bits are clear; yaw unless bit 1024. Needs a position estimate (ignored without)."""
        if not self.addressed_to_me(msg):
            return
        if msg.coordinate_frame != 1 or not self.s.position_available:
            self.counters["position_target_ignored"] += 1
            return
        mask = int(msg.type_mask)
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not mask & 0b111 and np.all(np.isfinite(pos)) and np.all(np.abs(pos) < 1e4):
            kind, vector = "position", pos
        elif not mask & 0b111000 and np.all(np.isfinite(vel)) and np.all(np.abs(vel) < 50):
            kind, vector = "velocity", vel
        else:
            self.counters["bad_setpoint"] += 1
            return
        yaw = float(msg.yaw) if not mask & 1024 and math.isfinite(msg.yaw) else None
        if not self.px4 and self.mode.name != "guided":
            self.counters["setpoint_ignored_mode"] += 1
            return
        self._proof_of_life()
        self.local_setpoint = LocalSetpoint(self.t_s, kind, vector, yaw)
        self.setpoint = None
        self.counters["position_targets"] += 1
        if not self.px4:
            self._ap_angle_mode = True  # GUIDED now follows the target, not its hold

    def _drive_local_setpoint(self) -> None:
        lsp = self.local_setpoint
        yaw = lsp.yaw if lsp.yaw is not None else (
            yaw_from_quat(self.truth.quat_wxyz) if self.truth is not None else 0.0)
        if lsp.kind == "position":
            self.fc.position_setpoint(lsp.vector, yaw)
        elif not self.px4 and self.t_s - lsp.t_s > self.params.get("GUID_TIMEOUT"):
            # ArduPilot: a velocity target times out into holding where it stopped
            self._capture_hold()
            self.local_setpoint = LocalSetpoint(self.t_s, "position", self._hold_pos.copy(),
                                                self._hold_yaw)
            self.fc.position_setpoint(self._hold_pos, self._hold_yaw)
        else:
            self.fc.velocity_setpoint(lsp.vector, yaw)

    @staticmethod
    def _thrust_body_z(msg) -> float | None:
        """Collective thrust from the `thrust_body` extension (bit 32, PX4 multicopter: the
        thrust vector's -z). pymavlink 2.4.50's SET_ATTITUDE_TARGET lacks the extension
        (MAVLINK.md 6.6), so its three floats are read from the received payload bytes
        39..51 (absent or truncated bytes are zero, as MAVLink 2 receivers must assume)."""
        buf = bytes(msg.get_msgbuf() or b"")
        if len(buf) < 10 or buf[0] != 0xFD:
            return 0.0  # MAVLink 1 frame: no extensions, thrust_body is all zero
        payload = buf[10:10 + buf[1]]  # v2: 10-byte header, then `len` payload bytes
        ext = (payload[39:51] + bytes(12))[:12]
        _, _, z = struct.unpack("<3f", ext)
        return -z if math.isfinite(z) else None

    def _on_command_long(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7]
        self._command(msg, link, int(msg.command), [float(p) for p in params])

    def _on_command_int(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z]
        self._command(msg, link, int(msg.command), [float(p) for p in params])

    def _command(self, msg, link: int, cmd: int, p: list[float]) -> None:
        self.counters["commands"] += 1
        mark = len(self._outbox)
        forced = self.s.forced_results.get(cmd)
        result = forced if forced is not None else self._run_command(msg, link, cmd, p)
        if cmd in self.s.no_ack_commands:
            self.counters["ack_suppressed_fault"] += 1
            return
        if result is not None:
            # the ACK goes out before what the command produced (requested message, texts)
            self._ack(msg, link, cmd, result)
            self._outbox.insert(mark, self._outbox.pop())

    def _run_command(self, msg, link: int, cmd: int, p: list[float]) -> int | None:
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                force = p[1] == (PX4_FORCE if self.px4 else AP_FORCE_ARM)
                return self.arm(force)
            if p[0] == 0.0:
                return self.disarm(p[1] == PX4_FORCE)
            self.statustext(CRITICAL, "Unsupported ARM_DISARM param")
            return UNSUPPORTED
        if cmd == CMD_DO_SET_MODE:
            info = modes.from_set_mode_command(self.dialect, p[0], p[1], p[2])
            if self.px4:
                base = int(p[0]) if math.isfinite(p[0]) else 0
                if base & 1 and math.isfinite(p[1]) and 0 <= p[1] <= 255:
                    sub = int(p[2]) if math.isfinite(p[2]) and 0 <= p[2] <= 255 else 0
                    return self._px4_mode_result(info, modes.px4_custom_mode(int(p[1]), sub))
                if base & 1:
                    return DENIED
                return self.request_mode(info)
            if not (math.isfinite(p[0]) and int(p[0]) & 1):
                return UNSUPPORTED
            return self.request_mode(info)
        if cmd == CMD_NAV_TAKEOFF:
            return self.takeoff_command(p[6])
        if cmd == CMD_NAV_LAND:
            return self.request_mode(modes.resolve(self.dialect, "land"))
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            result = self.request_mode(modes.resolve(self.dialect, "rtl"))
            return result
        if cmd == CMD_DO_REPOSITION and self.px4:
            if not (math.isfinite(p[1]) and int(p[1]) & 1):
                return UNSUPPORTED
            result = self.request_mode(modes.resolve("px4", "hold"))
            return result
        if cmd == CMD_DO_FLIGHTTERMINATION:
            if p[0] > 0.5:
                self.terminated = True
                self.armed = False
                self.statustext(EMERGENCY, "Flight termination active")
            return ACCEPTED
        if cmd == CMD_DO_LAND_START:
            return UNSUPPORTED if self.px4 else FAILED
        if cmd == CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            return DENIED if self.armed else UNSUPPORTED
        if cmd == CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0])
        if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(link, tel.AUTOPILOT_VERSION)
        if cmd == CMD_GET_HOME_POSITION:
            return self._request_message(link, tel.HOME_POSITION)
        if cmd == CMD_REQUEST_PROTOCOL_VERSION:
            return self._request_message(link, PROTOCOL_VERSION_ID)
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            table = self.links.get(link)
            if table is None or not math.isfinite(p[0]) or not math.isfinite(p[1]):
                return FAILED
            msgid = int(p[0])
            if msgid == tel.HEARTBEAT:
                return ACCEPTED  # constant rate, never changed (MAVLINK.md 1.4)
            if not self.s.position_available and msgid in tel.POSITION_MESSAGES:
                return FAILED
            return ACCEPTED if table.set_interval(msgid, p[1], self.time_usec) else FAILED
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            table = self.links.get(link)
            if table is None or not math.isfinite(p[0]):
                return FAILED
            msgid = int(p[0])
            interval = 1_000_000 if msgid == tel.HEARTBEAT else table.get_interval(msgid)
            self._reply(msg, link, mavlink.MAVLink_message_interval_message(msgid, interval))
            return ACCEPTED
        return UNSUPPORTED

    def _request_message(self, link: int, msgid_f: float) -> int:
        if not math.isfinite(msgid_f) or not 0 <= msgid_f < 65536:
            return DENIED
        msgid = int(msgid_f)
        if msgid == tel.HEARTBEAT:
            built = self.heartbeat()
        elif msgid == PROTOCOL_VERSION_ID:
            from sim.mavlink_io.extra_dialect import protocol_version_message

            built = protocol_version_message()  # None (DENIED) if it cannot be generated
        else:
            builder = self._builder_map.get(msgid)
            built = builder() if builder is not None else None
        if built is None:
            return DENIED
        self._outbox.append(Outgoing(built, link))
        return ACCEPTED

    # parameters --------------------------------------------------------------------

    def _param_value(self, name: str):
        pid, value, ptype, count, index = self.params.wire(name)
        return mavlink.MAVLink_param_value_message(pid.encode(), value, ptype, count, index)

    def _on_param_request_list(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        for name in self.params.names():
            self._reply(msg, link, self._param_value(name))

    def _on_param_request_read(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
        else:
            name = _param_id(msg.param_id)
            name = name if name in self.params else None
        if name is None:
            self.counters["param_unknown"] += 1
            return  # no reply for unknown ids (MAVLINK.md 2.9)
        self._reply(msg, link, self._param_value(name))

    def _on_param_set(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        name = _param_id(msg.param_id)
        echo, warning = self.params.handle_set(name, float(msg.param_value), int(msg.param_type))
        if warning:
            self.statustext(WARNING, warning)
        if echo:
            self._reply(msg, link, self._param_value(name))
        else:
            self.counters["param_set_refused"] += 1

    # misc --------------------------------------------------------------------------

    def _on_timesync(self, msg, link: int) -> None:
        if msg.tc1 == 0:
            now_ns = int(round(self.t_s * 1e9))
            self._reply(msg, link, mavlink.MAVLink_timesync_message(now_ns, msg.ts1))

    def _on_ping(self, msg, link: int) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._reply(msg, link, mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_mission_request_list(self, msg, link: int) -> None:
        if not self.addressed_to_me(msg):
            return
        mission_type = getattr(msg, "mission_type", 0)
        self._reply(msg, link, mavlink.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type))

    def _on_ftp(self, msg, link: int) -> None:
        """No MAVLink-FTP: NAK every request at once (FileNotFound) so MAVProxy falls back."""
        if msg.target_system not in (0, self.sysid) or self.s.silent_ftp:
            return
        req = list(msg.payload)
        seq = req[0] | (req[1] << 8)
        session, opcode = req[2], req[3]
        reply = [0] * 251
        nxt = (seq + 1) & 0xFFFF
        reply[0], reply[1] = nxt & 0xFF, nxt >> 8
        reply[2] = session
        reply[3] = 129  # NAK
        reply[4] = 1  # size
        reply[5] = opcode  # req_opcode
        reply[12] = 10  # FileNotFound
        self._reply(msg, link, mavlink.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), reply))

    def _on_request_data_stream(self, msg, link: int) -> None:
        if self.px4 or not self.addressed_to_me(msg):
            return  # PX4 ignores REQUEST_DATA_STREAM
        table = self.links.get(link)
        if table is None:
            return
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        groups = list(tel.AP_GROUPS) if msg.req_stream_id == 0 else [msg.req_stream_id]
        for group in groups:
            for msgid in tel.AP_GROUPS.get(group, ()):
                if self.s.position_available or msgid not in tel.POSITION_MESSAGES:
                    table.set_rate_hz(msgid, rate, self.time_usec)

    # -------------------------------------------------------------------- telemetry

    def telemetry_due(self, link: int) -> list:
        """Messages of `link`'s streams that are due at the current time."""
        table = self.links[link]
        out = []
        for msgid in table.due(self.time_usec):
            builder = self._builder_map.get(msgid)
            built = builder() if builder is not None else None
            if built is not None:
                out.append(built)
        return out

    def _builders(self) -> dict:
        b = {
            tel.SYS_STATUS: self._sys_status, tel.SYSTEM_TIME: self._system_time,
            tel.ATTITUDE: self._attitude, tel.ATTITUDE_QUATERNION: self._attitude_quaternion,
            tel.HIGHRES_IMU: self._highres_imu, tel.EXTENDED_SYS_STATE: self._extended_sys_state,
            tel.BATTERY_STATUS: self._battery_status, tel.VFR_HUD: self._vfr_hud,
            tel.ATTITUDE_TARGET: self._attitude_target, tel.SERVO_OUTPUT_RAW: self._servo_output,
            tel.AUTOPILOT_VERSION: self._autopilot_version, tel.RAW_IMU: self._raw_imu,
            tel.SCALED_PRESSURE: self._scaled_pressure,
        }
        if self.s.position_available:
            b.update({
                tel.LOCAL_POSITION_NED: self._local_position, tel.GLOBAL_POSITION_INT:
                self._global_position, tel.GPS_RAW_INT: self._gps_raw, tel.HOME_POSITION:
                self._home_position, tel.GPS_GLOBAL_ORIGIN: self._gps_origin,
            })
        return b

    def _geodetic(self, ned) -> tuple[int, int, int]:
        """Flat-earth lat/lon (degE7) and AMSL altitude (mm) of a local NED point."""
        per_m_n, per_m_e = self._deg_per_m
        lat = self.s.home_lat_deg + float(ned[0]) * per_m_n
        lon = self.s.home_lon_deg + float(ned[1]) * per_m_e
        alt = self.s.home_alt_m - float(ned[2])  # the NED origin is on the floor at home alt
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _vehicle_geodetic(self, kin: _Kinematics) -> tuple[int, int, int]:
        if kin.geodetic is None:
            kin.geodetic = self._geodetic(kin.pos)
        return kin.geodetic

    def _sys_status(self):
        present = _SENSORS_BASE | _SENSOR_PREARM | (_SENSOR_GPS if self.s.position_available
                                                    else 0)
        health = present
        if self._arming_refusal() is not None and not self.armed:
            health &= ~_SENSOR_PREARM
        thrust = self._motor_mean()
        current_ca = int(self.battery.current_a(thrust if self.armed else 0.0) * 100)
        return mavlink.MAVLink_sys_status_message(
            present, present, health, 250, int(self.battery.voltage_v(thrust) * 1000),
            current_ca, self.battery.remaining_pct(), 0, 0, 0, 0, 0, 0)

    def _system_time(self):
        unix_us = 0 if self.lockstep_clock else int((self._boot_wall + self.t_s) * 1e6)
        return mavlink.MAVLink_system_time_message(unix_us, self.time_boot_ms)

    def _rates(self) -> tuple[float, float, float]:
        kin = self._kin()
        return (0.0, 0.0, 0.0) if kin is None else kin.rates

    def _quat(self) -> tuple[float, float, float, float]:
        kin = self._kin()
        return (1.0, 0.0, 0.0, 0.0) if kin is None else kin.quat

    def _euler(self) -> tuple[float, float, float]:
        kin = self._kin()
        return (0.0, 0.0, 0.0) if kin is None else kin.euler()

    def _attitude(self):
        roll, pitch, yaw = self._euler()
        return mavlink.MAVLink_attitude_message(self.time_boot_ms, roll, pitch, yaw,
                                                *self._rates())

    def _attitude_quaternion(self):
        q = self._quat()
        return mavlink.MAVLink_attitude_quaternion_message(
            self.time_boot_ms, q[0], q[1], q[2], q[3], *self._rates(), [0.0, 0.0, 0.0, 0.0])

    def _sample_imu(self):
        """A fresh IMU sample (kept for the baro/temperature messages that follow)."""
        if self.imu_source is not None:
            self.imu = self.imu_source()
        return self.imu

    def _highres_imu(self):
        imu = self._sample_imu()
        if imu is None:
            return None
        a, g, m = imu.accel_body.tolist(), imu.gyro_body.tolist(), imu.mag_body.tolist()
        return mavlink.MAVLink_highres_imu_message(
            int(round(imu.t_s * 1e6)), a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            float(imu.abs_pressure_hpa), 0.0, float(imu.pressure_alt_m),
            float(imu.temperature_c), 0x1BFF, 0)

    def _raw_imu(self):
        """RAW_IMU as ArduPilot fills it: mg, mrad/s, mgauss (int16), temperature cdegC."""
        imu = self._sample_imu()
        if imu is None:
            return None

        def i16(v: float) -> int:
            return int(max(-32768, min(32767, round(v))))

        a = [i16(v / 9.80665 * 1000.0) for v in imu.accel_body]
        g = [i16(v * 1000.0) for v in imu.gyro_body]
        m = [i16(v * 1000.0) for v in imu.mag_body]
        return mavlink.MAVLink_raw_imu_message(self.time_usec, *a, *g, *m, 0,
                                               i16(imu.temperature_c * 100))

    def _scaled_pressure(self):
        imu = self.imu
        pressure = imu.abs_pressure_hpa if imu is not None else 1013.25
        temp = imu.temperature_c if imu is not None else 25.0
        return mavlink.MAVLink_scaled_pressure_message(self.time_boot_ms, float(pressure), 0.0,
                                                       int(round(temp * 100)))

    def _extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(0, self.landed_state)

    def _battery_status(self):
        thrust = self._motor_mean()
        cell_mv = int(self.battery.voltage_v(thrust) * 1000 / self.battery.cells)
        voltages = [cell_mv] * self.battery.cells + [65535] * (10 - self.battery.cells)
        return mavlink.MAVLink_battery_status_message(
            0, 1, 3, 32767, voltages, int(self.battery.current_a(thrust) * 100),
            int(self.battery.consumed_mah), -1, self.battery.remaining_pct())

    def _vfr_hud(self):
        kin = self._kin()
        if kin is None:
            return None
        v = kin.vel
        heading = int(math.degrees(kin.euler()[2])) % 360
        throttle = int(100 * self._motor_mean())
        alt = self.s.home_alt_m - kin.pos[2]
        speed = math.hypot(v[0], v[1])
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, heading, max(0, min(100, throttle)), alt, -v[2])

    def _attitude_target(self):
        sp = self.setpoint
        if sp is None:
            return mavlink.MAVLink_attitude_target_message(
                self.time_boot_ms, 0, [float(v) for v in self._quat()], 0.0, 0.0, 0.0, 0.0)
        return mavlink.MAVLink_attitude_target_message(
            self.time_boot_ms, sp.type_mask, [float(v) for v in sp.q], float(sp.rates[0]),
            float(sp.rates[1]), float(sp.rates[2]), float(sp.thrust))

    def _servo_output(self):
        kin = self._kin()
        cmd = (0.0,) * 4 if kin is None or not kin.motor else kin.motor
        pwm = [int(1000 + 1000 * min(max(c, 0.0), 1.0)) if self.armed else 900
               for c in cmd[:4]]
        return mavlink.MAVLink_servo_output_raw_message(
            self.time_usec & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)

    def _autopilot_version(self):
        caps = PX4_CAPABILITIES if self.px4 else AP_CAPABILITIES
        version = PX4_SW_VERSION if self.px4 else AP_SW_VERSION
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, CUSTOM_VERSION, [0] * 8, [0] * 8, 0, 0, 0)

    def _local_position(self):
        kin = self._kin()
        if kin is None:
            return None
        # Local frame = the pattern/NED frame of the ground truth (origin on the floor).
        p, v = kin.pos, kin.vel
        return mavlink.MAVLink_local_position_ned_message(
            self.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def _global_position(self):
        kin = self._kin()
        if kin is None:
            return None
        lat, lon, alt = self._vehicle_geodetic(kin)
        v = kin.vel
        rel = int(round(-(kin.pos[2] - float(self.home_ned[2])) * 1000))
        hdg = int(round(math.degrees(kin.euler()[2]) * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.time_boot_ms, lat, lon, alt, rel, int(v[0] * 100), int(v[1] * 100),
            int(v[2] * 100), hdg)

    def _gps_raw(self):
        kin = self._kin()
        if kin is None:
            return None
        lat, lon, alt = self._vehicle_geodetic(kin)
        v = kin.vel
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000
        return mavlink.MAVLink_gps_raw_int_message(
            self.time_usec, 3, lat, lon, alt, 80, 120, int(math.hypot(v[0], v[1]) * 100), cog,
            12)

    def _home_position(self):
        lat, lon, alt = self._geodetic(self.home_ned)
        return mavlink.MAVLink_home_position_message(
            lat, lon, alt, float(self.home_ned[0]), float(self.home_ned[1]),
            float(self.home_ned[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.time_usec)

    def _gps_origin(self):
        lat, lon, alt = self._geodetic((0.0, 0.0, 0.0))
        return mavlink.MAVLink_gps_global_origin_message(lat, lon, alt, self.time_usec)


class _Kinematics:
    """One truth's position, velocity, attitude, rates and motor commands as Python floats
    (NED, body FRD, SI), with its Euler angles and geodetic position worked out on demand."""

    __slots__ = ("truth", "pos", "vel", "quat", "rates", "motor", "_euler", "geodetic")

    def __init__(self, truth) -> None:
        self.truth = truth
        floats = getattr(truth, "floats", None)
        if floats is not None:  # a TruthState: one flat tuple, no arrays
            self.pos, self.vel = floats[0:3], floats[3:6]
            self.quat, self.rates = floats[6:10], floats[10:13]
            self.motor: tuple[float, ...] = floats[23:27]
        else:
            self.pos = tuple(float(v) for v in truth.position_ned)
            self.vel = tuple(float(v) for v in truth.velocity_ned)
            self.quat = tuple(float(v) for v in truth.quat_wxyz)
            self.rates = tuple(float(v) for v in truth.rates_body)
            cmd = getattr(truth, "motor_command", None)
            self.motor = () if cmd is None else tuple(float(v) for v in cmd)
        self._euler: tuple[float, float, float] | None = None
        self.geodetic: tuple[int, int, int] | None = None

    def euler(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad, computed once."""
        if self._euler is None:
            self._euler = euler_from_quat(self.quat)
        return self._euler


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


def _px4_name(info: modes.ModeInfo) -> str:
    return {"offboard": "Offboard", "hold": "Hold", "position": "Position",
            "altctl": "Altitude", "manual": "Manual", "stabilized": "Stabilized",
            "takeoff": "Takeoff", "land": "Land", "rtl": "Return", "mission": "Mission",
            "acro": "Acro"}.get(info.name, info.label)


_HANDLERS = {
    "HEARTBEAT": Autopilot._on_heartbeat,
    "SET_MODE": Autopilot._on_set_mode,
    "SET_ATTITUDE_TARGET": Autopilot._on_set_attitude_target,
    "SET_POSITION_TARGET_LOCAL_NED": Autopilot._on_set_position_target_local_ned,
    "COMMAND_LONG": Autopilot._on_command_long,
    "COMMAND_INT": Autopilot._on_command_int,
    "PARAM_REQUEST_LIST": Autopilot._on_param_request_list,
    "PARAM_REQUEST_READ": Autopilot._on_param_request_read,
    "PARAM_SET": Autopilot._on_param_set,
    "TIMESYNC": Autopilot._on_timesync,
    "PING": Autopilot._on_ping,
    "MISSION_REQUEST_LIST": Autopilot._on_mission_request_list,
    "FILE_TRANSFER_PROTOCOL": Autopilot._on_ftp,
    "REQUEST_DATA_STREAM": Autopilot._on_request_data_stream,
}
