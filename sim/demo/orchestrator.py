"""The orchestrator: a classic lockstep peer on the stand-in's GCS link (docs/LOCKSTEP.md).

It joins the stand-in's lockstep, feeds the link's messages to `Telemetry`, acknowledges
ticks (ahead, where the plan only watches), holds a tick while a plan command reaches the
companion, and plays the pilot's and the crashes' part in scripted disturbances.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from typing import Any

from companion.dialect import Dialect
from companion.wire import lockstep as wire
from sim.demo.ports import Ports
from sim.demo.probe import CompanionProbe
from sim.demo.processes import Process
from sim.demo.spec import FlightFailed, FlightSpec
from sim.demo.telemetry import Telemetry

ORCHESTRATOR_IDS = (255, 190)  # a ground station's ids (MAVProxy/QGC)
# Wall time given to the companion to forward a command before we acknowledge the tick,
# when its control socket cannot tell us (sim/demo/probe.py); the bound on asking it.
COMMAND_HOLD_S = 0.15
DISPATCH_WAIT_S = 5.0  # generous: a timeout costs the flight its determinism

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported


class Orchestrator:
    """Joins the stand-in on its GCS link, follows the telemetry, ticks."""

    def __init__(self, spec: FlightSpec, ports: Ports, say: Callable[[str], None]) -> None:
        from pymavlink import mavutil

        self.spec = spec
        self.say = say
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{ports.gcs}", source_system=ORCHESTRATOR_IDS[0],
            source_component=ORCHESTRATOR_IDS[1])
        if spec.signing_passphrase:
            from companion.link.signing import key_from_passphrase

            self.conn.setup_signing(key_from_passphrase(spec.signing_passphrase))
        self.telemetry = Telemetry(say)
        self.lockstep = False
        self._command_started = False
        self._requests_before: int | None = None
        self.probe: CompanionProbe | None = None  # once the control socket's path is known
        self.tick_s = wire.to_s(wire.DEFAULT_TICK_MS)  # the stand-in's tick (its answer)
        self.acked_until = -1.0  # simulated time we acknowledged up to
        self.first_tick: tuple[float, float] | None = None  # (its time, wall clock) in lockstep
        self.pace_commands = spec.paces_commands() and not spec.realtime
        self._last_ack: tuple[float, float] | None = None  # (tick time, wall time) of our ack
        self._lockstep_answer: int | None = None
        self.companion: Process | None = None
        self.standin: Process | None = None
        self.last_rx_wall = time.monotonic()

    def handle(self, msg: Any) -> float | None:
        """Absorb one message; the tick time when it is a lockstep tick marker."""
        if msg.get_type() == "NAMED_VALUE_INT":
            control = wire.from_standin(msg.name, msg.time_boot_ms, msg.value)
            if isinstance(control, wire.TickMarker):
                return wire.to_s(control.time_ms)
            if isinstance(control, wire.JoinAnswer):
                self._lockstep_answer = control.tick_ms
            return None
        self.telemetry.absorb(msg)
        return None

    # --- lockstep
    def join(self, timeout_s: float, alive: Callable[[], None]) -> bool:
        """Join the stand-in's lockstep; False when it runs in real time."""
        self._lockstep_answer = None
        deadline = time.monotonic() + timeout_s
        next_join = 0.0
        while time.monotonic() < deadline:
            alive()
            if self.conn.clients and time.monotonic() >= next_join:
                self._send(wire.join(wire.Join.CLASSIC))
                next_join = time.monotonic() + 0.5
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None:
                self.last_rx_wall = time.monotonic()
                self.handle(msg)
            if self._lockstep_answer is not None:
                self.lockstep = self._lockstep_answer > 0
                if self.lockstep:
                    self.tick_s = wire.to_s(self._lockstep_answer)
                return self.lockstep
        raise FlightFailed("the stand-in did not answer on its GCS link within "
                           f"{timeout_s:g} s")

    def leave(self) -> None:
        with contextlib.suppress(Exception):
            if self.lockstep:
                self._send(wire.join(wire.Join.LEAVE))

    def ack(self, t: float, command_running: bool = False) -> None:
        """Acknowledge tick `t`, letting simulated time go on.

        `command_running`: a plan command (`ibvs arm` ...) is under way. The companion times
        its command retries and confirmations on the wall clock (1 s to a COMMAND_ACK, 3 s
        to the HEARTBEAT that confirms), as it must on a real vehicle. Under MAVLink loss
        those timeouts fire, and at lockstep speed (10x and more) a retry would land tens of
        simulated seconds late, at a tick set by the host's load. With `pace_commands`,
        time therefore runs at wall-clock pace while a command is under way: each retry
        lands at its intended simulated delay, the plan's own timeouts (simulated time)
        mean what they say, and the flight is the same from run to run (to a tick)."""
        if self._command_started:
            # Hold the tick until the companion has forwarded the command, so that it lands
            # at a tick fixed by simulated time (determinism), not at a later one.
            before, probe = self._requests_before, self.probe
            if before is None or probe is None or not probe.wait_dispatched(
                    before, DISPATCH_WAIT_S):
                time.sleep(COMMAND_HOLD_S)  # it cannot tell us: allow it the time
            self._command_started = False
        elif command_running and self.pace_commands and self._last_ack is not None:
            t_prev, wall_prev = self._last_ack
            delay = wall_prev + (t - t_prev) - time.monotonic()
            if delay > 0:
                time.sleep(min(delay, 0.5))
        self._send(wire.tick_ack(wire.to_ms(t)))
        self._last_ack = (t, time.monotonic())
        self.acked_until = t

    def _send(self, msg: wire.NamedValueInt) -> None:
        self.conn.mav.named_value_int_send(msg.time_boot_ms, msg.name_bytes, msg.value)

    def command_started(self, requests_before: int | None = None) -> None:
        """A plan command's call has started; `requests_before`: the companion's count of
        dispatched requests just before (None: unknown)."""
        self._command_started = True
        self._requests_before = requests_before

    # --- disturbances
    def pilot_mode(self, name: str) -> None:
        """The pilot's mode switch from the ground station (not through the companion)."""
        from companion.link import modes

        dialect = self.spec.dialect
        p1, p2, p3 = modes.resolve(dialect, name).set_mode_params()
        if dialect == Dialect.ARDUPILOT:
            # The pilot's throttle at mid-stick (ArduPilot's LOITER reads it as a climb
            # rate; without RC it is at minimum), as the demo does on ArduCopter SITL
            # (sim/sitl/peer.py); 65535: the other channels as they are.
            leave = 65535
            self.conn.mav.rc_channels_override_send(1, 1, leave, leave, 1500, leave, leave,
                                                    leave, leave, leave)
        # DO_SET_MODE, sent before this tick's acknowledgement on the same socket: the
        # stand-in applies it at this tick
        self.conn.mav.command_long_send(1, 1, 176, 0, p1, p2, p3, 0, 0, 0, 0)

    def kill_companion(self) -> None:
        if self.companion is not None:
            self.companion.kill_hard()

    def kill_standin(self) -> None:
        if self.standin is not None:
            self.standin.kill_hard()

    def close(self) -> None:
        self.leave()
        if self.probe is not None:
            self.probe.close()
        with contextlib.suppress(Exception):
            self.conn.close()
