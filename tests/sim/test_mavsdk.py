"""The real `mavsdk` package (4.1.0, sync API) against the stand-in, as a user would use it
against PX4 SITL (docs/WIRE.md §7.1): connect, telemetry, arm, takeoff, hold, offboard attitude
start/stop, land, disarm, parameters.

The stand-in runs in-process at 2x real time (MAVSDK's own timeouts are wall-clock and
generous for that); each wait is bounded.
"""

from __future__ import annotations

import math
import time

import pytest
from standin_harness import RunningSim

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action, ActionError  # noqa: E402
from mavsdk.plugins.offboard import (  # noqa: E402
    Attitude,
    AttitudeRate,
    Offboard,
    OffboardError,
    VelocityNedYaw,
)
from mavsdk.plugins.param import Param, ParamError  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]

SPEED = 2.0


def until(predicate, timeout_s: float, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


@pytest.fixture(scope="module")
def vehicle():
    with RunningSim("px4", speed=SPEED) as rs:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        m.add_any_connection_with_handle(f"udpin://127.0.0.1:{rs.api_port}")
        system = m.first_autopilot(10)
        assert system is not None, "MAVSDK found no autopilot"
        plugins = (Telemetry(system), Action(system), Offboard(system), Param(system))
        try:
            yield rs, system, *plugins
        finally:
            for plugin in plugins:
                plugin.destroy()
            m.destroy()


def test_connect_identity_and_telemetry(vehicle):
    rs, system, telemetry, action, offboard, param = vehicle
    assert system.component_ids() == [1]
    assert system.autopilot_type().name == "PX4"
    assert until(lambda: telemetry.flight_mode() == FlightMode.HOLD, 5)
    assert until(lambda: not math.isnan(telemetry.attitude_quaternion().w), 5)
    assert until(lambda: abs(telemetry.imu().acceleration_frd.down_m_s2 + 9.81) < 0.3, 5)
    euler = telemetry.attitude_euler()
    assert abs(euler.roll_deg) < 2 and abs(euler.pitch_deg) < 2
    assert not telemetry.armed() and not telemetry.in_air()
    assert until(lambda: telemetry.health_all_ok(), 8)
    telemetry.set_rate_attitude_euler(50.0)  # SET_MESSAGE_INTERVAL accepted, no raise


def test_params_get_set(vehicle):
    rs, system, telemetry, action, offboard, param = vehicle
    assert param.get_param_float("MPC_THR_HOVER") == pytest.approx(0.5)
    assert param.get_param_int("COM_OBL_RC_ACT") == 0
    param.set_param_int("COM_OBL_RC_ACT", 5)
    assert param.get_param_int("COM_OBL_RC_ACT") == 5
    param.set_param_float("COM_OF_LOSS_T", 1.5)
    assert param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.5)
    param.set_param_float("COM_OF_LOSS_T", 1.0)
    with pytest.raises(ParamError):
        param.get_param_float("COM_OBL_RC_ACT")  # WRONG_TYPE: it is INT32


def test_arm_takeoff_hold_offboard_land_disarm(vehicle):
    rs, system, telemetry, action, offboard, param = vehicle
    with pytest.raises(OffboardError):
        offboard.start()  # NO_SETPOINT_SET: nothing streamed yet
    action.set_takeoff_altitude(2.0)
    action.arm()
    assert until(lambda: telemetry.armed(), 3)
    action.takeoff()
    assert until(lambda: telemetry.in_air(), 5)
    assert until(lambda: telemetry.flight_mode() == FlightMode.HOLD, 10)
    assert rs.sim.truth.position_ned[2] == pytest.approx(-2.0, abs=0.3)
    action.hold()

    hover = float(param.get_param_float("MPC_THR_HOVER"))
    offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover))
    with pytest.raises(OffboardError):
        offboard.start()  # M19: the stream is younger than 1 s (of autopilot time)
    time.sleep(1.5)  # the stream must be older than 1 s before the switch
    # MAVSDK streams at its own wall-clock rate; on a loaded host one late setpoint (a gap of
    # 0.5 s autopilot time, 0.25 s wall at 2x) restarts the stream's age, and the autopilot
    # refuses again, as PX4 would: retry as a script would, for a bounded time.
    for attempt in range(5):
        try:
            offboard.start()
            break
        except OffboardError:
            if attempt == 4:
                raise
            time.sleep(1.0)
    assert until(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 3)
    time.sleep(2.0)
    assert offboard.is_active()
    assert rs.sim.ap.mode.name == "offboard"
    # open-loop nominal hover thrust: level, airborne, drifting slowly (true hover differs)
    assert -6.0 < rs.sim.truth.position_ned[2] < -1.0
    euler = telemetry.attitude_euler()
    assert abs(euler.roll_deg) < 3 and abs(euler.pitch_deg) < 3
    offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, hover))  # M17: type_mask 128
    time.sleep(1.0)
    assert rs.sim.ap.setpoint.type_mask & 128 and rs.sim.ap.mode.name == "offboard"
    offboard.set_velocity_ned(VelocityNedYaw(0.6, 0.0, 0.0, 0.0))  # SET_POSITION_TARGET_LOCAL_NED
    assert until(lambda: rs.sim.truth.velocity_ned[0] > 0.4, 4)
    assert rs.sim.ap.mode.name == "offboard"
    offboard.stop()
    assert until(lambda: telemetry.flight_mode() == FlightMode.HOLD, 3)

    with pytest.raises(ActionError):
        action.disarm()  # in the air: denied
    action.land()
    assert until(lambda: telemetry.flight_mode() == FlightMode.LAND, 3)
    assert until(lambda: not telemetry.in_air(), 15)
    assert until(lambda: not telemetry.armed(), 8)  # auto-disarm after COM_DISARM_LAND
