"""What the service's parts share for one run: configuration, clock, control loop, the
state machine's current state, the autopilot port and the flight log (both set at start),
and the newest frame's exposure time (the camera's input age)."""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.link.port import AutopilotPort
from companion.service import state_machine as sm
from companion.service.clock import ServiceClock
from companion.service.config import CompanionConfig, ServiceConfig
from companion.service.control_loop import ControlLoop
from companion.service.flight_log import FlightLog


@dataclass
class ServiceContext:
    cfg: CompanionConfig
    clock: ServiceClock
    control: ControlLoop
    machine: sm.Machine = field(default_factory=sm.Machine)
    link: AutopilotPort | None = None
    flight_log: FlightLog | None = None
    setpoints_sent: int = 0
    last_frame_t: float | None = None  # exposure time of the newest frame the servo used

    @property
    def svc(self) -> ServiceConfig:
        return self.cfg.service

    @property
    def lockstep(self) -> bool:
        return self.clock.lockstep

    def dialect(self) -> str:
        ident = self.link.identity if self.link is not None else None
        return ident.dialect if ident is not None else "px4"

    def link_ready(self) -> bool:
        """Open, and the autopilot identified: messages to it can be sent."""
        link = self.link
        return link is not None and link.is_open and link.identity is not None
