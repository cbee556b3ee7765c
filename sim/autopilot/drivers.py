"""The mode drivers: each mode's setpoints for the flight controller, once per physics step.

Takeoff climb, land, the three RTL phases, hold, PX4 OFFBOARD (attitude or local position/
velocity) and ArduPilot's GUIDED / GUIDED_NOGPS attitude targets with its altitude
controller and angle boost. A driver advances its mode's progress in `CommanderState` (RTL
phase, climb integrator); the one mode change it causes, a finished takeoff, it reports to
the caller. The autopilot may use ground truth for its own position hold and takeoff (as if
it had GPS).
"""

from __future__ import annotations

import numpy as np

from sim.autopilot.commander import (
    RTL_CLIMB,
    RTL_DESCEND,
    RTL_MODES,
    RTL_RETURN,
    CommanderState,
    capture_hold,
)
from sim.autopilot.geometry import cos_tilt, quat_from_euler, yaw_from_quat
from sim.autopilot.mavconst import (
    ATTITUDE_IGNORE,
    IGNORE_PITCH_RATE,
    IGNORE_ROLL_RATE,
    IGNORE_YAW_RATE,
    THROTTLE_IGNORE,
)
from sim.autopilot.params import ParamStore
from sim.autopilot.ports import FlightControl, Now
from sim.autopilot.setpoints import LocalSetpoint, OffboardInput
from sim.autopilot.sticks import (
    RC_OVERRIDE_IGNORE,
    THROTTLE_STICK_MODES,
    pilot_climb_rate_m_s,
    ramp_toward,
)


class ModeDrivers:
    """Turns the active mode into flight-controller setpoints."""

    def __init__(self, fc: FlightControl, params: ParamStore, px4: bool,
                 home_ned: np.ndarray, throttle_pwm: float = 1500.0) -> None:
        """`throttle_pwm`: ArduPilot's throttle stick until RC_CHANNELS_OVERRIDE moves it."""
        self.fc = fc
        self.params = params
        self.px4 = px4
        self.home_ned = home_ned
        self._hold_source: np.ndarray | None = None
        self._hold_tuple: tuple[float, ...] = ()
        self._default_throttle_pwm = float(throttle_pwm)
        self.throttle_pwm = float(throttle_pwm)
        self._pilot_climb_m_s = 0.0  # the stick's climb demand, acceleration-limited

    def override_throttle(self, pwm: int) -> None:
        """RC_CHANNELS_OVERRIDE's throttle channel: 0 releases it, UINT16_MAX leaves it."""
        if pwm == RC_OVERRIDE_IGNORE[0]:
            self.throttle_pwm = self._default_throttle_pwm
        elif pwm != RC_OVERRIDE_IGNORE[1]:
            self.throttle_pwm = float(pwm)

    def drive(self, st: CommanderState, offboard: OffboardInput, now: Now, dt: float) -> bool:
        """Send this step's setpoint; True when a takeoff climb has just reached its
        height (the commander then holds there)."""
        fc = self.fc
        if not st.armed:
            fc.idle()
            return False
        name = st.mode.name
        if st.takeoff is not None:
            return self._drive_takeoff(st, now)
        if name == "land":
            fc.land(self._land_speed())
        elif name in RTL_MODES:
            self._drive_rtl(st, now)
        elif self.px4 and name == "offboard":
            self._drive_px4_offboard(st, offboard, now)
        elif not self.px4 and (name == "guided_nogps" or (name == "guided" and
                                                           st.ap_angle_mode)):
            self._drive_ap_attitude(st, offboard, now, dt)
        elif st.landed and not st.airborne_since_arming:
            fc.idle()  # armed on the floor in a hold mode: spin at idle
        elif st.mode.needs_manual_control and name not in ("position", "poshold"):
            # no pilot on the attitude sticks: keep wings level and hold height (ArduPilot's
            # ALT_HOLD climbs at the throttle stick's rate)
            self._level_hold_altitude(st, now, dt, self._stick_climb(name, dt))
        else:
            climb = self._stick_climb(name, dt)
            if climb == 0.0:
                fc.position_setpoint(self._hold_floats(st), st.hold_yaw)
            else:  # the hold's height follows the stick's climb rate (NED: down)
                st.hold_pos = st.hold_pos + np.array([0.0, 0.0, -climb * dt])
                fc.position_setpoint(self._hold_floats(st), st.hold_yaw, climb)
        return False

    def _stick_climb(self, mode: str, dt: float) -> float:
        """The climb rate (m/s, up) ArduPilot's LOITER, ALT_HOLD and POSHOLD take from the
        throttle stick (sim/autopilot/sticks.py); 0 in every other mode and on PX4."""
        if self.px4 or mode not in THROTTLE_STICK_MODES:
            self._pilot_climb_m_s = 0.0
            return 0.0
        p = self.params.get
        target = pilot_climb_rate_m_s(self.throttle_pwm, p("PILOT_SPEED_UP"),
                                      p("PILOT_SPEED_DN"), p("THR_DZ"))
        self._pilot_climb_m_s = ramp_toward(self._pilot_climb_m_s, target,
                                            p("PILOT_ACCEL_Z") * 0.01 * dt)
        return self._pilot_climb_m_s

    def _hold_floats(self, st: CommanderState) -> tuple[float, ...]:
        """The hold position as a tuple, converted once per new hold (`hold_pos` is only
        ever replaced, never changed in place): the flight controller skips re-checking an
        unchanged tuple setpoint."""
        if self._hold_source is not st.hold_pos:
            self._hold_source = st.hold_pos
            self._hold_tuple = tuple(float(v) for v in st.hold_pos)
        return self._hold_tuple

    def _land_speed(self) -> float:
        if self.px4:
            return self.params.get("MPC_LAND_SPEED")
        return self.params.get("LAND_SPEED") / 100.0

    def _drive_takeoff(self, st: CommanderState, now: Now) -> bool:
        to = st.takeoff
        speed = self.params.get("MPC_TKO_SPEED") if self.px4 else (
            self.params.get("WPNAV_SPEED_UP") / 100.0)
        z_sp = max(to.target_z, to.z0 - speed * (now.t_s - to.t0))
        target = np.array([to.xy[0], to.xy[1], z_sp])
        self.fc.position_setpoint(target, to.yaw)
        z = float(now.truth.position_ned[2]) if now.truth is not None else z_sp
        return z <= to.target_z + 0.15

    def _drive_rtl(self, st: CommanderState, now: Now) -> None:
        pos = np.asarray(now.truth.position_ned, dtype=float)
        rtl_alt = (self.params.get("RTL_RETURN_ALT") if self.px4
                   else self.params.get("RTL_ALT") / 100.0)
        return_z = min(float(st.hold_pos[2]), float(self.home_ned[2] - rtl_alt))
        if st.rtl_phase == RTL_CLIMB:
            self.fc.position_setpoint(np.array([st.hold_pos[0], st.hold_pos[1],
                                                return_z]), st.hold_yaw)
            if pos[2] <= return_z + 0.3:
                st.rtl_phase = RTL_RETURN
        elif st.rtl_phase == RTL_RETURN:
            target = np.array([self.home_ned[0], self.home_ned[1], return_z])
            self.fc.position_setpoint(target, st.hold_yaw)
            if np.linalg.norm(pos[:2] - self.home_ned[:2]) < 0.3:
                st.rtl_phase = RTL_DESCEND
        else:
            self.fc.land(self._land_speed())

    def _drive_px4_offboard(self, st: CommanderState, offboard: OffboardInput,
                            now: Now) -> None:
        if offboard.local_setpoint is not None:
            self._drive_local_setpoint(st, offboard, now)
            return
        sp = offboard.setpoint
        if sp is None:  # selected while disarmed, before any setpoint: stay put
            if st.landed:
                self.fc.idle()
            else:
                self.fc.position_setpoint(st.hold_pos, st.hold_yaw)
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

    def _drive_local_setpoint(self, st: CommanderState, offboard: OffboardInput,
                              now: Now) -> None:
        lsp = offboard.local_setpoint
        yaw = lsp.yaw if lsp.yaw is not None else (
            yaw_from_quat(now.truth.quat_wxyz) if now.truth is not None else 0.0)
        if lsp.kind == "position":
            self.fc.position_setpoint(lsp.vector, yaw)
        elif not self.px4 and now.t_s - lsp.t_s > self.params.get("GUID_TIMEOUT"):
            # ArduPilot: a velocity target times out into holding where it stopped
            capture_hold(st, now.truth)
            offboard.local_setpoint = LocalSetpoint(now.t_s, "position", st.hold_pos.copy(),
                                                    st.hold_yaw)
            self.fc.position_setpoint(st.hold_pos, st.hold_yaw)
        else:
            self.fc.velocity_setpoint(lsp.vector, yaw)

    # ------------------------------------------------------------- ArduPilot GUIDED

    def _boost(self, throttle: float, now: Now) -> float:
        """ArduPilot angle boost: throttle / cos(tilt), faded out when nearly inverted."""
        if int(self.params.get("ATC_ANGLE_BOOST")) == 0 or now.truth is None:
            return throttle
        c = cos_tilt(now.truth.quat_wxyz)
        inverted_factor = min(max(10.0 * c, 0.0), 1.0)
        return throttle * inverted_factor / min(max(c, 0.1), 1.0)

    def _climb_rate_throttle(self, st: CommanderState, climb_m_s: float, now: Now,
                             dt: float) -> float:
        """ArduPilot's altitude controller: climb-rate demand -> throttle (before boost)."""
        vz_up = -float(now.truth.velocity_ned[2]) if now.truth is not None else 0.0
        err = climb_m_s - vz_up
        st.ap_climb_int = min(max(st.ap_climb_int + err * dt, -2.0), 2.0)
        accel = 3.0 * err + 1.0 * st.ap_climb_int
        hover = self.params.get("MOT_THST_HOVER")
        return min(max(hover * (1.0 + accel / 9.80665), 0.0), 1.0)

    def _level_hold_altitude(self, st: CommanderState, now: Now, dt: float,
                             climb_m_s: float = 0.0) -> None:
        q = quat_from_euler(0.0, 0.0, st.hold_yaw)
        throttle = self._boost(self._climb_rate_throttle(st, climb_m_s, now, dt), now)
        self.fc.attitude_setpoint(q, throttle)

    def _drive_ap_attitude(self, st: CommanderState, offboard: OffboardInput, now: Now,
                           dt: float) -> None:
        if offboard.local_setpoint is not None and st.mode.name == "guided":
            self._drive_local_setpoint(st, offboard, now)
            return
        sp = offboard.setpoint
        timed_out = sp is None or now.t_s - sp.t_s > self.params.get("GUID_TIMEOUT")
        if timed_out or (sp.type_mask & THROTTLE_IGNORE):
            # GUID_TIMEOUT: level the vehicle, zero rates, hold altitude
            if st.landed and not st.airborne_since_arming:
                self.fc.idle()
                return
            self._level_hold_altitude(st, now, dt)
            return
        if int(self.params.get("GUID_OPTIONS")) & 8:  # the target's thrust is thrust
            throttle = min(max(sp.thrust, 0.0), 1.0)
        else:
            t = min(max(sp.thrust, 0.0), 1.0)
            if t >= 0.5:
                climb = (t - 0.5) * 2.0 * self.params.get("WPNAV_SPEED_UP") / 100.0
            else:
                climb = -(0.5 - t) * 2.0 * self.params.get("WPNAV_SPEED_DN") / 100.0
            if st.landed and climb <= 0.0 and not st.airborne_since_arming:
                self.fc.idle()
                return
            throttle = self._climb_rate_throttle(st, climb, now, dt)
        throttle = self._boost(throttle, now)
        rates_only = bool(sp.type_mask & ATTITUDE_IGNORE)
        use_rates = (sp.type_mask & 7) == 0
        self.fc.attitude_setpoint(sp.q, throttle, body_rates=sp.rates.copy(),
                                  ignore_attitude=rates_only,
                                  ignore_rates=not (use_rates or rates_only))
