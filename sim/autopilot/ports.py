"""The interfaces the autopilot emulation needs from its collaborators: the flight
controller it drives and the ground-truth state it reads (sim.flight.FlightController and
sim.physics.state.TruthState implement them, and so do the tests' fakes)."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np


class Truth(Protocol):
    """The vehicle's true state (NED, body FRD, SI)."""

    @property
    def position_ned(self) -> np.ndarray: ...
    @property
    def velocity_ned(self) -> np.ndarray: ...
    @property
    def quat_wxyz(self) -> np.ndarray: ...
    @property
    def rates_body(self) -> np.ndarray: ...
    @property
    def on_ground(self) -> bool: ...
    @property
    def motor_command(self) -> np.ndarray: ...


class FlightControl(Protocol):
    """The inner loops' setpoint interface and their land detector."""

    landed: bool

    def idle(self) -> None: ...
    def position_setpoint(self, position_ned, yaw_rad: float, climb_m_s: float = 0.0) -> None: ...
    def velocity_setpoint(self, velocity_ned, yaw_rad: float) -> None: ...
    def land(self, descent_m_s: float = 0.7) -> None: ...
    def attitude_setpoint(self, quat_wxyz, thrust_norm: float, body_rates=None,
                          ignore_attitude: bool = False, ignore_rates: bool = True,
                          ignore_thrust: bool = False) -> None: ...


class Now(NamedTuple):
    """The moment an event is handled at: simulated time and the latest ground truth
    (None before the first physics step)."""

    t_s: float
    truth: Truth | None
