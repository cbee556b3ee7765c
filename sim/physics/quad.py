"""Multicopter + FlightController stepped together: the stand-in's physics-rate inner loop.

The autopilot side sets a setpoint on `quad.fc` (or calls `quad.fc.idle()` when disarmed)
and advances the simulation with `quad.run(n)` between its own ticks (e.g. 8 steps per 20 ms
lockstep tick at 400 Hz); the latest ground truth and IMU are `quad.truth()`/`quad.imu()`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.config import LimitsConfig, VehicleConfig
from sim.flight.controller import FlightController
from sim.physics.config import FlightControlConfig, PhysicsConfig
from sim.physics.multicopter import Multicopter
from sim.physics.state import ImuSample, TruthState


class SimulatedQuad:
    """One vehicle: true physics (Multicopter) flown by the autopilot's FlightController.

    Spawned on the floor (z = 0) it starts disarmed (controller idle); spawned in the air
    (z < 0) it starts hovering there in position hold, rotors spun up.
    """

    def __init__(
        self,
        vehicle: VehicleConfig | None = None,
        physics: PhysicsConfig | None = None,
        gains: FlightControlConfig | None = None,
        limits: LimitsConfig | None = None,
        rng: np.random.Generator | None = None,
        spawn_ned: tuple[float, float, float] = (2.0, 1.5, 0.0),
        spawn_yaw_rad: float = 0.0,
    ) -> None:
        self.vehicle = vehicle or VehicleConfig()
        self.physics = physics or PhysicsConfig()
        rng = rng if rng is not None else np.random.default_rng(0)
        self.body = Multicopter(self.vehicle, self.physics, rng, spawn_ned, spawn_yaw_rad)
        self.fc = FlightController(self.vehicle, limits or LimitsConfig(),
                                   gains or FlightControlConfig(), self.body.dt_s)
        self.dt_s = self.body.dt_s
        self.last_motor_commands = np.zeros(4)
        if spawn_ned[2] < 0:
            # Spawned in the air: rotors already at hover and the autopilot holding there.
            self.body.settle_motors([self.body.true_hover_thrust()] * 4)
            self.fc.landed = False
            self.fc.position_setpoint(spawn_ned, spawn_yaw_rad)

    @property
    def t_s(self) -> float:
        return self.body.t_s

    def step(self) -> TruthState:
        """One physics step: controller on the latest truth, then JSBSim."""
        u = self.fc.update(self.body.truth())
        self.last_motor_commands = u
        self.body.step(u)
        return self.body.truth()

    def run(self, n_steps: int, on_step: Callable[[TruthState], None] | None = None) -> TruthState:
        """Advance `n_steps` physics steps; `on_step` (e.g. a ground-truth logger) sees each."""
        if n_steps < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        body, fc = self.body, self.fc
        truth = body.truth()
        for _ in range(n_steps):
            u = fc.update(truth)
            body.step(u)
            truth = body.truth()
            if on_step is not None:
                on_step(truth)
        if n_steps:
            self.last_motor_commands = u
        return truth

    def run_for(self, seconds: float) -> TruthState:
        return self.run(int(round(seconds / self.dt_s)))

    def truth(self) -> TruthState:
        return self.body.truth()

    def imu(self) -> ImuSample:
        return self.body.imu()

    def true_hover_thrust(self) -> float:
        return self.body.true_hover_thrust()
