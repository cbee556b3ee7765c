"""The stand-in autopilot's own flight control: attitude/rate loops, mixer, outer loops."""

from sim.flight.controller import FlightController
from sim.flight.mixer import QuadXMixer, force_to_thrust_norm, thrust_norm_to_force

__all__ = ["FlightController", "QuadXMixer", "force_to_thrust_norm", "thrust_norm_to_force"]
