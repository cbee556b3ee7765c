"""The simulated vehicle: JSBSim multicopter, the autopilot's inner loops and the autopilot
emulation, advanced together one physics step at a time on the stand-in's step clock."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from sim.autopilot.core import Autopilot, AutopilotSettings
from sim.config import SimConfig, calibrated

HOVER_PARAM = {Dialect.PX4: "MPC_THR_HOVER", Dialect.ARDUPILOT: "MOT_THST_HOVER"}


class StepClock:
    """Simulated time as a count of physics steps (the stand-in's only clock)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.step_index = 0

    @property
    def t_s(self) -> float:
        return self.step_index * self.dt_s


def autopilot_settings(cfg: SimConfig) -> AutopilotSettings:
    """The autopilot's settings from the stand-in's configuration."""
    ap_cfg = cfg.autopilot
    return AutopilotSettings(
        dialect=ap_cfg.dialect, sysid=ap_cfg.sysid,
        position_available=ap_cfg.position_available,
        hover_thrust=cfg.vehicle.hover_thrust, mav_type=ap_cfg.mav_type,
        param_overrides=dict(ap_cfg.params), ap_streams=ap_cfg.ap_streams,
        prearm_failure=cfg.faults.prearm_failure or None,
        home_lat_deg=cfg.physics.home_lat_deg, home_lon_deg=cfg.physics.home_lon_deg,
        home_alt_m=cfg.physics.home_alt_m, rate_overrides_hz=_rate_overrides(cfg),
        no_ack_commands=frozenset(cfg.faults.no_ack_commands),
        forced_results={int(k): v for k, v in cfg.faults.forced_results.items()},
        ack_wrong_target=cfg.faults.ack_wrong_target,
        offboard_min_stream_s=cfg.faults.offboard_min_stream_s,
        silent_ftp=cfg.faults.silent_ftp,
        rc_throttle_pwm=1500.0 if ap_cfg.rc_throttle_pwm is None else ap_cfg.rc_throttle_pwm,
        local_origin_at_spawn=ap_cfg.local_origin == "spawn")


def _rate_overrides(cfg: SimConfig) -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = {}
    for profile in ("onboard", "normal"):
        table = getattr(cfg.telemetry, profile)
        rates = {}
        for name, hz in table.items():
            msgid = getattr(mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
            if msgid is None:
                raise ValueError(f"telemetry.{profile}: unknown MAVLink message {name!r}")
            rates[int(msgid)] = float(hz)
        out[profile] = rates
    return out


class Plant:
    """Physics, flight controller and autopilot; `step` advances them by one step."""

    def __init__(self, cfg: SimConfig, rng: np.random.Generator, lockstep: bool) -> None:
        from sim.flight import FlightController
        from sim.physics import Multicopter

        cfg = calibrated(cfg)  # the dialect's identified vehicle and inner loops
        spawn = tuple(float(v) for v in cfg.scenario.spawn_ned_m)
        self.mc = Multicopter(cfg.vehicle, cfg.physics, rng, spawn_ned=spawn,
                              spawn_yaw_rad=math.radians(cfg.scenario.spawn_yaw_deg))
        self.clock = StepClock(self.mc.dt_s)
        self.fc = FlightController(cfg.vehicle, cfg.limits, cfg.flight_control, self.mc.dt_s)
        self.ap = Autopilot(autopilot_settings(cfg), self.fc, home_ned=spawn)
        # the outer loops' thrust scales with the autopilot's hover parameter, as on PX4
        # (MPC_THR_HOVER) and ArduPilot (MOT_THST_HOVER)
        self.fc.set_hover_thrust(self.ap.params.get(HOVER_PARAM[cfg.autopilot.dialect]))
        self.ap.imu_source = self.mc.imu
        self.ap.lockstep_clock = lockstep
        self.truth = self.mc.truth()
        self.ap.observe(0.0, self.truth, None)

    def step(self) -> None:
        """Autopilot mode logic and setpoints, inner loops and physics for one step; the
        autopilot then observes the new time and truth."""
        clock, ap = self.clock, self.ap
        ap.step(clock.t_s, self.truth)
        self.mc.step(self.fc.motor_commands(self.truth))
        clock.step_index += 1
        self.truth = self.mc.truth()
        ap.observe(clock.t_s, self.truth)
