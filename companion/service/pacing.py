"""What paces the service's setpoint loop: `Pacer`, with `RealTimePacer` (hardware, a
real-time stand-in) and `LockstepPacer` (one step per tick of a lockstep stand-in,
docs/LOCKSTEP.md; the messages are `companion.wire.lockstep`'s).

A pacer says what the loop waits on for its next step (`next_step`), which clock the service
reads (`clock`), how a step's messages are stamped and acknowledged (`stamp_ms`,
`acknowledge`, `step_done`), and which frames a step may use (`frames_per_step`,
`frame_time_us`). It also takes the lockstep control messages (`on_named_int`): only a
lockstep pacer uses them, and only from the identified autopilot; every other one is ignored
and counted (`ignored_control`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Protocol

from companion.link.port import AutopilotPort, NamedInt
from companion.service.clock import LockstepClock, RealTimeClock, ServiceClock
from companion.service.config import ServiceConfig
from companion.wire import lockstep as wire

log = logging.getLogger("companion.service")

# Event-loop passes given, at each lockstep tick, to what that tick's messages woke.
LOCKSTEP_SETTLE_PASSES = 3
JOIN_ATTEMPTS = 30  # joins sent before giving up on an answer
JOIN_ANSWER_POLLS = 20  # 50 ms looks for the answer after each join
# In real time the link is read at each step; when the steps stall, at least this often.
READ_FALLBACK_S = 0.1


class Pacer(Protocol):
    """How the setpoint loop is paced, and what a step may use."""

    lockstep: bool  # the stand-in owns time (docs/LOCKSTEP.md)
    frames_per_step: bool  # each step takes the frames published up to its tick
    ignored_control: int  # lockstep control messages ignored (not ours to take)

    @property
    def clock(self) -> ServiceClock: ...

    @property
    def joined(self) -> bool:
        """The stand-in answered our join (and we have not left)."""

    def use_link(self, link: AutopilotPort) -> None:
        """The link is open: how it is to be read."""

    async def next_step(self, period_s: float) -> float:
        """Wait for the next step; its time on the service clock (s)."""

    def stamp_ms(self, t: float, link: AutopilotPort) -> int:
        """The time_boot_ms of the messages a step at `t` sends."""

    def frame_time_us(self, t: float) -> int | None:
        """The frame-stream time up to which frames are due at the step at `t` (None: none
        to wait for)."""

    def acknowledge(self, link: AutopilotPort, t: float, setpoint_sent: bool) -> None:
        """The step at `t` is answered (sent last in its batch)."""

    def step_done(self, link: AutopilotPort | None) -> None:
        """The step is over: the link may hand over the next tick's messages."""

    def on_named_int(self, value: NamedInt) -> None:
        """A NAMED_VALUE_INT from the link (lockstep control, or anything else)."""

    async def join(self, link: AutopilotPort, event: Callable[[str], None]) -> None:
        """Join the stand-in's lockstep, if this pacer runs on its ticks."""

    def leave(self, link: AutopilotPort | None) -> None:
        """Leave the lockstep (shutdown)."""


class RealTimePacer:
    """Fixed-rate steps in wall time, on the autopilot clock estimated from its stamps."""

    lockstep = False
    frames_per_step = False

    def __init__(self, clock: RealTimeClock | None = None) -> None:
        self._clock = clock if clock is not None else RealTimeClock()
        self.ignored_control = 0
        self._link: AutopilotPort | None = None

    @property
    def clock(self) -> RealTimeClock:
        return self._clock

    @property
    def joined(self) -> bool:
        return False

    def use_link(self, link: AutopilotPort) -> None:
        """Read the link at each step, just before it (and as each frame is servoed), rather
        than as each datagram arrives: the event loop wakes per step, not per message."""
        self._link = link
        link.read_when_asked(READ_FALLBACK_S)

    async def next_step(self, period_s: float) -> float:
        await self._clock.sleep_period(period_s)
        if self._link is not None:
            self._link.read_pending()  # the inputs up to now, then the step's time
        return self._clock.now()

    def stamp_ms(self, t: float, link: AutopilotPort) -> int:
        return link.time_boot_ms()

    def frame_time_us(self, t: float) -> int | None:
        return None

    def acknowledge(self, link: AutopilotPort, t: float, setpoint_sent: bool) -> None:
        pass

    def step_done(self, link: AutopilotPort | None) -> None:
        pass

    def on_named_int(self, value: NamedInt) -> None:
        if wire.is_control(value.name):
            # not started in lockstep: nobody paces us, whoever sends it
            self.ignored_control += 1
            log.debug("ignored lockstep %s from a real-time companion's link", value.name)

    async def join(self, link: AutopilotPort, event: Callable[[str], None]) -> None:
        pass

    def leave(self, link: AutopilotPort | None) -> None:
        pass


class LockstepPacer:
    """One step per tick marker of the identified autopilot (a lockstep stand-in).

    Pipelined (docs/LOCKSTEP.md "Pipelined peers"): the stand-in runs one tick ahead; the
    link's tick gate holds the next tick's messages until `step_done`, every tick is stepped
    in order, and the stand-in flies our setpoints one tick later (`on_actuation_delay`).
    """

    lockstep = True
    frames_per_step = True

    def __init__(self, clock: LockstepClock, *,
                 on_actuation_delay: Callable[[float], None] | None = None) -> None:
        self._clock = clock
        self._on_actuation_delay = on_actuation_delay
        self._joined = False
        self.ignored_control = 0

    @property
    def clock(self) -> LockstepClock:
        return self._clock

    @property
    def pipelined(self) -> bool:
        return self._clock.pipelined

    def use_link(self, link: AutopilotPort) -> None:
        pass  # read as the messages arrive: the tick gate files them by tick

    @property
    def joined(self) -> bool:
        return self._joined

    async def next_step(self, period_s: float) -> float:
        t = await self._clock.wait_period(period_s)
        # Coroutines this tick's messages woke (a command's COMMAND_ACK, a parameter read)
        # act within this tick, before its acknowledgement, whatever the scheduling: a fixed
        # number of loop passes, so lockstep runs repeat.
        for _ in range(LOCKSTEP_SETTLE_PASSES):
            await asyncio.sleep(0)
        return t

    def stamp_ms(self, t: float, link: AutopilotPort) -> int:
        return wire.to_ms(t)

    def frame_time_us(self, t: float) -> int | None:
        if self._clock.stalled:
            return None  # no tick: the stand-in is silent, there is no tick record to wait for
        return wire.to_us(t)

    def acknowledge(self, link: AutopilotPort, t: float, setpoint_sent: bool) -> None:
        if setpoint_sent:
            return  # the setpoint stamped t acknowledges the tick
        ack = wire.tick_ack(wire.to_ms(t))
        with contextlib.suppress(Exception):
            link.send_named_value_int(ack.time_boot_ms, ack.name, ack.value)

    def step_done(self, link: AutopilotPort | None) -> None:
        if link is not None and link.tick_gate:
            link.release_tick_gate()  # this tick is answered: on to the next one

    def on_named_int(self, value: NamedInt) -> None:
        control = wire.from_standin(value.name, value.time_boot_ms, value.value)
        if control is None:
            return
        if not value.from_autopilot:
            # only the autopilot the link identified paces us
            self.ignored_control += 1
            log.debug("ignored lockstep %s from another system or component", value.name)
            return
        if isinstance(control, wire.TickMarker):
            self._clock.on_tick(control.time_ms)
        else:
            self._joined = control.joined
            if self._joined and self.pipelined and self._on_actuation_delay is not None:
                # the stand-in flies our setpoints one tick (its answer: tick_ms) later
                self._on_actuation_delay(control.tick_s)

    async def join(self, link: AutopilotPort, event: Callable[[str], None]) -> None:
        mode = wire.Join.PIPELINED if self.pipelined else wire.Join.CLASSIC
        request = wire.join(mode)
        for _ in range(JOIN_ATTEMPTS):
            # a pipelined peer steps each tick on exactly what came before its marker
            link.tick_gate = self.pipelined
            link.send_named_value_int(request.time_boot_ms, request.name, request.value)
            for _ in range(JOIN_ANSWER_POLLS):
                if self._joined:
                    event("joined the stand-in's lockstep")
                    return
                await asyncio.sleep(0.05)
        event("the stand-in did not answer the lockstep join; pacing by its ticks anyway")

    def leave(self, link: AutopilotPort | None) -> None:
        if not self._joined or link is None:
            return
        request = wire.join(wire.Join.LEAVE)
        with contextlib.suppress(Exception):
            link.send_named_value_int(request.time_boot_ms, request.name, request.value)


def make_pacer(svc: ServiceConfig, *,
               on_actuation_delay: Callable[[float], None] | None = None
               ) -> RealTimePacer | LockstepPacer:
    """The pacer `[service] clock` asks for."""
    if svc.clock == "lockstep":
        return LockstepPacer(LockstepClock(pipelined=svc.lockstep_pipelined),
                             on_actuation_delay=on_actuation_delay)
    return RealTimePacer()
