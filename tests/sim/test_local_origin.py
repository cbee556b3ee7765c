"""The stand-in's local frame (docs/STANDIN.md "Local origin"): the pattern frame by default;
with `autopilot.local_origin = "spawn"` its origin is the spawn point, as both real SITLs'
estimators put it, for LOCAL_POSITION_NED, HOME_POSITION and local position targets alike.

The stand-in's physics and loops in-process (sim/plant.py), in simulated time."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot import telemetry as tel
from sim.plant import Plant
from tests.sim.plant_harness import airborne_ardupilot

SPAWN = np.array([2.0, 1.5, 0.0])  # the scenario's default spawn (configs/sim_default.toml)
POSITION_ONLY = 0b110111111000  # type_mask: position given, velocity/accel/yaw ignored


def _airborne(origin: str) -> Plant:
    return airborne_ardupilot(local_origin=origin)


def _local(plant: Plant) -> np.ndarray:
    msg = plant.ap.telemetry.by_id[tel.LOCAL_POSITION_NED]()
    return np.array([msg.x, msg.y, msg.z])


def _go_to_local(plant: Plant, xyz) -> None:
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, POSITION_ONLY, *xyz, 0, 0, 0, 0, 0, 0, 0, 0)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    for _ in range(round(6.0 / plant.clock.dt_s)):  # streamed, as a ground station does
        plant.ap.handle(msg, 0)
        plant.step()


@pytest.mark.parametrize("origin, offset", [("pattern", np.zeros(3)), ("spawn", SPAWN)])
def test_the_local_frame_has_its_origin_where_configured(origin, offset):
    plant = _airborne(origin)
    truth = np.asarray(plant.truth.position_ned)
    # the take-off climbed above the spawn: 3 m up (the position hold's error: 0.2 m)
    np.testing.assert_allclose(truth, SPAWN + [0.0, 0.0, -3.0], atol=0.2)
    np.testing.assert_allclose(_local(plant), truth - offset, atol=1e-6)  # float32 fields
    home = plant.ap.telemetry.by_id[tel.HOME_POSITION]()
    np.testing.assert_allclose([home.x, home.y, home.z], SPAWN - offset, atol=1e-6)
    # a position target is in the same local frame: 1 m north of the local origin
    _go_to_local(plant, (1.0, 0.0, -3.0))
    np.testing.assert_allclose(np.asarray(plant.truth.position_ned),
                               offset + [1.0, 0.0, -3.0], atol=0.2)
