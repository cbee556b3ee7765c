"""JSBSim-backed quadcopter physics of the SITL stand-in (rigid body, motors, wind, IMU)."""

from sim.physics.config import FlightControlConfig, PhysicsConfig
from sim.physics.multicopter import Multicopter
from sim.physics.state import ImuSample, TruthState

__all__ = ["FlightControlConfig", "ImuSample", "Multicopter", "PhysicsConfig", "TruthState"]
