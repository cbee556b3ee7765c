"""The paper's scenario flown against real ArduCopter and PX4 SIH SITLs (`ibvs demo
--autopilot ...`), scored from the simulator's true state against the goals on the real
autopilots: converged, settling <= 10 s, overshoot <= 10 %, final error <= 2 cm, and the
pilot's mode switch disengaging the companion within one setpoint period, for good.

Real time: run alone on a host with CPU to spare (docs/SITL.md §8); skipped without the
binaries' environment variables.
"""

from __future__ import annotations

import pytest

from sim.demo.analysis import read_companion_log
from sim.demo.flight import run_flight
from sim.demo.spec import FlightSpec, pilot_switch_fields
from sim.sitl.flight import sitl_spec_fields
from tests.sitl.conftest import INSTANCE, sitl_binary

PILOT_SWITCH_S = 30.0  # settled (<= 10 s) and held well before the pilot takes over
SETPOINT_PERIOD_S = 0.02  # service.setpoint_rate_hz = 50 (companion_default.toml)


@pytest.fixture(scope="module", params=["ardupilot-sitl", "px4-sitl"])
def flight(request, tmp_path_factory):
    binary = sitl_binary(request.param)
    spec = FlightSpec(seed=0, gains="tuned",
                      out_dir=tmp_path_factory.mktemp(request.param.replace("-", "_")),
                      **sitl_spec_fields(request.param, binary, INSTANCE),
                      **pilot_switch_fields(PILOT_SWITCH_S))
    result = run_flight(spec)
    print(f"{request.param}: {result.out_dir}/summary.json")
    return result


def test_the_flight_meets_the_goals_on_the_real_autopilot(flight):
    assert flight.failure is None, flight.failure
    s = flight.summary
    assert s["converged"], s
    assert s["settling_time_s"] is not None and s["settling_time_s"] <= 10.0
    assert s["overshoot_xy_percent"] <= 10.0
    assert s["final_position_error_m"] <= 0.02


def test_the_pilots_mode_switch_disengages_within_one_setpoint_period(flight):
    switch = flight.summary["pilot_switch"]
    assert switch["engaged_at_switch"] and switch["result"] == 0  # accepted
    # The companion learns of the switch from the HEARTBEAT that shows it: on its own clock
    # it must disengage within one setpoint period of receiving it, and no control setpoint
    # may leave after that receipt.
    assert switch["latency_from_companion_receipt_ms"] <= SETPOINT_PERIOD_S * 1000.0, switch
    assert switch["control_setpoints_after_receipt"] == 0, switch
    log = read_companion_log(flight.flight_log)
    assert log.engagements == 1  # never re-engaged by itself
    after = [r for r in log.records if r.get("kind") == "step"
             and r["t"] > switch["companion_disengaged_s"] + SETPOINT_PERIOD_S]
    assert after and all(r["setpoint"] != "control" for r in after)
