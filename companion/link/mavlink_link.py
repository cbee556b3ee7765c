"""The companion's MAVLink link to the autopilot: pymavlink under asyncio (docs/WIRE.md §1, §4.1,
§4.3, §4.6), one `MavlinkLink` composing one part per concern:

- `transport`: the pymavlink connection, read on the event loop (no thread, no locks),
  datagrams read whole and repaired (`datagrams`), reopened with backoff when a TCP/serial
  link drops; sends packed into a write buffer (`batching`) so a step's output can go out as
  one datagram;
- `admission`: what may enter at all (the autopilot's ids from its address only, values that
  can be true, good signatures: `signing`, `validation`); `router`: who the autopilot is
  (the pinned ids, PX4 or ArduPilot; our system id adopted from it unless configured),
  where each message goes, stamps, reboots and HEARTBEAT gaps;
- `subscriptions`, `cache`, `streams`: callbacks and queues, the last message of each type
  and its rate, SET_MESSAGE_INTERVAL (re-requested after a restart) and REQUEST_MESSAGE;
- `channel`, `vehicle`: COMMAND_LONG/ACK, modes, arm/disarm, takeoff;
- `parameters`: PARAM_* per dialect; `offboard`: HEARTBEAT, TIMESYNC, SET_ATTITUDE_TARGET,
  STATUSTEXT, NAMED_VALUE_*; `timesync` feeds the autopilot clock estimate;
- `gate`: the lockstep tick gate of a pipelined peer (docs/LOCKSTEP.md).

Identity of an onboard computer: component 191, HEARTBEAT at 1 Hz, type ONBOARD_CONTROLLER
(18), autopilot INVALID (8). Frames of types nobody subscribed to (and the link does not
read) stay undecoded `RawFrame`s: still counted, rate-tracked, cached (decoded when `last()`
asks) and handed to `subscribe_raw` (the .tlog). `MavlinkLink` implements the service's
`companion.link.port.AutopilotPort`, converting messages to typed samples (`samples`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from typing import Any

from companion.link import samples
from companion.link.admission import Admission
from companion.link.autopilot_texts import AutopilotTexts
from companion.link.clock import AutopilotClock
from companion.link.commands import CommandChannel, VehicleCommands
from companion.link.offboard import OffboardOutput
from companion.link.parameters import ParameterClient
from companion.link.params import PARAM_INT32, PARAM_REAL32, ParamValue
from companion.link.port import (
    AttitudeSample,
    AutopilotIdentity,
    AutopilotVersion,
    HeartbeatState,
    ImuSample,
    ModeAccepted,
    NamedInt,
    PositionStamp,
    Statustext,
    Unsubscribe,
)
from companion.link.protocol import (  # noqa: F401  (the link's names, importable from here)
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    LANDED_STATE_NAMES,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    RESULT_ACCEPTED,
    LinkError,
    NoAutopilot,
    ParamRejected,
    ParamTimeout,
    RawFrame,
    command_name,
    mavlink,
    message_id,
    message_name,
)
from companion.link.results import CommandResult, LinkCounters, StreamCheck
from companion.link.routing import HEARTBEAT_GAP_S, Router
from companion.link.signing import SigningSettings
from companion.link.snapshot import link_snapshot
from companion.link.streams import MessageCache, StreamRequests
from companion.link.subscriptions import Callback, Subscriptions
from companion.link.tick_gate import TickGate
from companion.link.timesync import TimeSync
from companion.link.transport import Transport
from companion.link.typed_inputs import TypedInputs
from companion.link.udp import Address
from companion.link.urls import ParsedUrl, parse_connection_url

log = logging.getLogger("companion.link")

CLOSE_TASKS_TIMEOUT_S = 2.0  # close() waits this long at most for its tasks to stop
PARAM_TYPE_INT32 = PARAM_INT32
PARAM_TYPE_REAL32 = PARAM_REAL32


class MavlinkLink:
    """An asyncio-friendly MAVLink connection to one autopilot. Use from one event loop."""

    def __init__(
        self,
        url: str = "udpin:127.0.0.1:14540",
        *,
        baud: int | None = None,
        source_system: int = 0,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        autopilot_system: int = 0,
        autopilot_component: int = MAV_COMP_ID_AUTOPILOT1,
        autopilot_address: Address | None = None,
        signing: SigningSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
        heartbeat_period_s: float = 1.0,
        timesync_period_s: float = 1.0,
        reopen: bool = True,
        heartbeat_gap_s: float = HEARTBEAT_GAP_S,
    ) -> None:
        """`source_system` 0 = adopt the autopilot's system id (docs/WIRE.md §4.1);
        `autopilot_system` 0 = the first autopilot heard; `autopilot_address`: the UDP
        address it sends from (None: learnt from its first HEARTBEAT); `signing`: MAVLink 2
        signing (None: off); `reopen`: reopen a lost link."""
        self.parsed: ParsedUrl = parse_connection_url(url, baud)
        self.url = url
        self._configured_source_system = source_system
        self.source_component = source_component
        self._clock = clock
        self._t0 = clock()
        self.counters = LinkCounters()
        self.autopilot_clock = AutopilotClock()
        self._heartbeat_task: asyncio.Task | None = None

        self.subscriptions = Subscriptions(self.counters)
        self.cache = MessageCache(self.now)
        self.texts = AutopilotTexts()
        self.router = Router(
            counters=self.counters, now=self.now, source_component=source_component,
            autopilot_system=autopilot_system, autopilot_component=autopilot_component,
            subscriptions=self.subscriptions,
            cache=self.cache, on_identified=self._identified, on_restart=self._restore_streams,
            on_reboot=lambda: self.timesync.forget(), heartbeat_gap_s=heartbeat_gap_s)
        self.gate = TickGate(self.router.handle, self.router.from_identified_autopilot,
                             self.counters)
        self.transport = Transport(
            url, self.parsed, source_system=self.source_system,
            source_component=source_component, counters=self.counters, reopen=reopen,
            wants_decoded=self.router.wants_decoded, deliver=self._deliver,
            on_reopened=self._reopened, signing=signing)
        self.admission = Admission(
            self.counters, autopilot_ids=self._target_or_none,
            claims_autopilot=self.router.claims_autopilot,
            pinned=autopilot_address or self.transport.peer, on_pinned=self._pinned)
        if autopilot_address is not None:
            self.transport.pin_peer(autopilot_address)
        send = self.transport.send
        self.timesync = TimeSync(self.autopilot_clock, send)
        self.channel = CommandChannel(send, self._target, self._our_ids, self.now, self.texts)
        self.streams = StreamRequests(self.channel.command_long, self.subscriptions,
                                      self.counters)
        self.parameters = ParameterClient(send, self._target, self._identity,
                                          self.subscriptions)
        self.vehicle = VehicleCommands(
            self.channel, self.subscriptions, identity=self._identity,
            heartbeat=lambda: self.router.heartbeat, landed_state=self.landed_state,
            age_s=self.cache.age_s, now=self.now,
            set_message_interval=self.streams.set_message_interval,
            param_set=self.parameters.param_set)
        self.offboard = OffboardOutput(
            send, self._target, self._identity, self.now, self.timesync, self.texts,
            heartbeat_period_s=heartbeat_period_s, timesync_period_s=timesync_period_s)
        self.inputs = TypedInputs(self.subscriptions, lambda: self.router.heartbeat,
                                  self.transport.buffer)
        self.router.handlers.update({
            "COMMAND_ACK": self.channel.on_ack, "STATUSTEXT": self.texts.on_statustext,
            "TIMESYNC": self.timesync.on_timesync, "SYSTEM_TIME": self.timesync.on_time_boot,
            "ATTITUDE": self.timesync.on_time_boot,
            "PARAM_VALUE": self.parameters.on_param_value})

    # ------------------------------------------------------------------------ wiring
    def _deliver(self, msgs: list[Any], source: Address | None = None) -> None:
        msgs = self.admission.admit(msgs, source)
        if self.gate.enabled:
            self.gate.feed(msgs)
            return
        handle = self.router.handle
        for msg in msgs:
            handle(msg)

    def _identified(self, identity: AutopilotIdentity) -> None:
        if not self._configured_source_system:
            self.transport.packer.srcSystem = identity.system_id  # share the vehicle's (4.1)

    def _pinned(self, address: Address) -> None:
        self.transport.pin_peer(address)
        log.info("autopilot at %s:%d: the link sends there only", *address)

    def _target_or_none(self) -> tuple[int, int] | None:
        ident = self.router.identity
        return None if ident is None else (ident.system_id, ident.component_id)

    def _reopened(self, conn: Any) -> None:
        self.router.link_reopened()  # the peer may be a rebooted autopilot

    def _restore_streams(self, reason: str) -> None:
        if not self.transport.closing:
            self.streams.restore(reason, self.transport.loop)

    def _identity(self) -> AutopilotIdentity | None:
        return self.router.identity

    def _target(self) -> tuple[int, int]:
        ident = self.router.identity
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        return ident.system_id, ident.component_id

    def _our_ids(self) -> tuple[int, int]:
        return self.source_system, self.source_component

    # ------------------------------------------------------------------------ state
    @property
    def source_system(self) -> int:
        if self._configured_source_system:
            return self._configured_source_system
        return self.router.identity.system_id if self.router.identity else 1

    @property
    def identity(self) -> AutopilotIdentity | None:
        return self.router.identity

    @identity.setter
    def identity(self, identity: AutopilotIdentity | None) -> None:
        """Take this autopilot as identified (a link fed by hand: benches, tests)."""
        self.router.identity = identity
        if identity is not None:
            self._identified(identity)

    @property
    def heartbeat(self) -> HeartbeatState | None:
        return self.router.heartbeat

    @property
    def mode_accepted(self) -> ModeAccepted | None:
        return self.channel.mode_accepted

    @property
    def is_open(self) -> bool:
        return self.transport.conn is not None

    @property
    def closed_reason(self) -> str | None:
        return self.transport.closed_reason

    def ignore_restarts(self) -> None:
        """A lockstep simulation is restarted, not rebooted: it pauses in wall time at will,
        and its time is the tick's. No pause or time jump is taken for a restart."""
        self.router.heartbeat_gap_s = float("inf")
        self.router.detect_reboots = False  # and no stamp checks: its time is the tick's

    def now(self) -> float:
        return self._clock()

    def time_boot_ms(self) -> int:
        """Our own time since the link started, ms (for time_boot_ms fields we send)."""
        return int((self._clock() - self._t0) * 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Open the connection and start the HEARTBEAT; raises LinkError with the reason."""
        if self.transport.conn is not None:
            return
        await self.transport.open()
        self._heartbeat_task = asyncio.create_task(self.offboard.heartbeat_loop(),
                                                   name="mavlink-hb")
        log.info("link open on %s (sending as %d/%d)", self.url, self.source_system,
                 self.source_component)

    def attach_connection(self, conn: Any) -> None:
        """Send through an already open pymavlink-like connection (with `write`), reading
        nothing from it: benches and tests that feed the link themselves."""
        self.transport.attach(conn)

    async def close(self) -> None:
        """Stop the HEARTBEAT and the reader, close the port. Safe to call twice."""
        self.transport.closing = True
        own = [self._heartbeat_task] if self._heartbeat_task is not None else []
        all_tasks = [*self.transport.tasks(), *self.streams.tasks(), *own]
        tasks = [task for task in all_tasks if not task.done()]
        for task in tasks:
            task.cancel()
        if tasks:
            # Bounded: a task that ignored its cancel is logged, the port is closed anyway.
            _, still_running = await asyncio.wait(tasks, timeout=CLOSE_TASKS_TIMEOUT_S)
            for task in still_running:
                log.error("link task %s did not stop within %g s", task.get_name(),
                          CLOSE_TASKS_TIMEOUT_S)
        for task in all_tasks:
            if task.done() and not task.cancelled():
                task.exception()  # retrieved, so asyncio does not report it at exit
        self._heartbeat_task = None
        self.streams.forget_tasks()
        self.transport.close()
        self.channel.cancel_waiters()

    async def __aenter__(self) -> MavlinkLink:
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def connect(self, timeout_s: float = 10.0) -> AutopilotIdentity:
        """open() then wait_autopilot()."""
        await self.open()
        return await self.wait_autopilot(timeout_s)

    async def wait_autopilot(self, timeout_s: float = 10.0,
                             progress: Callable[[str], None] | None = None
                             ) -> AutopilotIdentity:
        """Wait for the autopilot's HEARTBEAT; raise NoAutopilot saying what was heard instead."""
        if self.identity is not None:
            return self.identity
        if self.transport.conn is None:
            await self.open()
        deadline = self.now() + timeout_s
        next_note = self.now() + 2.0
        while self.router.identity is None:
            now = self.now()
            if now >= deadline:
                raise NoAutopilot(self.router.no_autopilot_message(self.url, self.parsed,
                                                                   timeout_s))
            if progress is not None and now >= next_note:
                progress(f"waiting for an autopilot HEARTBEAT on {self.url} ...")
                next_note = now + 2.0
            await asyncio.sleep(min(0.02, max(0.0, deadline - now)))
        return self.router.identity

    # ------------------------------------------------------------------------ receiving
    def subscribe(self, msg_type: str, callback: Callback) -> Callable[[], None]:
        """Call `callback(msg)` for each `msg_type` from the autopilot ("*" = every type;
        "@any" = messages from other systems/components). Returns an unsubscribe function.
        Callbacks run on the event loop and must not block."""
        return self.subscriptions.subscribe(msg_type, callback)

    def subscribe_raw(self, callback: Callable[[bytes], None]) -> Callable[[], None]:
        """Every valid frame received, decoded or not, as bytes in arrival order."""
        return self.subscriptions.subscribe_raw(callback)

    def queue(self, msg_type: str, maxsize: int = 64) -> asyncio.Queue:
        return self.subscriptions.queue(msg_type, maxsize)

    def unqueue(self, q: asyncio.Queue) -> None:
        self.subscriptions.unqueue(q)

    async def wait_message(self, msg_type: str, timeout_s: float,
                           condition: Callable[[Any], bool] | None = None) -> Any | None:
        return await self.subscriptions.wait_message(msg_type, timeout_s, condition)

    def on_autopilot_restart(self, callback: Callable[[str], None]) -> Unsubscribe:
        """Call `callback(reason)` when the autopilot rebooted or is heard again after a
        HEARTBEAT gap or a reopen (its streams are being re-requested)."""
        return self.router.on_autopilot_restart(callback)

    def last(self, msg_type: str) -> tuple[Any, float] | None:
        """(latest message of that type from the autopilot, its local arrival time) or None."""
        return self.cache.last(msg_type)

    def age_s(self, msg_type: str) -> float:
        return self.cache.age_s(msg_type)

    def rate_hz(self, msg_type: str, window_s: float = 2.0) -> float:
        return self.cache.rate_hz(msg_type, window_s)

    def message_types(self) -> list[str]:
        return self.cache.message_types()

    def heartbeat_age_s(self) -> float:
        hb = self.router.heartbeat
        return float("inf") if hb is None else self.now() - hb.received_s

    def statustexts(self, since_s: float = float("-inf")) -> list[tuple[int, str]]:
        return self.texts.statustexts(since_s)

    def landed_state(self) -> int | None:
        entry = self.cache.last("EXTENDED_SYS_STATE")
        return None if entry is None else int(entry[0].landed_state)

    # ------------------------------------------------------------- typed inputs (port)
    def on_heartbeat(self, callback: Callable[[HeartbeatState], None]) -> Unsubscribe:
        return self.inputs.on_heartbeat(callback)

    def on_attitude(self, callback: Callable[[AttitudeSample], None]) -> Unsubscribe:
        return self.inputs.on_attitude(callback)

    def on_imu(self, callback: Callable[[ImuSample], None]) -> Unsubscribe:
        return self.inputs.on_imu(callback)

    def on_local_position(self, callback: Callable[[PositionStamp], None]) -> Unsubscribe:
        return self.inputs.on_local_position(callback)

    def on_named_int(self, callback: Callable[[NamedInt], None]) -> Unsubscribe:
        return self.inputs.on_named_int(callback)

    def on_statustext(self, callback: Callable[[Statustext], None]) -> Unsubscribe:
        return self.inputs.on_statustext(callback)

    def record_traffic(self, write_frame: Callable[[bytes], None]) -> Unsubscribe:
        return self.inputs.record_traffic(write_frame)

    async def request_autopilot_version(self, timeout_s: float = 2.0
                                        ) -> AutopilotVersion | None:
        msg = await self.streams.request_message("AUTOPILOT_VERSION", timeout_s=timeout_s)
        return None if msg is None else samples.autopilot_version(msg)

    # ------------------------------------------------------------------------ sending
    def batched(self) -> AbstractContextManager[None]:
        """Messages sent inside go out together: one write, so one UDP datagram while they
        fit (as PX4 and the stand-in batch theirs)."""
        return self.transport.batched()

    def send_attitude_target(self, time_boot_ms: int, quat_wxyz: Sequence[float],
                             thrust: float, body_rates: Sequence[float] | None = None,
                             type_mask: int | None = None) -> None:
        self.offboard.send_attitude_target(time_boot_ms, quat_wxyz, thrust, body_rates,
                                           type_mask)

    def send_statustext(self, severity: int, text: str) -> int:
        return self.offboard.send_statustext(severity, text)

    def send_named_value_float(self, time_boot_ms: int, name: str, value: float) -> None:
        self.offboard.send_named_value_float(time_boot_ms, name, value)

    def send_named_value_int(self, time_boot_ms: int, name: str, value: int) -> None:
        self.offboard.send_named_value_int(time_boot_ms, name, value)

    # ------------------------------------------------------------------------ reading
    def read_when_asked(self, max_wait_s: float) -> None:
        self.transport.read_when_asked(max_wait_s)

    def read_pending(self) -> None:
        self.transport.read_pending()

    # ------------------------------------------------------------------------ tick gate
    @property
    def tick_gate(self) -> bool:
        return self.gate.enabled

    @tick_gate.setter
    def tick_gate(self, on: bool) -> None:
        self.gate.enabled = on

    def release_tick_gate(self, everything: bool = False) -> None:
        self.gate.release(everything)

    # ------------------------------------------------------------------------ requests
    async def command_long(self, command: int, params: Sequence[float] = (),
                           **kwargs: Any) -> CommandResult:
        return await self.channel.command_long(command, params, **kwargs)

    def resolve_mode(self, name: str) -> Any:
        return self.vehicle.resolve_mode(name)

    async def set_mode(self, name: str, *, confirm_timeout_s: float = 3.0,
                       **command_kwargs: Any) -> CommandResult:
        return await self.vehicle.set_mode(name, confirm_timeout_s=confirm_timeout_s,
                                           **command_kwargs)

    async def arm(self, force: bool = False, **kwargs: Any) -> CommandResult:
        return await self.vehicle.arm(force, **kwargs)

    async def disarm(self, force: bool = False, **kwargs: Any) -> CommandResult:
        return await self.vehicle.disarm(force, **kwargs)

    async def takeoff(self, alt_m: float, **kwargs: Any) -> CommandResult:
        return await self.vehicle.takeoff(alt_m, **kwargs)

    async def param_get(self, name: str, *, timeout_s: float = 1.0,
                        retries: int = 2) -> ParamValue:
        return await self.parameters.param_get(name, timeout_s=timeout_s, retries=retries)

    async def param_set(self, name: str, value: float, param_type: int | None = None,
                        **kwargs: Any) -> ParamValue:
        return await self.parameters.param_set(name, value, param_type, **kwargs)

    async def set_message_interval(self, msg: str | int, rate_hz: float,
                                   **command_kwargs: Any) -> CommandResult:
        return await self.streams.set_message_interval(msg, rate_hz, **command_kwargs)

    async def configure_streams(self, rates_hz: Mapping[str, float], *,
                                measure_s: float = 1.0, min_fraction: float = 0.8
                                ) -> list[StreamCheck]:
        return await self.streams.configure_streams(rates_hz, measure_s=measure_s,
                                                    min_fraction=min_fraction)

    async def request_message(self, msg: str | int, timeout_s: float = 1.5) -> Any | None:
        return await self.streams.request_message(msg, timeout_s)

    def has_set_attitude_target(self, autopilot_version_msg: Any) -> bool:
        return samples.autopilot_version(autopilot_version_msg).supports_set_attitude_target

    # ------------------------------------------------------------------------ status
    def snapshot(self) -> dict[str, Any]:
        """Status as plain data (for `ibvs status` and the control socket)."""
        return link_snapshot(self)


__all__ = [
    "AutopilotIdentity", "CommandResult", "HeartbeatState", "LinkCounters", "LinkError",
    "MavlinkLink", "NoAutopilot", "ParamRejected", "ParamTimeout", "RawFrame", "StreamCheck",
    "command_name", "mavlink", "message_id", "message_name",
]
