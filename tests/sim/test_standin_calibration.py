"""The stand-in calibrated per dialect (sim/config.py AUTOPILOT_CALIBRATION and SITL_AIRFRAME, docs/STANDIN.md
"Calibrated against the real autopilots"): its own step responses reproduce what was
identified on each real SITL, explicit settings win over the calibration, and ArduPilot's
mode changes are reported at once."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot import mavconst as mav
from sim.autopilot.core import Autopilot, AutopilotSettings
from sim.config import (
    AUTOPILOT_CALIBRATION,
    SITL_AIRFRAME,
    SimConfig,
    calibrated,
    load_sim_config,
)
from sim.identification.standin_response import attitude_step, thrust_step

# Identified on the real SITLs with `python -m sim.identification` (docs/STANDIN.md, the
# mean of eight 10-degree roll/pitch steps and four thrust pulses each):
# (attitude time constant s, attitude onset s, attitude 10-90 % rise s, thrust time constant s)
IDENTIFIED = {
    Dialect.ARDUPILOT: (0.148, 0.051, 0.318, 0.0038),
    Dialect.PX4: (0.163, 0.106, 0.333, 0.0343),
}


def config(dialect: Dialect, airframe: str = "sitl", **flight_control) -> SimConfig:
    """The stand-in as it stands in for that dialect's SITL (its airframe too, by default)."""
    cfg = load_sim_config()
    update = {"autopilot": cfg.autopilot.model_copy(update={"dialect": dialect}),
              "physics": cfg.physics.model_copy(update={"airframe": airframe})}
    if flight_control:
        update["flight_control"] = cfg.flight_control.model_copy(update=flight_control)
    return cfg.model_copy(update=update)


@pytest.mark.parametrize("dialect", [Dialect.ARDUPILOT, Dialect.PX4])
def test_the_standin_attitude_step_matches_the_identified_autopilot(dialect):
    tau, onset, rise, _ = IDENTIFIED[dialect]
    fit = attitude_step(config(dialect))
    # The stand-in's cascade is not the autopilot's (its calibration matches the whole
    # response's shape, docs/STANDIN.md): its first-order fit is held to 25 % of the
    # identified time constant and 20 ms (two samples at 100 Hz) of the onset; the rise to
    # 50 %, as the motor lag bends the start of the response differently.
    assert fit.tau_s == pytest.approx(tau, rel=0.25)
    assert fit.onset_s == pytest.approx(onset, abs=0.020)
    assert fit.rise_10_90_s == pytest.approx(rise, rel=0.5)
    assert fit.overshoot_pct < 5.0  # neither SITL overshot a 10-degree step


@pytest.mark.parametrize("dialect", [Dialect.ARDUPILOT, Dialect.PX4])
def test_the_standin_thrust_step_matches_the_identified_autopilot(dialect):
    tau = IDENTIFIED[dialect][3]
    fit = thrust_step(config(dialect), 0.7)
    # within 10 ms: one sample of the 100 Hz HIGHRES_IMU the real ones were fitted on
    assert fit.tau_s == pytest.approx(tau, abs=0.010)


def test_calibration_fills_only_what_is_unset():
    cfg = config(Dialect.PX4, attitude_input_tc_s=0.0)
    out = calibrated(cfg)
    assert out.flight_control.attitude_input_tc_s == 0.0  # given: kept
    px4 = AUTOPILOT_CALIBRATION[Dialect.PX4]
    assert out.flight_control.setpoint_delay_ms == px4["flight_control"]["setpoint_delay_ms"]
    assert out.physics.rotor_drag_per_s == SITL_AIRFRAME[Dialect.PX4]["physics"]["rotor_drag_per_s"]
    ap = calibrated(config(Dialect.ARDUPILOT))
    assert ap.physics.vertical_drag_per_s == SITL_AIRFRAME[Dialect.ARDUPILOT][
        "physics"]["vertical_drag_per_s"]
    assert calibrated(out) == out  # nothing left to fill


def test_the_default_airframe_is_the_standins_own_vehicle_with_the_autopilots_loops():
    """Without `airframe = "sitl"` only the autopilot's behaviour is calibrated: the motors and
    drag stay the [vehicle] table's (a SITL's airframe is its simulator's model)."""
    for dialect in (Dialect.PX4, Dialect.ARDUPILOT):
        out = calibrated(config(dialect, airframe="standin"))
        loops = AUTOPILOT_CALIBRATION[dialect]["flight_control"]
        assert out.flight_control.attitude_input_tc_s == loops["attitude_input_tc_s"]
        assert out.flight_control.setpoint_delay_ms == loops["setpoint_delay_ms"]
        assert out.physics.rotor_drag_per_s is None  # -> VehicleConfig.rotor_drag_per_s
        assert out.physics.vertical_drag_per_s is None
        assert out.physics.motor_time_constant_ms is None


class _Idle:
    """The least flight controller an autopilot needs on the floor."""

    landed = True

    def idle(self):
        pass

    def armed_idle(self):
        pass


@pytest.mark.parametrize("dialect,immediate", [("ardupilot", True), ("px4", False)])
def test_a_mode_change_is_reported_at_once_on_ardupilot_only(dialect, immediate):
    ap = Autopilot(AutopilotSettings(dialect=dialect), _Idle(), home_ned=(2.0, 1.5, 0.0))
    ap.add_link(0, "onboard")
    ap.observe(0.0, None)
    ap.step(0.0, None)
    ap.take_outbox()
    info = modes.resolve(dialect, "land")
    msg = mavlink.MAVLink_command_long_message(1, 1, mav.CMD_DO_SET_MODE, 0,
                                               *info.set_mode_params(), 0, 0, 0, 0)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    ap.handle(msg, 0)
    sent = [o.msg for o in ap.take_outbox()]
    beats = [m for m in sent if m.get_type() == "HEARTBEAT"]
    assert ap.mode.name == info.name
    if immediate:  # ArduCopter/mode.cpp sends MSG_HEARTBEAT on set_mode
        assert [b.custom_mode for b in beats] == [info.custom_mode]
    else:  # PX4 reports it with the next periodic HEARTBEAT
        assert beats == []
