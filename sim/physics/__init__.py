"""JSBSim-backed quadcopter physics of the SITL stand-in (rigid body, motors, wind, IMU)."""

from sim.physics.config import FlightControlConfig, PhysicsConfig
from sim.physics.multicopter import Multicopter
from sim.physics.state import TRUTH_COLUMNS, ImuSample, TruthState, truth_row

__all__ = [
    "TRUTH_COLUMNS",
    "FlightControlConfig",
    "ImuSample",
    "Multicopter",
    "PhysicsConfig",
    "TruthState",
    "truth_row",
]
