"""What the service's parts share for one run: configuration, pacer (and its clock), control
loop, the state machine's current state, the autopilot port and the flight log (both set at
start), the newest frame's exposure time (the camera's input age) and the setpoint watchdog."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from companion.dialect import Dialect
from companion.link.port import AutopilotPort
from companion.service import state_machine as sm
from companion.service.clock import ServiceClock
from companion.service.config import CompanionConfig, ServiceConfig
from companion.service.control_loop import ControlLoop
from companion.service.flight_log import FlightLog
from companion.service.pacing import Pacer
from companion.service.setpoint_watchdog import SetpointGapWatchdog


@dataclass
class ServiceContext:
    cfg: CompanionConfig
    pacer: Pacer
    control: ControlLoop
    machine: sm.Machine = field(default_factory=sm.Machine)
    link: AutopilotPort | None = None
    flight_log: FlightLog | None = None
    setpoints_sent: int = 0
    last_frame_t: float | None = None  # exposure time of the newest frame the servo used
    setpoint_gaps: SetpointGapWatchdog = field(init=False)

    @property
    def svc(self) -> ServiceConfig:
        return self.cfg.service

    @property
    def clock(self) -> ServiceClock:
        return self.pacer.clock

    @property
    def lockstep(self) -> bool:
        return self.pacer.lockstep

    def dialect(self) -> Dialect:
        ident = self.link.identity if self.link is not None else None
        return ident.dialect if ident is not None else Dialect.PX4

    def __post_init__(self) -> None:
        self.setpoint_gaps = SetpointGapWatchdog(self.svc.setpoint_gap_warn_s)

    def setpoint_clock_s(self, t: float) -> float:
        """The setpoint watchdog's clock: the step time in lockstep, else the wall clock."""
        return t if self.lockstep else time.perf_counter()

    def link_ready(self) -> bool:
        """Open, and the autopilot identified: messages to it can be sent."""
        link = self.link
        return link is not None and link.is_open and link.identity is not None
