"""The autopilot emulation: one facade over the commander, the mode drivers, the message
handlers, the command dispatch, the parameters and the telemetry builders.

No sockets and no clock of its own: the runner feeds it the simulated time, the ground truth
and the IMU (`observe`), the messages it received (`handle`) and asks it once per physics
step to drive the flight controller (`step`) and for the telemetry that fell due on each
link (`telemetry_due`). Everything it wants sent comes back as `Outgoing(msg, link)` where
`link=None` means every link.

The parts: sim.autopilot.commander (modes, arming, failsafes), .drivers (each mode's
setpoints), .handlers (one per message type), .commands (one per MAV_CMD), .params,
.builders (the telemetry messages) and .telemetry (stream rates). With
`position_available=False` (`--no-position`) the modes that need a position refuse.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot import telemetry as tel
from sim.autopilot.builders import TelemetryBuilders
from sim.autopilot.commander import (
    Commander,
    CommanderRules,
    landed_state,
    system_status,
)
from sim.autopilot.drivers import ModeDrivers
from sim.autopilot.failsafe import FailsafeCause
from sim.autopilot.handlers import HANDLERS
from sim.autopilot.mavconst import ACCEPTED, DENIED, PROTOCOL_VERSION_ID
from sim.autopilot.observation import Observation
from sim.autopilot.outbox import Outbox, Outgoing
from sim.autopilot.params import ParamStore
from sim.autopilot.ports import FlightControl, Truth
from sim.autopilot.setpoints import LocalSetpoint, OffboardInput, Setpoint

__all__ = ["Autopilot", "AutopilotSettings", "LocalSetpoint", "Outgoing", "Setpoint"]


@dataclass
class AutopilotSettings:
    dialect: Dialect = Dialect.PX4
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
    # wire faults for client tests (docs/WIRE.md §6.4)
    no_ack_commands: frozenset[int] = frozenset()
    forced_results: dict[int, int] = field(default_factory=dict)
    ack_wrong_target: bool = False
    offboard_min_stream_s: float = 1.0
    silent_ftp: bool = False
    rc_throttle_pwm: float = 1500.0  # ArduPilot's throttle stick before any RC override
    local_origin_at_spawn: bool = False  # LOCAL_POSITION_NED from the spawn point, as SITLs


class Autopilot:
    """The stand-in autopilot as the runner, the tests and the truth log see it."""

    COMPID = 1

    def __init__(self, settings: AutopilotSettings, flight_controller: FlightControl,
                 home_ned=(0.0, 0.0, 0.0)) -> None:
        self.s = settings
        self.dialect: Dialect = modes.check_dialect(settings.dialect)
        self.px4 = self.dialect == Dialect.PX4
        self.sysid = int(settings.sysid)
        self.fc = flight_controller
        overrides = dict(settings.param_overrides)
        if self.px4 and "MAV_TYPE" not in overrides:
            overrides["MAV_TYPE"] = settings.mav_type  # the configured airframe type
        self.params = ParamStore.for_dialect(
            self.dialect, settings.hover_thrust, self.sysid, overrides)
        self._home_ned = np.array(home_ned, dtype=float)
        self.counters: Counter[str] = Counter()
        self.obs = Observation()
        self.offboard = OffboardInput()
        self.commander = Commander(
            CommanderRules(self.dialect, settings.position_available, settings.prearm_failure,
                           settings.offboard_min_stream_s, settings.home_alt_m,
                           self._home_ned),
            self.params, self.offboard, self.counters)
        self.drivers = ModeDrivers(flight_controller, self.params, self.px4, self._home_ned,
                                   settings.rc_throttle_pwm)
        self.outbox = Outbox(self.counters)
        self.battery = tel.BatteryModel()
        self._battery_dt = 0.0
        self._last_step_s = 0.0
        self.telemetry = TelemetryBuilders(
            self.obs, self.commander, self.offboard, self.battery, mav_type=settings.mav_type,
            home_lat_deg=settings.home_lat_deg, home_lon_deg=settings.home_lon_deg,
            home_alt_m=settings.home_alt_m,
            local_origin_ned=self._home_ned.copy() if settings.local_origin_at_spawn else None)
        self.links: dict[int, tel.StreamTable] = {}
        self._supported = frozenset(self.telemetry.by_id)
        self._reported_mode = None  # the mode of the last HEARTBEAT-worthy state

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
        return bool(self.outbox)

    def take_outbox(self) -> list[Outgoing]:
        return self.outbox.take()

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for every link (and count it)."""
        self.outbox.statustext(severity, text)

    def _said(self, result: int) -> int:
        """Queue what the commander said while handling the last event; pass on `result`.

        ArduPilot also sends a HEARTBEAT as soon as its mode changes (ArduCopter/mode.cpp
        `set_mode`: `gcs().send_message(MSG_HEARTBEAT)`; identified: reported 3-13 ms after
        the request), so a ground station sees the new mode at once; PX4 reports it with its
        next 1 Hz HEARTBEAT (docs/STANDIN.md "Calibrated against the real autopilots").
        """
        for severity, text in self.commander.take_notices():
            self.outbox.statustext(severity, text)
        mode = self.commander.state.mode
        if mode is not self._reported_mode:
            if self._reported_mode is not None and not self.px4:
                self.outbox.send(self.heartbeat(), None)
            self._reported_mode = mode
        return result

    @property
    def imu_source(self) -> Callable | None:
        """Callable -> ImuSample, sampled when HIGHRES_IMU / RAW_IMU is built."""
        return self.telemetry.imu_source

    @imu_source.setter
    def imu_source(self, source: Callable | None) -> None:
        self.telemetry.imu_source = source

    @property
    def lockstep_clock(self) -> bool:
        """True: SYSTEM_TIME reports no wall clock (lockstep runs repeat exactly)."""
        return self.telemetry.lockstep_clock

    @lockstep_clock.setter
    def lockstep_clock(self, value: bool) -> None:
        self.telemetry.lockstep_clock = value

    # ------------------------------------------------------------------ observations

    def observe(self, t_s: float, truth: Truth | None, imu=None) -> None:
        """Latest simulated time, ground truth and IMU sample."""
        self.obs.t_s = float(t_s)
        self.obs.truth = truth
        if imu is not None:
            self.obs.imu = imu

    @property
    def home_ned(self) -> np.ndarray:
        """Home (NED, m): where RTL returns to and takeoff heights count from."""
        return self._home_ned

    @home_ned.setter
    def home_ned(self, ned) -> None:
        self._home_ned[:] = ned  # in place: the commander, drivers and builders share it

    @property
    def t_s(self) -> float:
        return self.obs.t_s

    @property
    def truth(self) -> Truth | None:
        return self.obs.truth

    @property
    def imu(self):
        return self.obs.imu

    @property
    def time_boot_ms(self) -> int:
        return self.obs.time_boot_ms

    @property
    def time_usec(self) -> int:
        return self.obs.time_usec

    # ------------------------------------------------------------------------- state

    @property
    def mode(self) -> modes.ModeInfo:
        return self.commander.state.mode

    @property
    def armed(self) -> bool:
        return self.commander.state.armed

    @property
    def landed(self) -> bool:
        return self.commander.state.landed

    @property
    def terminated(self) -> bool:
        return self.commander.state.terminated

    @property
    def failsafe(self) -> FailsafeCause | None:
        """The active failsafe's cause, None if none."""
        return self.commander.state.failsafe

    @property
    def setpoint(self) -> Setpoint | None:
        return self.offboard.setpoint

    @property
    def local_setpoint(self) -> LocalSetpoint | None:
        return self.offboard.local_setpoint

    @property
    def landed_state(self) -> int:
        return landed_state(self.commander.state)

    @property
    def system_status(self) -> int:
        return system_status(self.commander.state)

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        return self.telemetry.heartbeat()

    def stream_fresh(self) -> bool:
        """PX4 offboard availability: proof of life for > 1 s at >= 2 Hz, not stale."""
        return self.commander.stream_fresh(self.t_s)

    # ------------------------------------------------------- commander events

    def request_mode(self, info: modes.ModeInfo | None) -> int:
        """Apply a mode request; returns the MAV_RESULT."""
        return self._said(self.commander.request_mode(info, self.obs.now))

    def arm(self, force: bool) -> int:
        return self._said(self.commander.arm(force, self.obs.now))

    def disarm(self, force: bool, reason: str = "Disarmed by external command") -> int:
        return self._said(self.commander.disarm(force, reason))

    def takeoff_command(self, p7: float) -> int:
        return self._said(self.commander.takeoff_command(p7, self.obs.now))

    def terminate(self) -> None:
        self.commander.terminate()
        self._said(ACCEPTED)

    def gcs_heartbeat(self) -> None:
        self.commander.gcs_heartbeat(self.t_s)
        self._said(ACCEPTED)

    # --------------------------------------------------------------------- the step

    def step(self, t_s: float, truth: Truth) -> None:
        """Mode logic and flight-controller setpoints for the physics step starting at t_s."""
        dt = max(0.0, t_s - self._last_step_s)
        self._last_step_s = t_s
        self.obs.t_s = t_s
        self.obs.truth = truth
        self._battery_dt += dt
        if self._battery_dt >= 0.1:  # 10 Hz is plenty for a battery
            self.battery.update(self._battery_dt, self.obs.motor_mean())
            self._battery_dt = 0.0
        now = self.obs.now
        self.commander.step(now, self.fc.landed)
        if self.drivers.drive(self.commander.state, self.offboard, now, dt):
            self.commander.takeoff_reached()
        self._said(ACCEPTED)

    # ---------------------------------------------------------------- incoming messages

    def handle(self, msg, link: int) -> None:
        """Handle one message received on `link` (replies go to the outbox)."""
        mtype = msg.get_type()
        if msg.get_srcSystem() == 0:
            self.counters["invalid_source"] += 1
            return
        handler = HANDLERS.get(mtype)
        if handler is None:
            self.counters["unhandled"] += 1
            return
        try:
            handler(self, msg, link)
        except (ValueError, OverflowError, TypeError):
            # absurd field values: count and ignore, never crash
            self.counters["bad_values"] += 1
            self.counters[f"bad_{mtype}"] += 1

    def addressed_to_me(self, msg) -> bool:
        # messages without target fields are broadcasts
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.COMPID)

    def ack(self, msg, link: int, command: int, result: int) -> None:
        self.counters[f"ack_{result}"] += 1
        target = (99, 99) if self.s.ack_wrong_target else (msg.get_srcSystem(),
                                                            msg.get_srcComponent())
        self.outbox.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, *target),
                         link)

    def request_message(self, link: int, msgid_f: float) -> int:
        """Send message `msgid_f` once on `link` (MAV_CMD_REQUEST_MESSAGE)."""
        if not math.isfinite(msgid_f) or not 0 <= msgid_f < 65536:
            return DENIED
        msgid = int(msgid_f)
        if msgid == tel.HEARTBEAT:
            built = self.heartbeat()
        elif msgid == PROTOCOL_VERSION_ID:
            from sim.mavlink_io.extra_dialect import protocol_version_message

            built = protocol_version_message()  # None (DENIED) if it cannot be generated
        else:
            built = self.telemetry.build(msgid)
        if built is None:
            return DENIED
        self.outbox.send(built, link)
        return ACCEPTED

    # -------------------------------------------------------------------- telemetry

    def telemetry_due(self, link: int) -> list:
        """Messages of `link`'s streams that are due at the current time."""
        table = self.links[link]
        build = self.telemetry.build
        out = []
        for msgid in table.due(self.time_usec):
            built = build(msgid)
            if built is not None:
                out.append(built)
        return out
