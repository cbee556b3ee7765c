"""ArduPilot's throttle stick on the stand-in (sim/autopilot/sticks.py, docs/STANDIN.md): its
LOITER reads the stick as a climb rate, at ArduCopter SITL's minimum without RC, so a hold
that reads the stick flies into the ground; RC_CHANNELS_OVERRIDE centres it; the hold the
companion's failsafe asks for holds with the sticks wherever they are.

The stand-in's own physics and loops in-process (sim/plant.py), in simulated time."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot.mavconst import ACCEPTED
from sim.autopilot.sticks import pilot_climb_rate_m_s
from sim.plant import Plant
from tests.sim.plant_harness import airborne_ardupilot, fly

PILOT_SPEED_M_S = 2.5  # ArduCopter's PILOT_SPEED_UP default (PILOT_SPEED_DN 0: the same)


def _airborne_plant(**autopilot) -> Plant:
    plant = airborne_ardupilot(**autopilot)
    assert plant.truth.position_ned[2] == pytest.approx(-3.0, abs=0.2)
    return plant


_fly = fly


def _rc_throttle(plant: Plant, pwm: int) -> None:
    leave = 65535
    msg = mavlink.MAVLink_rc_channels_override_message(1, 1, leave, leave, pwm, leave, leave,
                                                       leave, leave, leave)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    plant.ap.handle(msg, 0)


def _switch(plant: Plant, mode: str) -> None:
    assert plant.ap.request_mode(modes.resolve(Dialect.ARDUPILOT, mode)) == ACCEPTED


def test_loiter_without_rc_descends_at_the_pilots_full_rate_into_the_ground():
    plant = _airborne_plant()
    _switch(plant, "loiter")
    heights = _fly(plant, 1.5)
    dt = plant.clock.dt_s
    descent = -(heights[-1] - heights[-41]) / (40 * dt)  # over the last 0.1 s
    # the demand ramps to 2.5 m/s at PILOT_ACCEL_Z 2.5 m/s^2 (1 s); ArduCopter SITL was
    # identified at 2.36 m/s after 1.5 s: within 0.3 m/s of the full rate
    assert descent == pytest.approx(PILOT_SPEED_M_S, abs=0.3)
    heights += _fly(plant, 2.0)
    assert min(heights) < 0.1  # from 3 m at 2.5 m/s: on the floor within 2 s more


def test_loiter_holds_its_height_with_the_throttle_centred_by_rc_override():
    plant = _airborne_plant()
    _rc_throttle(plant, 1500)
    _switch(plant, "loiter")
    heights = _fly(plant, 10.0)
    # the drift a hold may have (docs/SAFETY.md 13: 0.2 m in 10 s)
    assert max(abs(h - 3.0) for h in heights) < 0.2


def test_the_hold_the_companion_asks_for_holds_with_the_stick_at_minimum():
    """The companion's failsafe hold on ArduPilot (companion.link.modes.failsafe_mode) must
    not read the throttle: with LOITER it would fly this vehicle into the ground."""
    plant = _airborne_plant()
    assert plant.ap.drivers.throttle_pwm == 1000  # ArduCopter SITL's stick without RC
    _switch(plant, modes.failsafe_mode(Dialect.ARDUPILOT, "hold"))
    heights = _fly(plant, 10.0)
    assert max(abs(h - 3.0) for h in heights) < 0.2


def test_an_override_of_zero_releases_the_stick_to_its_default():
    plant = _airborne_plant(rc_throttle_pwm=1200)
    _rc_throttle(plant, 1800)
    assert plant.ap.drivers.throttle_pwm == 1800
    _rc_throttle(plant, 65535)  # ignore: unchanged
    assert plant.ap.drivers.throttle_pwm == 1800
    _rc_throttle(plant, 0)
    assert plant.ap.drivers.throttle_pwm == 1200


@given(pwm=st.floats(800, 2200))
def test_the_climb_rate_is_monotonic_in_the_stick_and_zero_around_mid_stick(pwm):
    rate = pilot_climb_rate_m_s(pwm, 250, 0, 100)
    assert -PILOT_SPEED_M_S <= rate <= PILOT_SPEED_M_S
    assert pilot_climb_rate_m_s(pwm + 10, 250, 0, 100) >= rate
    if 1400 <= pwm <= 1600:  # THR_DZ 100 either side of mid-stick
        assert rate == 0.0
    assert pilot_climb_rate_m_s(1000, 250, 150, 100) == pytest.approx(-1.5)  # PILOT_SPEED_DN
