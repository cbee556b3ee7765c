"""The stand-in autopilot's flight controller: outer loops, attitude, rates, mixer.

Cascade (as PX4's multicopter stack): position -> velocity -> acceleration/thrust vector ->
attitude + collective (outer loops, at `outer_loop_hz`, from ground truth as if it had a
perfect GPS/EKF) -> body rate setpoint (attitude P on the error quaternion, every step) ->
angular acceleration (rate PID) -> torques (nominal inertia) -> motor commands (mixer).

The autopilot's mode logic selects one setpoint kind per tick with the setter methods; the
setpoint stays in force until replaced. `update(truth)` is called once per physics step and
returns the four motor commands for that step.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion.config import LimitsConfig, VehicleConfig
from sim.flight.attitude import (
    RateController,
    attitude_error_rates,
    attitude_from_thrust_dir,
    limit_tilt,
    quat_normalize,
    quat_to_euler,
    shape_toward,
)
from sim.flight.mixer import QuadXMixer
from sim.physics.config import FlightControlConfig
from sim.physics.motor_curve import command_for_relative_thrust, relative_thrust
from sim.physics.multicopter import G_NOMINAL
from sim.physics.state import TruthState

MODES = ("idle", "armed_idle", "attitude", "position", "velocity", "land")


def _finite(values, n: int, what: str) -> tuple[float, ...]:
    """Validate a small vector cheaply (setters run every physics step)."""
    try:
        seq = values.tolist() if isinstance(values, np.ndarray) else values
        out = tuple(map(float, seq))
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}") from None
    if len(out) != n or not all(map(math.isfinite, out)):  # map: no generator frames
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return out


def _finite_scalar(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return v


class FlightController:
    """Inner + outer loops. The autopilot's mode logic picks one setpoint kind per tick."""

    def __init__(self, vehicle: VehicleConfig, limits: LimitsConfig,
                 gains: FlightControlConfig, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s!r}")
        self.vehicle, self.limits, self.gains = vehicle, limits, gains
        self.dt_s = dt_s
        self.hover_thrust = vehicle.hover_thrust
        self.curve = gains.thrust_curve_factor
        self._c_hover = relative_thrust(vehicle.hover_thrust, self.curve)
        # The autopilot's model of its motors: 4 F_max c(T_h) = m g (nominal mass).
        if vehicle.max_thrust_per_motor_n is not None:
            f_max = vehicle.max_thrust_per_motor_n
        else:
            f_max = vehicle.mass_kg * G_NOMINAL / (4.0 * self._c_hover)
        self.mixer = QuadXMixer(f_max, vehicle.arm_length_m, gains.yaw_moment_per_thrust_m,
                                self.curve)
        self.inertia = tuple(float(i) for i in vehicle.inertia_kg_m2)
        g = gains
        self.rates = RateController(
            (g.rate_p_roll_pitch, g.rate_p_roll_pitch, g.rate_p_yaw),
            (g.rate_i_roll_pitch, g.rate_i_roll_pitch, g.rate_i_yaw),
            (g.rate_d_roll_pitch, g.rate_d_roll_pitch, 0.0),
            g.rate_integrator_limit_rad_s2, dt_s)
        self._max_rate_rp = math.radians(g.max_rate_roll_pitch_deg_s)
        self._max_rate_yaw = math.radians(g.max_rate_yaw_deg_s)
        self._tilt_clamp = math.radians(g.max_tilt_deg)
        self._collective_max = 1.0 if g.collective_limit is None else g.collective_limit
        self._tilt_auto = math.radians(min(limits.max_tilt_deg, g.max_tilt_deg))
        tc = g.attitude_input_tc_s or 0.0
        self._shaping_alpha = 1.0 - math.exp(-dt_s / tc) if tc > 0 else 0.0
        self._q_shaped: tuple[float, float, float, float] | None = None
        # The drivers set an attitude target once per physics step: a target takes effect
        # this many calls (steps) after it was given.
        self._delay_steps = round((g.setpoint_delay_ms or 0.0) * 1e-3 / dt_s)
        self._pending: deque[tuple] = deque()
        self._outer_every = max(1, round(1.0 / (g.outer_loop_hz * dt_s)))
        self._outer_dt = self._outer_every * dt_s
        self._tick = 0

        self.mode = "idle"
        self.landed = True
        self._land_timer = 0.0
        self._air_timer = 0.0
        # Attitude-level targets (what ATTITUDE_TARGET would report).
        self.q_target: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.thrust_target = 0.0
        self.rate_target: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._rate_ff: tuple[float, float, float] | None = None
        self._last_raw_q: tuple[float, ...] | None = None
        self._ignore_attitude = False
        # Outer-loop targets.
        self._pos_sp: tuple[float, float, float] | None = None
        self._climb_ff = 0.0  # m/s up: the position setpoint's own climb rate
        self._vel_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._yaw_sp = 0.0
        self._descent = 0.7
        self._vel_int = [0.0, 0.0, 0.0]
        self._vel_cmd: list[float] | None = None  # slew-limited velocity setpoint
        self._hold_xy: tuple[float, float] | None = None
        self._outer_clamped = False
        self._axes_key: tuple | None = None  # what _outer_axes' table was made for
        self._axes: tuple[tuple[float, ...], ...] = ()

    # ------------------------------------------------------------- setpoints

    def attitude_setpoint(self, quat_wxyz, thrust_norm: float, body_rates=None,
                          ignore_attitude: bool = False, ignore_rates: bool = True,
                          ignore_thrust: bool = False) -> None:
        """Offboard attitude target (SET_ATTITUDE_TARGET semantics, type_mask as flags).

        Attitude given: attitude control, given body rates are a feed-forward. Attitude
        ignored: the body rates are the rate setpoint (zero if also ignored). Thrust ignored:
        the previous collective stays. Tilt is clamped to FlightControlConfig.max_tilt_deg.
        With a setpoint delay the attitude (and rates) given `setpoint_delay_ms` earlier are
        applied, with the thrust given now.
        """
        if self._delay_steps:
            # the attitude part waits (the collective does not: identified on PX4 SIH, its
            # thrust answers within 22 ms while its attitude starts moving after 105 ms)
            if self.mode != "attitude":
                self._pending.clear()
            self._pending.append((quat_wxyz, body_rates, ignore_attitude, ignore_rates))
            quat_wxyz, body_rates, ignore_attitude, ignore_rates = (
                self._pending.popleft() if len(self._pending) > self._delay_steps
                else self._pending[0])
        if not ignore_attitude:
            raw = _finite(quat_wxyz, 4, "attitude quaternion")
            if raw != self._last_raw_q:  # the same setpoint streams in every step
                self.q_target = limit_tilt(quat_normalize(raw), self._tilt_clamp)  # type: ignore[arg-type]
                self._last_raw_q = raw
        if not ignore_thrust:
            t = _finite_scalar(thrust_norm, "thrust")
            self.thrust_target = min(self._collective_max, max(0.0, t))
        if ignore_rates or body_rates is None:
            self._rate_ff = None if not ignore_attitude else (0.0, 0.0, 0.0)
        else:
            self._rate_ff = _finite(body_rates, 3, "body rates")  # type: ignore[assignment]
        self._ignore_attitude = ignore_attitude
        self.mode = "attitude"

    def position_setpoint(self, position_ned, yaw_rad: float, climb_m_s: float = 0.0) -> None:
        """Hold (or fly to) a NED position with a heading, e.g. takeoff to (x, y, -3).
        `climb_m_s`: the setpoint's height moves at this rate (up), fed forward, with the
        vertical speed limit widened to it (ArduPilot's LOITER flies the pilot's climb rate)."""
        if (self.mode == "position" and position_ned.__class__ is tuple
                and position_ned == self._pos_sp and yaw_rad == self._yaw_sp
                and climb_m_s == self._climb_ff):
            return  # a hold streams the same (immutable, already checked) setpoint every step
        self._pos_sp = _finite(position_ned, 3, "position setpoint")  # type: ignore[assignment]
        self._yaw_sp = _finite_scalar(yaw_rad, "yaw")
        self._climb_ff = _finite_scalar(climb_m_s, "climb rate")
        self._enter_outer("position")

    def velocity_setpoint(self, velocity_ned, yaw_rad: float) -> None:
        """Fly a NED velocity (limited to the configured speeds) with a heading."""
        self._vel_sp = _finite(velocity_ned, 3, "velocity setpoint")  # type: ignore[assignment]
        self._yaw_sp = _finite_scalar(yaw_rad, "yaw")
        self._enter_outer("velocity")

    def land(self, descent_m_s: float = 0.7) -> None:
        """Descend at `descent_m_s` holding the horizontal position; spool down when landed."""
        d = _finite_scalar(descent_m_s, "descent rate")
        if d <= 0:
            raise ValueError(f"descent rate must be positive, got {descent_m_s!r}")
        self._descent = d
        if self.mode != "land":
            self._hold_xy = None
        self._enter_outer("land")

    def idle(self) -> None:
        """Disarmed / spool down: motors 0, integrators cleared."""
        self.mode = "idle"
        self.thrust_target = 0.0
        self._reset_integrators()

    def armed_idle(self) -> None:
        """Armed with nothing to fly (e.g. on the ground before takeoff): motors at idle spin."""
        self.mode = "armed_idle"
        self.thrust_target = 0.0
        self._reset_integrators()

    def set_hover_thrust(self, hover_thrust: float) -> None:
        """The autopilot's hover parameter changed (MPC_THR_HOVER / MOT_THST_HOVER).

        It scales the outer loops' thrust (position, velocity, takeoff, land). Offboard
        normalized thrust goes to the motors unchanged, as on PX4.
        """
        h = float(hover_thrust)
        if not (0.0 < h < 1.0):
            raise ValueError(f"hover thrust must be between 0 and 1, got {hover_thrust!r}")
        self.hover_thrust = h
        self._c_hover = relative_thrust(h, self.curve)

    def _enter_outer(self, mode: str) -> None:
        if self.mode not in ("position", "velocity", "land"):
            self._vel_cmd = None  # start the slew from the measured velocity
            self._vel_int = [0.0, 0.0, 0.0]
            self._tick = 0
        self.mode = mode

    def _reset_integrators(self) -> None:
        self.rates.reset()
        self._vel_int = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------- the loop

    def update(self, truth: TruthState) -> np.ndarray:
        """Motor commands (4,) in [0, 1] for this physics step."""
        return np.array(self.motor_commands(truth))

    def motor_commands(self, truth: TruthState) -> list[float]:
        """`update` as a list of four floats (the stand-in's loop: no array per step)."""
        v = truth.floats  # plain floats: no numpy on this path (it runs at 400 Hz)
        q = v[6:10]
        rates = v[10:13]
        self._update_land_detector(truth, v)
        if self.mode == "idle":
            self._tick = 0
            return [0.0, 0.0, 0.0, 0.0]
        if self.mode == "armed_idle":
            self._tick = 0
            return [float(self.gains.idle_motor_command)] * 4
        if self.mode in ("position", "velocity", "land"):
            if self._tick % self._outer_every == 0:
                self._outer_loop(v, q)
            self._tick += 1
            if self.mode == "land" and self.landed:
                # Landed: spool down to zero thrust and stop fighting the floor.
                self.thrust_target = 0.0
                self.rates.reset()
                return [0.0, 0.0, 0.0, 0.0]
        if self._ignore_attitude and self.mode == "attitude":
            rate_sp = self._rate_ff or (0.0, 0.0, 0.0)
            self._q_shaped = None
        elif self._shaping_alpha and self.mode == "attitude":
            rate_sp = self._shaped_rates(q)
        else:
            self._q_shaped = None
            rate_sp = attitude_error_rates(q, self.q_target, self.gains.attitude_p_roll_pitch,
                                           self.gains.attitude_p_yaw, self._max_rate_rp,
                                           self._max_rate_yaw)
            if self._rate_ff is not None:
                rate_sp = (rate_sp[0] + self._rate_ff[0], rate_sp[1] + self._rate_ff[1],
                           rate_sp[2] + self._rate_ff[2])
        self.rate_target = rate_sp
        # On the floor with little thrust the integrators would wind up against the ground.
        integrate = not self.landed and not self.mixer.saturated
        if self.landed and self.thrust_target < 0.5 * self.hover_thrust:
            self.rates.reset()
            integrate = False
        acc = self.rates.update(rate_sp, rates, integrate)
        j = self.inertia
        # Torque = J dw/dt + w x (J w): the gyroscopic term keeps axes decoupled.
        p, qr, r = rates
        torque = (
            j[0] * acc[0] + (j[2] - j[1]) * qr * r,
            j[1] * acc[1] + (j[0] - j[2]) * p * r,
            j[2] * acc[2] + (j[1] - j[0]) * p * qr,
        )
        collective = relative_thrust(self.thrust_target, self.curve)
        return self.mixer.mix(collective, torque)

    def _shaped_rates(self, q) -> tuple[float, float, float]:
        """Rate setpoint toward the shaped attitude target, its own rate fed forward (as
        ArduPilot's input shaping with ATC_RATE_FF_ENAB): the shaping starts from the
        attitude the vehicle has when the offboard attitude control begins."""
        if self._q_shaped is None:
            self._q_shaped = tuple(q)  # type: ignore[assignment]
        self._q_shaped, ff = shape_toward(self._q_shaped, self.q_target, self._shaping_alpha,
                                          self.dt_s)
        g = self.gains
        r = attitude_error_rates(q, self._q_shaped, g.attitude_p_roll_pitch, g.attitude_p_yaw,
                                 self._max_rate_rp, self._max_rate_yaw)
        extra = self._rate_ff or (0.0, 0.0, 0.0)
        return (r[0] + ff[0] + extra[0], r[1] + ff[1] + extra[1], r[2] + ff[2] + extra[2])

    def _update_land_detector(self, truth: TruthState, v: tuple[float, ...]) -> None:
        dt = self.dt_s
        vn, ve, vd = v[3:6]
        speed = math.sqrt(vn * vn + ve * ve + vd * vd)
        low_thrust = self.thrust_target < 0.9 * self.hover_thrust or self.mode == "idle"
        if truth.on_ground and speed < self.gains.land_detect_speed_m_s and low_thrust:
            self._land_timer += dt
        else:
            self._land_timer = 0.0
        if not truth.on_ground:
            self._air_timer += dt
        else:
            self._air_timer = 0.0
        if self.landed and self._air_timer >= 0.1:
            self.landed = False
        elif not self.landed and self._land_timer >= self.gains.land_detect_time_s:
            self.landed = True
            self._reset_integrators()

    def _outer_axes(self, g: FlightControlConfig, dt: float) -> tuple[tuple[float, ...], ...]:
        """(slew step, kp, ki, kd, integrator limit) per NED axis, cached for these gains
        (a frozen config: the same object always holds the same numbers)."""
        key = self._axes_key
        if key is None or key[0] is not g or key[1] != dt:
            key = (g, dt)
            step_xy = g.max_accel_xy_m_s2 * dt
            step_z = 0.5 * G_NOMINAL * dt
            xy = (step_xy, g.velocity_p, g.velocity_i, g.velocity_d, 3.0)
            self._axes = (xy, xy, (step_z, g.velocity_p_z, g.velocity_i_z, g.velocity_d_z,
                                   0.5 * G_NOMINAL))
            self._axes_key = key
        return self._axes

    def _outer_loop(self, v: tuple[float, ...], q) -> None:
        """Position/velocity loops; v: the truth's floats (TruthState layout)."""
        g = self.gains
        dt = self._outer_dt
        pos = v[0:3]
        vel = v[3:6]
        if self.mode == "position":
            sp = self._pos_sp
            assert sp is not None
            want = [g.position_p * (sp[0] - pos[0]), g.position_p * (sp[1] - pos[1]),
                    g.position_p_z * (sp[2] - pos[2]) - self._climb_ff]
        elif self.mode == "velocity":
            want = list(self._vel_sp)
        else:  # land: hold where the landing began, heading as it was
            if self._hold_xy is None:
                self._hold_xy = (pos[0], pos[1])
                self._yaw_sp = quat_to_euler(q)[2]
            hx, hy = self._hold_xy
            want = [g.position_p * (hx - pos[0]), g.position_p * (hy - pos[1]), self._descent]
        # Speed limits (horizontal norm, vertical up/down).
        hs = math.hypot(want[0], want[1])
        if hs > g.max_speed_xy_m_s:
            want[0] *= g.max_speed_xy_m_s / hs
            want[1] *= g.max_speed_xy_m_s / hs
        up, down = g.max_speed_up_m_s, g.max_speed_down_m_s
        if self.mode == "position" and self._climb_ff:
            up, down = max(up, self._climb_ff), max(down, -self._climb_ff)
        want[2] = max(-up, min(down, want[2]))
        # Slew the velocity setpoint (acceleration-limited) for smooth starts and stops.
        if self._vel_cmd is None:
            self._vel_cmd = list(vel)
        cmd = self._vel_cmd
        # Per axis (x, y, z): slew limit, velocity gains, integrator limit; looked up once
        # per call (the loops below run at the outer-loop rate, every few physics steps).
        axes = self._outer_axes(g, dt)
        # Velocity PID -> acceleration setpoint (NED), D on measured acceleration.
        acc = v[13:16]
        a_sp = [0.0, 0.0, 0.0]
        vel_int = self._vel_int
        integrate = not self.landed
        clamped = self._outer_clamped
        for i, (step, kp, ki, kd, lim_i) in enumerate(axes):
            # max(-step, min(step, x)) as comparisons (the same result, NaN included)
            dv = want[i] - cmd[i]
            dv = dv if dv < step else step
            dv = dv if dv > -step else -step
            cmd[i] += dv
            err = cmd[i] - vel[i]
            # Anti-windup: no integration on the floor, nor while the last output was
            # clamped (tilt or thrust limit) in the direction that would grow it.
            if integrate and not (clamped and err * vel_int[i] > 0):
                w = vel_int[i] + ki * err * dt
                w = w if w < lim_i else lim_i
                vel_int[i] = w if w > -lim_i else -lim_i
            a_sp[i] = dv / dt + kp * err + vel_int[i] - kd * acc[i]
        # Horizontal acceleration limit, then the tilt limit on the thrust vector.
        ah = math.hypot(a_sp[0], a_sp[1])
        if ah > g.max_accel_xy_m_s2:
            a_sp[0] *= g.max_accel_xy_m_s2 / ah
            a_sp[1] *= g.max_accel_xy_m_s2 / ah
        fz = min(a_sp[2] - G_NOMINAL, -0.1 * G_NOMINAL)  # never ask for thrust downwards
        fx, fy = a_sp[0], a_sp[1]
        fh = math.hypot(fx, fy)
        max_h = -fz * math.tan(self._tilt_auto)
        clamped = ah > g.max_accel_xy_m_s2
        if fh > max_h:
            fx *= max_h / fh
            fy *= max_h / fh
            clamped = True
        yaw = self._yaw_sp
        self.q_target = attitude_from_thrust_dir((fx, fy, fz), yaw)
        self._last_raw_q = None  # an offboard setpoint must be applied afresh
        specific = math.sqrt(fx * fx + fy * fy + fz * fz)
        # Normalized thrust with the hover semantics: c(T) = c(T_h) |f| / g.
        rel = min(1.0, specific / G_NOMINAL * self._c_hover)
        thrust = command_for_relative_thrust(rel, self.curve)
        limited = max(self.limits.min_thrust, min(self.limits.max_thrust, thrust))
        self._outer_clamped = clamped or limited != thrust or rel >= 1.0
        self.thrust_target = limited
        self._rate_ff = None
        self._ignore_attitude = False
