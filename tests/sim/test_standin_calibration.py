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
    # within 5 ms: half a sample of the 100 Hz HIGHRES_IMU the real ones were fitted on
    assert fit.tau_s == pytest.approx(tau, abs=0.005)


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
        assert out.physics.hover_thrust is None and out.physics.collective_time_constant_ms is None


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


# Identified on the real SITLs (docs/STANDIN.md): the hover thrust of each SITL's airframe,
# and ArduCopter's collective, flat above 0.925 commanded (PX4 SIH: linear to 1.0)
IDENTIFIED_HOVER = {Dialect.ARDUPILOT: 0.363, Dialect.PX4: 0.490}
ARDUCOPTER_COLLECTIVE_LIMIT = 0.925


@pytest.mark.parametrize("dialect", [Dialect.ARDUPILOT, Dialect.PX4])
def test_the_sitl_airframe_hovers_at_the_identified_thrust(dialect):
    import numpy as np

    from sim.physics.quad import SimulatedQuad

    def hover(airframe: str) -> float:
        cfg = calibrated(config(dialect, airframe=airframe))
        return SimulatedQuad(cfg.vehicle, cfg.physics, cfg.flight_control, cfg.limits,
                             rng=np.random.default_rng(0)).true_hover_thrust()

    # within the run-to-run motor spread (physics.max_thrust_run_std 0.4 %, 3 sigma)
    assert hover("sitl") == pytest.approx(IDENTIFIED_HOVER[dialect], rel=0.012)
    assert hover("standin") == pytest.approx(0.494, rel=0.012)  # its vehicle: 0.5 / 1.012


def _specific_force_at(cfg: SimConfig, thrust: float) -> float:
    """The level specific force (m/s^2) 0.3 s into a thrust step from hover."""
    from sim.identification.standin_response import _fly, _quad

    quad = _quad(cfg)
    level = (1.0, 0.0, 0.0, 0.0)
    out: list = []
    _fly(quad, 0.5, level, quad.true_hover_thrust(), lambda _t: 0.0, out)
    _fly(quad, 0.3, level, thrust, lambda _t: -float(quad.body.imu().accel_body[2]), out)
    return out[-1][1]


def test_ardupilot_gives_no_more_thrust_above_its_collective_limit():
    ap = config(Dialect.ARDUPILOT)
    at_limit = _specific_force_at(ap, ARDUCOPTER_COLLECTIVE_LIMIT)
    assert _specific_force_at(ap, 1.0) == pytest.approx(at_limit, rel=1e-6)
    # below it the collective is linear (thrust_curve_factor 0): 0.85 gives 0.85 / 0.925
    # of the force at the limit, the vertical drag of the climb aside (0.46 /s x < 0.6 m/s)
    assert _specific_force_at(ap, 0.85) == pytest.approx(at_limit * 0.85 / 0.925, rel=0.05)
    # PX4 SIH is linear to 1.0: 8 % more force there than at 0.925, less the vertical drag
    # of the faster climb (SIH_KDV 1.0 /s: about 0.4 m/s^2 more after 0.3 s)
    px4 = config(Dialect.PX4)
    assert _specific_force_at(px4, 1.0) > 1.03 * _specific_force_at(px4, 0.925)


def test_the_standins_outer_loops_take_the_autopilots_hover_parameter():
    """The stand-in's own hold and take-off scale their thrust with MPC_THR_HOVER /
    MOT_THST_HOVER, as the autopilots do: set to the SITL airframe's, they hold it."""
    import numpy as np

    from sim.config import updated
    from sim.plant import Plant

    cfg = updated(load_sim_config(), autopilot={"dialect": "px4",
                                                "params": {"MPC_THR_HOVER": 0.42}})
    assert Plant(cfg, np.random.default_rng(0), lockstep=True).fc.hover_thrust == \
        pytest.approx(0.42, abs=1e-6)  # a REAL32 parameter: float32 rounding


def test_the_collective_lag_slows_the_thrust_alone():
    """PX4 SIH's thrust answers slower than its attitude (docs/STANDIN.md): the collective's
    own lag leaves the attitude step's fit as it is and slows the thrust step."""
    px4 = config(Dialect.PX4)
    none = px4.model_copy(update={"physics": px4.physics.model_copy(
        update={"collective_time_constant_ms": 0.0})})
    lagged, free = attitude_step(px4), attitude_step(none)
    # an attitude step moves the collective a little too (hover / cos tilt): within 1 %
    assert lagged.tau_s == pytest.approx(free.tau_s, rel=0.01)
    assert lagged.onset_s == pytest.approx(free.onset_s, abs=0.0025)  # a physics step
    assert thrust_step(px4, 0.7).tau_s > thrust_step(none, 0.7).tau_s + 0.005
