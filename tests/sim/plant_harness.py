"""Test helper: the stand-in's physics, loops and autopilot in-process (sim/plant.py), no
links, in simulated time: the ArduPilot personality taken off to 3 m by its own GUIDED."""

from __future__ import annotations

import numpy as np

from companion.dialect import Dialect
from companion.link import modes
from sim.autopilot.mavconst import ACCEPTED
from sim.config import load_sim_config, updated
from sim.plant import Plant


def fly(plant: Plant, seconds: float) -> list[float]:
    """Step the plant; the heights (m, up) at each step."""
    heights = []
    for _ in range(round(seconds / plant.clock.dt_s)):
        plant.step()
        heights.append(-float(plant.truth.position_ned[2]))
    return heights


def airborne_ardupilot(**autopilot) -> Plant:
    """The ArduPilot stand-in hovering at 3 m in GUIDED after its own take-off (no gusts);
    `autopilot`: keys of its [autopilot] table."""
    cfg = updated(load_sim_config(), autopilot={"dialect": "ardupilot", **autopilot},
                  physics={"gust_std_m_s": 0.0})
    plant = Plant(cfg, np.random.default_rng(0), lockstep=True)
    ap = plant.ap
    ap.add_link(0, "normal")
    assert ap.request_mode(modes.resolve(Dialect.ARDUPILOT, "guided")) == ACCEPTED
    fly(plant, 0.5)
    assert ap.arm(False) == ACCEPTED and ap.takeoff_command(3.0) == ACCEPTED
    fly(plant, 8.0)
    return plant
