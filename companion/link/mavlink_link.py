"""The companion's MAVLink link to the autopilot: pymavlink under asyncio.

How it runs without blocking the event loop: pymavlink's sockets are non-blocking, and every
connection has a file descriptor (UDP/TCP socket, serial tty). The link registers that
descriptor with `loop.add_reader`; when it becomes readable the loop calls `_on_readable`, which
drains the parser (`recv_msg()` until it returns None, bounded per call) and dispatches each
message. No reader thread, so no locks: pymavlink's parser, the state cache, subscribers and
the senders all live on the event-loop thread. A connection without a descriptor falls back to
polling every 2 ms.

What it does (MAVLINK.md 1, 4.1, 4.3, 4.6):
- MAVLink 2 framing (`MAVLINK20=1` is set before pymavlink is imported).
- Identity of an onboard computer: component 191, system id configurable, by default the
  autopilot's (adopted at detection); HEARTBEAT at 1 Hz, type ONBOARD_CONTROLLER (18),
  autopilot INVALID (8).
- `wait_autopilot()` waits for a HEARTBEAT from component 1 whose `autopilot` is PX4 (12) or
  ArduPilot (3), ignoring GCS / other components, and takes the target ids from the message
  source (pymavlink's `wait_heartbeat` leaves target_component 0: pitfall 4.6.3).
- Commands: COMMAND_LONG with retries, matched COMMAND_ACKs, the STATUSTEXT that came with a
  denial, confirmation from the next HEARTBEATs; modes through `companion.link.modes`.
- Parameters per dialect (PX4 bytewise ints, ArduPilot C cast: `companion.link.params`).
- Streams with SET_MESSAGE_INTERVAL, then measured rates.
- Clock estimate (TIMESYNC round trips, else one-way time stamps: `companion.link.clock`).
- Latest-state cache, per-type rate estimates, subscriptions (callbacks or asyncio queues),
  counters for garbage, bad CRC and traffic from other systems.
- Cheap reception (`_read_clean_datagram`): a datagram of well-formed unsigned MAVLink 2
  frames is split and CRC-checked here; frames of types nobody subscribed to (and the link
  does not read) stay undecoded `RawFrame`s, still counted, rate-tracked, cached (decoded
  when `last()` asks) and handed to `subscribe_raw` (the .tlog); reboots are detected on
  the decoded types' time stamps (ATTITUDE, always decoded, among them). Any other datagram goes
  through pymavlink's parser as before. The streams' rates are left as the autopilot has
  them (other clients may share the link); only the streams the companion needs are set.
- Robustness: a TCP/serial link that closed (peer gone, read error, USB unplugged) is
  reopened in the background with exponential backoff (`reopen=True`); meanwhile sends are
  dropped and counted and `closed_reason` says why, so the service's state machine sees the
  link closed and commands nothing. An autopilot reboot (a message type's time_boot_ms going
  back by more than a second) or an autopilot heard again after a HEARTBEAT gap (or after a
  reopen) re-requests every stream set with `set_message_interval`: an autopilot forgets
  them when it reboots. `on_autopilot_restart(callback)` tells the service why.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported (MAVLINK.md 4.6.4)

from pymavlink import mavutil  # noqa: E402

from companion.link import modes  # noqa: E402
from companion.link.clock import AutopilotClock  # noqa: E402
from companion.link.params import (  # noqa: E402
    PARAM_INT32,
    PARAM_REAL32,
    ParamEncodingError,
    ParamValue,
    decode_value,
    encode_value,
    values_equal,
)
from companion.link.statustext import StatustextAssembler, chunk_text  # noqa: E402
from companion.link.timeouts import wait_within  # noqa: E402
from companion.link.urls import ParsedUrl, parse_connection_url  # noqa: E402

log = logging.getLogger("companion.link")

if os.environ.get("MAVLINK20") != "1" or mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # pymavlink was imported before us without MAVLINK20: reload its dialect in v2 framing
    mavutil.set_dialect(getattr(mavutil, "current_dialect", "ardupilotmega"))
mavlink = mavutil.mavlink

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
AUTOPILOT_DIALECT_IDS = (modes.MAV_AUTOPILOT_PX4, modes.MAV_AUTOPILOT_ARDUPILOTMEGA)

# MAV_CMD
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
PX4_FORCE_MAGIC = 21196  # PX4 force arm/disarm; ArduPilot force disarm
ARDUPILOT_FORCE_ARM_MAGIC = 2989

# MAV_RESULT
RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
RESULT_FAILED = 4
RESULT_IN_PROGRESS = 5
RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
}
LANDED_STATE_NAMES = {0: "undefined", 1: "on ground", 2: "in air", 3: "taking off",
                      4: "landing"}
SYSTEM_STATUS_NAMES = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE",
                       5: "CRITICAL", 6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}

AUTOPILOT_VERSION_CAP_SET_ATTITUDE_TARGET = 64
REBOOT_TIME_STEP_MS = 1000  # time_boot_ms going back by more than this is a reboot
HEARTBEAT_GAP_S = 3.0  # the autopilot heard again after this much silence: re-request streams
REOPEN_BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 5.0)  # waits between reopen attempts (last repeats)
CLOSE_TASKS_TIMEOUT_S = 2.0  # close() waits this long at most for its tasks to stop


# What the link itself reads of the autopilot's messages (`_from_autopilot`, `landed_state`):
# always decoded. Any other type is decoded only while someone subscribed to it (or to "*").
LINK_DECODES = frozenset({
    "HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "TIMESYNC", "SYSTEM_TIME", "ATTITUDE",
    "PARAM_VALUE", "EXTENDED_SYS_STATE", "AUTOPILOT_VERSION",
})
MAVLINK2_MAGIC = 0xFD
MAVLINK2_HEADER_LEN = 10
MAVLINK_IFLAG_SIGNED = 0x01
_MSG_NAMES = {msg_id: cls.msgname for msg_id, cls in mavlink.mavlink_map.items()}
_CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink.mavlink_map.items()}


class RawFrame:
    """A valid MAVLink frame nobody asked to see decoded: its type and its bytes, decoded
    only if `MavlinkLink.last()` is asked for it."""

    __slots__ = ("msg_id", "name", "data")

    def __init__(self, msg_id: int, name: str, data: bytes) -> None:
        self.msg_id = msg_id
        self.name = name
        self.data = data


class LinkError(RuntimeError):
    """The link cannot do what was asked; the message says why in words."""


class NoAutopilot(LinkError):
    """No autopilot HEARTBEAT arrived in time."""


class ParamTimeout(LinkError):
    """The autopilot did not answer a parameter request (unknown name or wrong type)."""


class ParamRejected(LinkError):
    """The autopilot answered a PARAM_SET with a different value than the one sent."""


class _WriteBatch:
    """Stands in for a pymavlink connection's `write` while batching: collects the packed
    frames and writes them as one buffer, never more than MAX_DATAGRAM_BYTES at a time."""

    MAX_DATAGRAM_BYTES = 1400  # below a typical path MTU, as MAVLink routers batch

    def __init__(self, target: Any) -> None:
        self.target = target
        self._parts: list[bytes] = []
        self._size = 0

    def write(self, buf: bytes) -> None:
        if self._size + len(buf) > self.MAX_DATAGRAM_BYTES:
            self.flush()
        self._parts.append(bytes(buf))
        self._size += len(buf)

    def flush(self) -> None:
        if self._parts:
            data, self._parts, self._size = b"".join(self._parts), [], 0
            self.target.write(data)


def _is_tick_marker(msg: Any) -> bool:
    """A lockstep stand-in's NAMED_VALUE_INT "TICK" (docs/LOCKSTEP.md)."""
    if type(msg) is RawFrame or msg.get_type() != "NAMED_VALUE_INT":
        return False
    name = msg.name
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return name.rstrip("\x00") == "TICK"


def command_name(command: int) -> str:
    entry = mavlink.enums.get("MAV_CMD", {}).get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {command}"


def message_id(name_or_id: str | int) -> int:
    """MAVLink message id for a name such as "ATTITUDE" (or an id, passed through)."""
    if isinstance(name_or_id, int):
        return name_or_id
    try:
        return int(getattr(mavlink, f"MAVLINK_MSG_ID_{name_or_id.upper()}"))
    except AttributeError:
        raise LinkError(f"unknown MAVLink message {name_or_id!r}") from None


def message_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"message {msg_id}"


@dataclass(frozen=True)
class AutopilotIdentity:
    system_id: int
    component_id: int
    dialect: modes.Dialect
    mav_type: int
    autopilot: int


@dataclass(frozen=True)
class HeartbeatState:
    """What the autopilot's latest HEARTBEAT says."""

    custom_mode: int
    base_mode: int
    system_status: int
    mode: modes.ModeInfo | None
    received_s: float  # local monotonic arrival time

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & modes.MODE_FLAG_SAFETY_ARMED)

    @property
    def mode_name(self) -> str:
        return self.mode.name if self.mode is not None else f"unknown({self.custom_mode})"

    @property
    def mode_label(self) -> str:
        return self.mode.label if self.mode is not None else f"custom_mode {self.custom_mode}"

    @property
    def system_status_name(self) -> str:
        return SYSTEM_STATUS_NAMES.get(self.system_status, str(self.system_status))


@dataclass
class CommandResult:
    """Outcome of one command: the autopilot's answer, what it said, and the confirmation."""

    command: int
    result: int | None  # MAV_RESULT of the last ACK, None if no ACK arrived
    attempts: int
    elapsed_s: float
    statustexts: list[tuple[int, str]] = field(default_factory=list)
    confirmed: bool | None = None  # HEARTBEAT/state shows the change (None: not checked)
    detail: str = ""  # e.g. "mode is now AUTO.LOITER" or why confirmation failed

    @property
    def accepted(self) -> bool:
        return self.result == RESULT_ACCEPTED

    @property
    def timed_out(self) -> bool:
        return self.result is None

    @property
    def ok(self) -> bool:
        """Accepted, and confirmed where a confirmation was asked for."""
        return self.accepted and self.confirmed is not False

    @property
    def result_name(self) -> str:
        if self.result is None:
            return "NO_ANSWER"
        return RESULT_NAMES.get(self.result, str(self.result))

    @property
    def command_name(self) -> str:
        return command_name(self.command)

    def describe(self) -> str:
        """One or two lines a pilot understands."""
        if self.result is None:
            text = (f"{self.command_name}: no answer from the autopilot after {self.attempts} "
                    f"tries in {self.elapsed_s:.1f} s")
        else:
            text = f"{self.command_name}: {self.result_name}"
        if self.statustexts:
            text += " - autopilot says: " + " | ".join(t for _, t in self.statustexts)
        if self.detail:
            text += f" ({self.detail})"
        return text

    def to_dict(self) -> dict[str, Any]:
        return {
            "command": self.command, "command_name": self.command_name, "result": self.result,
            "result_name": self.result_name, "attempts": self.attempts,
            "elapsed_s": round(self.elapsed_s, 3),
            "statustexts": [[s, t] for s, t in self.statustexts],
            "confirmed": self.confirmed, "detail": self.detail,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CommandResult:
        return cls(
            command=int(d.get("command", 0)), result=d.get("result"),
            attempts=int(d.get("attempts", 0)), elapsed_s=float(d.get("elapsed_s", 0.0)),
            statustexts=[(int(s), str(t)) for s, t in d.get("statustexts", [])],
            confirmed=d.get("confirmed"), detail=str(d.get("detail", "")),
        )


@dataclass(frozen=True)
class StreamCheck:
    """One requested stream: what was asked, what the autopilot said, what arrived."""

    name: str
    requested_hz: float
    result: int | None
    measured_hz: float
    min_fraction: float = 0.8

    @property
    def ok(self) -> bool:
        return self.result == RESULT_ACCEPTED and (
            self.measured_hz >= self.min_fraction * self.requested_hz)


@dataclass
class LinkCounters:
    received: int = 0
    sent: int = 0
    bad_crc: int = 0
    garbage: int = 0  # bytes that were not MAVLink (bad prefix, bad length...)
    unknown_messages: int = 0  # valid frames of message ids our dialect lacks
    other_systems: int = 0  # messages from a system id other than the autopilot's
    other_components: int = 0  # same system, not the autopilot (e.g. a camera, a gimbal)
    ignored_heartbeats: int = 0  # HEARTBEATs of GCS / onboard computers / other autopilots
    callback_errors: int = 0
    send_dropped: int = 0  # sends after the link was lost
    reopen_attempts: int = 0  # tries to reopen a lost link
    reopens: int = 0  # lost links reopened
    reboots: int = 0  # autopilot reboots seen (time_boot_ms went back)
    stream_restores: int = 0  # times the requested streams were asked for again
    gate_overflows: int = 0  # tick gate opened because nothing released it (a bug)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _RateTracker:
    """Arrival times of one message type, for a rate estimate over the last `window_s`."""

    __slots__ = ("times",)

    def __init__(self) -> None:
        self.times: deque[float] = deque(maxlen=512)

    def add(self, t: float) -> None:
        self.times.append(t)

    def rate_hz(self, now: float, window_s: float = 2.0) -> float:
        recent = [t for t in self.times if now - t <= window_s]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0


Callback = Callable[[Any], None]


class MavlinkLink:
    """An asyncio-friendly MAVLink connection to one autopilot. Use from one event loop."""

    def __init__(
        self,
        url: str = "udpin:0.0.0.0:14540",
        *,
        baud: int | None = None,
        source_system: int = 0,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        autopilot_system: int = 0,
        clock: Callable[[], float] = time.monotonic,
        heartbeat_period_s: float = 1.0,
        timesync_period_s: float = 1.0,
        reopen: bool = True,
        heartbeat_gap_s: float = HEARTBEAT_GAP_S,
    ) -> None:
        """`source_system` 0 = adopt the autopilot's system id (MAVLINK.md 4.1);
        `autopilot_system` 0 = the first autopilot heard; `reopen`: reopen a lost link."""
        self.parsed: ParsedUrl = parse_connection_url(url, baud)
        self.url = url
        self._configured_source_system = source_system
        self.source_component = source_component
        self.autopilot_system = autopilot_system
        self._clock = clock
        self._t0 = clock()
        self.heartbeat_period_s = heartbeat_period_s
        self.timesync_period_s = timesync_period_s
        self.heartbeat_system_status = MAV_STATE_ACTIVE

        self.identity: AutopilotIdentity | None = None
        self.heartbeat: HeartbeatState | None = None
        # (mode name, link time) of the last DO_SET_MODE the autopilot ACCEPTED from us: the
        # mode it flies now, known up to a second before a HEARTBEAT shows it
        self.mode_accepted: tuple[str, float] | None = None
        self._mode_requested: str | None = None  # the mode of our last DO_SET_MODE
        self.counters = LinkCounters()
        self.autopilot_clock = AutopilotClock()
        self.closed_reason: str | None = None

        self._conn: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._reader_fd: int | None = None
        self._last: dict[str, tuple[Any, float]] = {}
        self._rates: dict[str, _RateTracker] = {}
        self._callbacks: dict[str, list[Callback]] = {}
        self._queues: dict[str, list[asyncio.Queue]] = {}
        self._ack_waiters: list[tuple[int, asyncio.Future]] = []
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._param_types: dict[str, int] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=200)
        self._assembler = StatustextAssembler()
        self._statustext_id = 0
        self._timesync_sent: deque[int] = deque(maxlen=16)
        self._non_autopilot_heartbeats: dict[tuple[int, int], int] = {}
        self._last_boot_ms: int | None = None
        self.reopen = reopen
        self.heartbeat_gap_s = heartbeat_gap_s
        self.detect_reboots = True  # off for a lockstep simulation (its time is the tick's)
        self._boot_ms_by_type: dict[str, int] = {}
        self._streams: dict[int, float] = {}  # msg id -> rate asked for (Hz), for restores
        self._restart_callbacks: list[Callable[[str], None]] = []
        self._restore_task: asyncio.Task | None = None
        self._reopen_task: asyncio.Task | None = None
        self._restore_on_heartbeat = False
        self._closing = False
        self._raw_callbacks: list[Callable[[bytes], None]] = []
        self._lazy_decoder = mavlink.MAVLink(None)  # decodes RawFrames on demand (`last`)
        # Tick gate (a pipelined lockstep peer, docs/LOCKSTEP.md): after a TICK marker,
        # what follows belongs to the next tick and waits until `release_tick_gate()`.
        self.tick_gate = False
        self._gate_closed = False
        self._gated: deque[Any] = deque()

    # ------------------------------------------------------------------------ lifecycle

    @property
    def source_system(self) -> int:
        if self._configured_source_system:
            return self._configured_source_system
        return self.identity.system_id if self.identity else 1

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def now(self) -> float:
        return self._clock()

    def time_boot_ms(self) -> int:
        """Our own time since the link started, ms (for time_boot_ms fields we send)."""
        return int((self._clock() - self._t0) * 1000) & 0xFFFFFFFF

    async def open(self) -> None:
        """Open the connection and start the HEARTBEAT; raises LinkError with the reason."""
        if self._conn is not None:
            return
        self._loop = asyncio.get_running_loop()
        p = self.parsed
        if p.is_serial:
            try:
                import serial  # noqa: F401
            except ImportError:
                raise LinkError(
                    f"serial link {p.device}: the 'pyserial' package is not installed "
                    "(pip install pyserial)") from None
            if not os.path.exists(p.device):
                raise LinkError(f"serial port {p.device} does not exist (is the flight "
                                "controller plugged in / the UART enabled?)")

        self._closing = False
        self._conn = await self._connect()
        self._attach_reader()
        self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="mavlink-hb"))
        log.info("link open on %s (sending as %d/%d)", self.url, self.source_system,
                 self.source_component)

    async def _connect(self, tcp_retries: int = 1) -> Any:
        """A new pymavlink connection for our URL (blocking work in a thread); LinkError.
        `tcp_retries`: pymavlink's own retries (1 s apart) of a refused TCP connection."""
        p = self.parsed
        if p.is_serial and not os.path.exists(p.device):
            raise LinkError(f"serial port {p.device} does not exist (is the flight "
                            "controller plugged in / the UART enabled?)")
        src_system = self.source_system

        def connect():
            kwargs: dict[str, Any] = dict(
                source_system=src_system, source_component=self.source_component,
                autoreconnect=False, robust_parsing=True)
            if p.is_serial:
                kwargs["baud"] = p.baud
            if p.kind == "tcp":
                kwargs["retries"] = tcp_retries
            return mavutil.mavlink_connection(p.device, **kwargs)

        assert self._loop is not None
        try:
            return await self._loop.run_in_executor(None, connect)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from None
        except Exception as exc:  # pymavlink/pyserial raise their own types
            raise LinkError(f"cannot open {self.url}: {type(exc).__name__}: {exc}") from None

    def _attach_reader(self) -> None:
        assert self._loop is not None
        fd = getattr(self._conn, "fd", None)
        if isinstance(fd, int) and fd >= 0:
            self._reader_fd = fd
            self._loop.add_reader(fd, self._on_readable)
        else:
            self._tasks.append(asyncio.create_task(self._poll_loop(), name="mavlink-poll"))

    async def _reopen_loop(self) -> None:
        """Reopen a lost link with backoff until it works or the link is closed by us."""
        attempt = 0
        while not self._closing:
            await asyncio.sleep(REOPEN_BACKOFF_S[min(attempt, len(REOPEN_BACKOFF_S) - 1)])
            attempt += 1
            self.counters.reopen_attempts += 1
            try:
                conn = await self._connect(tcp_retries=0)  # the backoff paces the attempts
            except LinkError as exc:
                if attempt in (1, 10) or attempt % 60 == 0:
                    log.warning("link %s: reopen attempt %d failed: %s", self.url, attempt, exc)
                continue
            if self._closing:
                with contextlib.suppress(Exception):
                    conn.close()
                return
            old, self._conn = self._conn, conn
            with contextlib.suppress(Exception):
                old.close()
            if self.identity is not None and not self._configured_source_system:
                conn.mav.srcSystem = self.identity.system_id
            self._attach_reader()
            self.closed_reason = None
            self.counters.reopens += 1
            self._restore_on_heartbeat = True  # the peer may be a rebooted autopilot
            log.warning("link %s reopened after %d attempt(s)", self.url, attempt)
            return

    async def close(self) -> None:
        """Stop the HEARTBEAT and the reader, close the port. Safe to call twice."""
        self._closing = True
        tasks = [task for task in (self._reopen_task, self._restore_task, *self._tasks)
                 if task is not None and not task.done()]
        for task in tasks:
            task.cancel()
        if tasks:
            # Bounded: a task that ignored its cancel is logged, the port is closed anyway.
            _, still_running = await asyncio.wait(tasks, timeout=CLOSE_TASKS_TIMEOUT_S)
            for task in still_running:
                log.error("link task %s did not stop within %g s", task.get_name(),
                          CLOSE_TASKS_TIMEOUT_S)
        for task in (self._reopen_task, self._restore_task, *self._tasks):
            if task is not None and task.done() and not task.cancelled():
                task.exception()  # retrieved, so asyncio does not report it at exit
        self._reopen_task = self._restore_task = None
        self._tasks.clear()
        if self._reader_fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._reader_fd)
            self._reader_fd = None
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None
        for _, fut in self._ack_waiters:
            if not fut.done():
                fut.cancel()
        self._ack_waiters.clear()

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
        if self._conn is None:
            await self.open()
        deadline = self.now() + timeout_s
        next_note = self.now() + 2.0
        while self.identity is None:
            now = self.now()
            if now >= deadline:
                raise NoAutopilot(self._no_autopilot_message(timeout_s))
            if progress is not None and now >= next_note:
                progress(f"waiting for an autopilot HEARTBEAT on {self.url} ...")
                next_note = now + 2.0
            await asyncio.sleep(min(0.02, max(0.0, deadline - now)))
        return self.identity

    def _no_autopilot_message(self, timeout_s: float) -> str:
        text = f"no autopilot HEARTBEAT on {self.url} within {timeout_s:g} s."
        if self._non_autopilot_heartbeats:
            heard = ", ".join(f"{s}/{c} ({n}x)"
                              for (s, c), n in self._non_autopilot_heartbeats.items())
            text += f" Heard heartbeats only from non-autopilots (system/component): {heard}."
            if self.autopilot_system:
                text += f" Looking for autopilot system id {self.autopilot_system}."
        elif self.counters.garbage or self.counters.bad_crc:
            text += (f" Bytes arrived but were not valid MAVLink ({self.counters.garbage} "
                     f"garbage, {self.counters.bad_crc} bad CRC): wrong baud rate, or the port "
                     "does not speak MAVLink 2?")
        elif self.parsed.kind == "udpin":
            text += (f" Nothing arrived on UDP port {self.parsed.port}: is the autopilot (or "
                     f"`ibvs sim`) running and sending to this port?")
        elif self.parsed.is_serial:
            text += (" Nothing arrived: check the cable (TX to RX), the baud rate, and that "
                     "the flight controller port runs MAVLink (PX4 MAV_x_CONFIG, ArduPilot "
                     "SERIALx_PROTOCOL = 2).")
        else:
            text += " Nothing arrived: is the autopilot running and reachable?"
        return text

    # ------------------------------------------------------------------------- receiving

    async def _poll_loop(self) -> None:
        while True:
            self._on_readable()
            await asyncio.sleep(0.002)

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        if self.parsed.kind == "tcp" and self._peer_closed(conn):
            self._link_lost("the TCP peer closed the connection")
            return
        udp = self.parsed.kind in ("udpin", "udpout")
        for _ in range(500):  # bounded: never starve the loop under a flood
            try:
                msgs = self._read_datagram(conn) if udp else [conn.recv_msg()]
            except (OSError, ValueError) as exc:
                self._link_lost(f"read error: {exc}")
                return
            except Exception as exc:  # a malformed frame must not kill the link
                self.counters.garbage += 1
                log.debug("pymavlink raised on receive: %r", exc)
                continue
            if not msgs or msgs[0] is None:
                break
            if self.tick_gate:
                self._handle_gated(msgs)
                continue
            for msg in msgs:
                self._handle(msg)
        else:
            if self._loop is not None:
                self._loop.call_soon(self._on_readable)  # more may be buffered

    GATE_LIMIT = 20_000  # messages held behind a closed tick gate before it fails open

    def _handle_gated(self, msgs: Iterable[Any]) -> None:
        """Tick gate on: handle messages up to and including a TICK marker, then hold the
        rest (the stand-in's next tick) until the service has stepped this one."""
        for msg in msgs:
            if self._gate_closed:
                self._gated.append(msg)
                if len(self._gated) > self.GATE_LIMIT:
                    log.warning("tick gate: %d messages held and no release; opening it",
                                len(self._gated))
                    self.counters.gate_overflows += 1
                    self.release_tick_gate(everything=True)
                continue
            self._handle(msg)
            if _is_tick_marker(msg) and self._from_identified_autopilot(msg):
                self._gate_closed = True

    def _from_identified_autopilot(self, msg: Any) -> bool:
        ident = self.identity
        return ident is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (
            ident.system_id, ident.component_id)

    def release_tick_gate(self, everything: bool = False) -> None:
        """The service stepped the last tick: handle what was held, up to the next marker
        (`everything`: all of it, and leave the gate open)."""
        self._gate_closed = False
        held, self._gated = self._gated, deque()
        if everything:
            for msg in held:
                self._handle(msg)
            return
        self._handle_gated(held)

    @staticmethod
    def _peer_closed(conn: Any) -> bool:
        """A readable TCP socket with nothing to peek at is a closed peer (checked before
        pymavlink's recv, which would print and retry on every EOF)."""
        sock = getattr(conn, "port", None)
        if sock is None:
            return True
        try:
            return sock.recv(1, socket.MSG_PEEK) == b""
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True

    def _read_datagram(self, conn: Any) -> list[Any]:
        """Parse one UDP datagram completely (what mavudp.recv_msg does one frame at a time).

        A frame never spans datagrams, so bytes left over are junk and are dropped. Without
        this, junk ending in a start byte (0xFE/0xFD) makes pymavlink's parser swallow up to
        280 bytes of the good frames that follow.
        """
        conn.pre_message()
        data = conn.recv()
        if not data:
            return []
        if conn.first_byte:
            conn.auto_mavlink_version(data)
        mav = conn.mav
        fast = self._read_clean_datagram(mav, data)
        if fast is not None:
            return fast
        msgs = mav.parse_buffer(data) or []
        if mav.buf_len() > 0:
            self.counters.garbage += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for msg in msgs:
            conn.post_message(msg)
        return msgs

    def _read_clean_datagram(self, mav: Any, data: bytes) -> list[Any] | None:
        """The usual datagram, cheaply: unsigned MAVLink 2 frames back to back filling it
        exactly, every CRC good. Frames of types nobody reads (no subscriber, not used by
        the link) stay undecoded `RawFrame`s; the rest are decoded by pymavlink as before
        (without mavutil's `post_message` bookkeeping, which nothing here reads). None: the
        datagram is anything else (garbage, MAVLink 1, signing, a bad CRC, an unknown
        type), and the caller parses it the general way, counting what is wrong."""
        view = memoryview(data)
        size = len(data)
        spans: list[tuple[int, int, int]] = []
        pos = 0
        while pos < size:
            if size - pos < MAVLINK2_HEADER_LEN + 2 or data[pos] != MAVLINK2_MAGIC:
                return None
            if data[pos + 2] & MAVLINK_IFLAG_SIGNED:
                return None
            end = pos + MAVLINK2_HEADER_LEN + data[pos + 1] + 2
            if end > size:
                return None
            msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
            crc_extra = _CRC_EXTRA.get(msg_id)
            if crc_extra is None:
                return None
            # pymavlink's CRC (native with fastcrc): header after the magic, payload, extra
            crc = mavlink.x25crc(data[pos + 1:end - 2] + crc_extra).crc
            if crc != data[end - 2] | data[end - 1] << 8:
                return None
            spans.append((msg_id, pos, end))
            pos = end
        out: list[Any] = []
        for msg_id, start, end in spans:
            name = _MSG_NAMES[msg_id]
            if self._wants_decoded(name, data[start + 5], data[start + 6]):
                out.append(mav.decode(bytearray(view[start:end])))
            else:
                out.append(RawFrame(msg_id, name, bytes(view[start:end])))
        return out

    def _wants_decoded(self, name: str, src_system: int, src_component: int) -> bool:
        """Whether a frame of type `name` from that source must become a message object."""
        ident = self.identity
        if ident is None or (src_system, src_component) != (ident.system_id,
                                                            ident.component_id):
            return True  # identification and the "@any" subscribers take decoded messages
        return bool(name in LINK_DECODES or self._callbacks.get(name)
                    or self._queues.get(name) or self._callbacks.get("*")
                    or self._queues.get("*"))

    def _handle_raw(self, frame: RawFrame) -> None:
        """An undecoded frame from the autopilot: counted, cached, timed, logged raw."""
        now = self.now()
        self.counters.received += 1
        self._last[frame.name] = (frame, now)
        tracker = self._rates.get(frame.name)
        if tracker is None:
            tracker = self._rates[frame.name] = _RateTracker()
        tracker.add(now)
        self._dispatch_raw(frame.data)

    def _notify(self, callbacks, arg: Any, what: str) -> None:
        """Call each subscriber with arg; one that raises is counted and logged, not fatal.
        Iterates over a copy: a callback may unsubscribe itself."""
        for cb in tuple(callbacks):
            try:
                cb(arg)
            except Exception:
                self.counters.callback_errors += 1
                log.exception("%s subscriber raised", what)

    def _dispatch_raw(self, data: bytes) -> None:
        self._notify(self._raw_callbacks, data, "raw-frame")

    def _link_lost(self, reason: str) -> None:
        if self.closed_reason is None:
            log.error("link %s lost: %s", self.url, reason)
        self.closed_reason = reason
        if self._reader_fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._reader_fd)
            self._reader_fd = None
        if (self.reopen and not self._closing and self._loop is not None
                and self.parsed.kind not in ("udpin", "udpout")
                and (self._reopen_task is None or self._reopen_task.done())):
            # UDP has no connection to lose; TCP and serial are reopened.
            with contextlib.suppress(Exception):
                self._conn.close()  # a closed socket stays quiet (closed_reason drops sends)
            self._reopen_task = self._loop.create_task(self._reopen_loop(), name="mavlink-reopen")

    def _handle(self, msg: Any) -> None:
        if type(msg) is RawFrame:
            self._handle_raw(msg)
            return
        now = self.now()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:
                self.counters.bad_crc += 1
            else:
                self.counters.garbage += 1
            return
        if mtype.startswith("UNKNOWN"):
            self.counters.unknown_messages += 1
            return
        self.counters.received += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT" and self.identity is None:
            self._maybe_identify(msg, src)
        ident = self.identity
        if ident is None:
            return
        if src != (ident.system_id, ident.component_id):
            if src[0] != ident.system_id:
                self.counters.other_systems += 1
            elif src[1] != self.source_component:
                self.counters.other_components += 1
            if mtype == "HEARTBEAT":
                self.counters.ignored_heartbeats += 1
            self._dispatch_any_source(mtype, msg)
            return
        self._from_autopilot(mtype, msg, now)

    def _maybe_identify(self, msg: Any, src: tuple[int, int]) -> None:
        is_autopilot = (
            src[1] == MAV_COMP_ID_AUTOPILOT1
            and msg.autopilot in AUTOPILOT_DIALECT_IDS
            and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)
            and (self.autopilot_system == 0 or src[0] == self.autopilot_system)
        )
        if not is_autopilot:
            self._non_autopilot_heartbeats[src] = self._non_autopilot_heartbeats.get(src, 0) + 1
            self.counters.ignored_heartbeats += 1
            return
        dialect = modes.dialect_from_autopilot(msg.autopilot)
        self.identity = AutopilotIdentity(src[0], src[1], dialect, msg.type, msg.autopilot)
        if not self._configured_source_system and self._conn is not None:
            self._conn.mav.srcSystem = src[0]  # share the vehicle's system id (4.1)
        log.info("autopilot found: system %d component %d, %s, MAV_TYPE %d", src[0], src[1],
                 dialect, msg.type)

    def _from_autopilot(self, mtype: str, msg: Any, now: float) -> None:
        ident = self.identity
        assert ident is not None
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self._check_reboot(mtype, int(boot_ms))
        if mtype == "HEARTBEAT":
            previous = self.heartbeat
            if self._restore_on_heartbeat:
                self._restore_on_heartbeat = False
                self._autopilot_restarted("the link was reopened")
            elif previous is not None and now - previous.received_s > self.heartbeat_gap_s:
                self._autopilot_restarted(
                    f"the autopilot is heard again after {now - previous.received_s:.1f} s "
                    "without a HEARTBEAT")
            self.heartbeat = HeartbeatState(
                custom_mode=int(msg.custom_mode), base_mode=int(msg.base_mode),
                system_status=int(msg.system_status),
                mode=modes.from_custom_mode(ident.dialect, msg.custom_mode), received_s=now)
        elif mtype == "COMMAND_ACK":
            self._on_ack(msg)
        elif mtype == "STATUSTEXT":
            done = self._assembler.add((msg.get_srcSystem(), msg.get_srcComponent()),
                                       msg.severity, msg.text, getattr(msg, "id", 0),
                                       getattr(msg, "chunk_seq", 0), now)
            if done is None:
                return  # wait for the rest of a chunked text
            severity, text = done
            self._statustexts.append((now, severity, text))
            level = logging.ERROR if severity <= 3 else logging.INFO
            log.log(level, "autopilot: %s", text)
        elif mtype == "TIMESYNC":
            self._on_timesync(msg, now)
        elif mtype in ("SYSTEM_TIME", "ATTITUDE"):
            self._on_time_boot(int(msg.time_boot_ms), now)
        elif mtype == "PARAM_VALUE":
            self._param_types[msg.param_id] = int(msg.param_type)
        self._last[mtype] = (msg, now)
        tracker = self._rates.get(mtype)
        if tracker is None:
            tracker = self._rates[mtype] = _RateTracker()
        tracker.add(now)
        self._dispatch(mtype, msg)

    def _on_time_boot(self, boot_ms: int, now: float) -> None:
        if self._last_boot_ms is not None and boot_ms + REBOOT_TIME_STEP_MS < self._last_boot_ms:
            self.autopilot_clock.reset()  # normally done by _check_reboot already
        self._last_boot_ms = boot_ms
        self.autopilot_clock.add_one_way(boot_ms / 1000.0, now)

    # ------------------------------------------------------------------ reboots, restores

    def _check_reboot(self, mtype: str, boot_ms: int) -> None:
        """time_boot_ms of one message type going back by more than a second: a reboot.
        (Compared per type: out-of-order UDP and types stamped at different moments never
        look like one.)"""
        if not self.detect_reboots:
            return
        last = self._boot_ms_by_type.get(mtype)
        self._boot_ms_by_type[mtype] = boot_ms
        if last is None or boot_ms + REBOOT_TIME_STEP_MS >= last:
            return
        log.warning("autopilot time went backwards (%s %d -> %d ms): it rebooted", mtype,
                    last, boot_ms)
        self.counters.reboots += 1
        self.autopilot_clock.reset()
        self._last_boot_ms = None
        self._boot_ms_by_type = {mtype: boot_ms}
        self._autopilot_restarted(f"the autopilot rebooted ({mtype} time went from "
                                  f"{last} to {boot_ms} ms)")

    def on_autopilot_restart(self, callback: Callable[[str], None]) -> Callable[[], None]:
        """Call `callback(reason)` when the autopilot rebooted or is heard again after a
        HEARTBEAT gap or a reopen (its streams are being re-requested). Returns an
        unsubscribe function."""
        self._restart_callbacks.append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._restart_callbacks.remove(callback)
        return unsubscribe

    def _autopilot_restarted(self, reason: str) -> None:
        self._notify(self._restart_callbacks, reason, "autopilot-restart")
        if not self._streams or self._loop is None or self._closing:
            return
        if self._restore_task is not None and not self._restore_task.done():
            return  # a restore is already under way
        self._restore_task = self._loop.create_task(self._restore_streams(reason),
                                                    name="mavlink-restore-streams")

    async def _restore_streams(self, reason: str) -> None:
        """Ask again for every stream set before (an autopilot forgets them on reboot)."""
        log.warning("%s: re-requesting %d stream(s)", reason, len(self._streams))
        self.counters.stream_restores += 1
        for msg_id, rate_hz in list(self._streams.items()):
            try:
                res = await self.set_message_interval(msg_id, rate_hz, retries=2)
            except LinkError as exc:
                log.warning("stream %s not restored: %s", message_name(msg_id), exc)
                return
            if not res.accepted:
                log.warning("stream %s at %g Hz: %s", message_name(msg_id), rate_hz,
                            res.result_name)

    def _on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our time (MAVLINK.md 2.4 TIMESYNC)
            self._send(lambda mav: mav.timesync_send(int(now * 1e9), msg.ts1))
        elif msg.ts1 in self._timesync_sent:
            self._timesync_sent.remove(msg.ts1)
            self.autopilot_clock.add_timesync(msg.ts1 / 1e9, msg.tc1 / 1e9, now)

    def _dispatch(self, mtype: str, msg: Any) -> None:
        for key in (mtype, "*"):
            callbacks = self._callbacks.get(key)
            if callbacks:
                self._notify(callbacks, msg, mtype)
            for q in tuple(self._queues.get(key, ())):
                if q.full():
                    with contextlib.suppress(asyncio.QueueEmpty):
                        q.get_nowait()  # keep the newest: an old sample is worth less
                q.put_nowait(msg)
        if self._raw_callbacks:
            self._dispatch_raw(msg.get_msgbuf())

    def _dispatch_any_source(self, mtype: str, msg: Any) -> None:
        callbacks = self._callbacks.get("@any")
        if callbacks:
            self._notify(callbacks, msg, "any-source")
        if self._raw_callbacks:
            self._dispatch_raw(msg.get_msgbuf())

    # --------------------------------------------------------------------- subscriptions

    def subscribe(self, msg_type: str, callback: Callback) -> Callable[[], None]:
        """Call `callback(msg)` for each `msg_type` from the autopilot ("*" = every type;
        "@any" = messages from other systems/components). Returns an unsubscribe function.
        Callbacks run on the event loop and must not block."""
        key = msg_type if msg_type in ("*", "@any") else msg_type.upper()
        self._callbacks.setdefault(key, []).append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._callbacks[key].remove(callback)
        return unsubscribe

    def subscribe_raw(self, callback: Callable[[bytes], None]) -> Callable[[], None]:
        """Call `callback(frame_bytes)` with every valid frame a "*" or "@any" subscriber
        would see, decoded or not, in arrival order (the .tlog): unlike "*", it does not
        make the link decode every message. Returns an unsubscribe function."""
        self._raw_callbacks.append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._raw_callbacks.remove(callback)
        return unsubscribe

    def queue(self, msg_type: str, maxsize: int = 64) -> asyncio.Queue:
        """An asyncio.Queue fed with each `msg_type` from the autopilot (oldest dropped when
        full). Stop it with `unqueue`."""
        q: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        key = msg_type if msg_type == "*" else msg_type.upper()
        self._queues.setdefault(key, []).append(q)
        return q

    def unqueue(self, q: asyncio.Queue) -> None:
        for lst in self._queues.values():
            if q in lst:
                lst.remove(q)

    async def wait_message(self, msg_type: str, timeout_s: float,
                           condition: Callable[[Any], bool] | None = None) -> Any | None:
        """The next `msg_type` from the autopilot satisfying `condition`, or None on timeout."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()

        def on_msg(msg: Any) -> None:
            if not fut.done() and (condition is None or condition(msg)):
                fut.set_result(msg)
        unsubscribe = self.subscribe(msg_type, on_msg)
        try:
            return await wait_within(fut, timeout_s)
        except asyncio.TimeoutError:
            return None
        finally:
            unsubscribe()

    # ----------------------------------------------------------------------- state cache

    def last(self, msg_type: str) -> tuple[Any, float] | None:
        """(latest message of that type from the autopilot, its local arrival time) or None."""
        key = msg_type.upper()
        entry = self._last.get(key)
        if entry is not None and type(entry[0]) is RawFrame:
            # Decoded now that someone asks (it was valid: its CRC was checked on arrival).
            entry = (self._lazy_decoder.decode(bytearray(entry[0].data)), entry[1])
            self._last[key] = entry
        return entry

    def age_s(self, msg_type: str) -> float:
        entry = self._last.get(msg_type.upper())
        return math.inf if entry is None else self.now() - entry[1]

    def heartbeat_age_s(self) -> float:
        return math.inf if self.heartbeat is None else self.now() - self.heartbeat.received_s

    def rate_hz(self, msg_type: str, window_s: float = 2.0) -> float:
        """Recent arrival rate of `msg_type` from the autopilot (0 when stale)."""
        tracker = self._rates.get(msg_type.upper())
        return 0.0 if tracker is None else tracker.rate_hz(self.now(), window_s)

    def message_types(self) -> list[str]:
        return sorted(self._last)

    def statustexts(self, since_s: float = -math.inf) -> list[tuple[int, str]]:
        """(severity, text) of the autopilot's STATUSTEXTs that arrived after `since_s`."""
        return [(s, t) for ts, s, t in self._statustexts if ts >= since_s]

    def landed_state(self) -> int | None:
        entry = self.last("EXTENDED_SYS_STATE")
        return None if entry is None else int(entry[0].landed_state)

    def snapshot(self) -> dict[str, Any]:
        """Status as plain data (for `ibvs status` and the control socket)."""
        hb = self.heartbeat
        ident = self.identity
        return {
            "url": self.url,
            "autopilot": None if ident is None else {
                "system_id": ident.system_id, "component_id": ident.component_id,
                "dialect": ident.dialect, "mav_type": ident.mav_type},
            "heartbeat": None if hb is None else {
                "mode": hb.mode_name, "mode_label": hb.mode_label, "armed": hb.armed,
                "system_status": hb.system_status_name, "custom_mode": hb.custom_mode,
                "age_s": round(self.now() - hb.received_s, 3)},
            "landed_state": LANDED_STATE_NAMES.get(self.landed_state() or 0)
            if self.landed_state() is not None else None,
            "rates_hz": {t: round(self.rate_hz(t), 1) for t in self.message_types()},
            "counters": self.counters.as_dict(),
            "clock_offset_s": None if self.autopilot_clock.estimate() is None
            else round(self.autopilot_clock.estimate().offset_s, 6),
            "link_lost": self.closed_reason,
            "streams_requested_hz": {message_name(i): r for i, r in self._streams.items()},
        }

    # ------------------------------------------------------------------------- sending

    @contextlib.contextmanager
    def batched(self):
        """Messages sent inside go out together: one write, so one UDP datagram while they
        fit (as PX4 and the stand-in batch theirs). Each datagram wakes the receiving
        process; the service sends a step's messages this way, its setpoint last."""
        conn = self._conn
        mav = getattr(conn, "mav", None)
        if mav is None or isinstance(mav.file, _WriteBatch):
            yield  # no connection, or already batching
            return
        batch = _WriteBatch(mav.file)
        mav.file = batch
        try:
            yield
        finally:
            mav.file = batch.target
            try:
                batch.flush()
            except OSError as exc:  # as an unbatched send would: the link is gone
                self._link_lost(f"write error: {exc}")

    def _send(self, fn: Callable[[Any], None]) -> None:
        if self._conn is None:
            raise LinkError("the link is not open")
        if self.closed_reason is not None:
            self.counters.send_dropped += 1  # the port is gone; `closed_reason` says why
            return
        fn(self._conn.mav)
        self.counters.sent += 1

    def _target(self) -> tuple[int, int]:
        if self.identity is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        return self.identity.system_id, self.identity.component_id

    async def _heartbeat_loop(self) -> None:
        next_sync = 0.0
        while True:
            try:
                self._send(lambda mav: mav.heartbeat_send(
                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                    self.heartbeat_system_status))
                now = self.now()
                if self.identity is not None and now >= next_sync:
                    ts1 = int(now * 1e9)
                    self._timesync_sent.append(ts1)
                    self._send(lambda mav, t=ts1: mav.timesync_send(0, t))
                    next_sync = now + self.timesync_period_s
                for severity, text in self._assembler.expire(now):
                    self._statustexts.append((now, severity, text))
            except LinkError:
                return
            except Exception:
                log.exception("heartbeat send failed")
            await asyncio.sleep(self.heartbeat_period_s)

    def send_attitude_target(
        self,
        time_boot_ms: int,
        quat_wxyz: Sequence[float],
        thrust: float,
        body_rates: Sequence[float] | None = None,
        type_mask: int | None = None,
    ) -> None:
        """SET_ATTITUDE_TARGET to the autopilot. Never sends NaN: raises ValueError instead.

        quat_wxyz: body->NED attitude (normalised here; it must not be near zero).
        thrust: normalised collective thrust, clamped to [0, 1].
        body_rates: (p, q, r) rad/s FRD feed-forward; None = rates ignored.
        type_mask: default 7 (attitude + thrust) without rates, 0 with rates.
        """
        q = [float(v) for v in quat_wxyz]
        rates = [0.0, 0.0, 0.0] if body_rates is None else [float(v) for v in body_rates]
        values = [*q, *rates, float(thrust)]
        if len(q) != 4 or len(rates) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"refusing a non-finite or malformed attitude setpoint: q={q} "
                             f"rates={rates} thrust={thrust}")
        norm = math.sqrt(sum(v * v for v in q))
        if norm < 0.5:
            raise ValueError(f"attitude quaternion {q} is not a rotation (norm {norm:.3f})")
        q = [v / norm for v in q]
        if type_mask is None:
            type_mask = 7 if body_rates is None else 0
        thrust_c = min(1.0, max(0.0, float(thrust)))
        ts, tc = self._target()
        self._send(lambda mav: mav.set_attitude_target_send(
            int(time_boot_ms) & 0xFFFFFFFF, ts, tc, int(type_mask), q,
            rates[0], rates[1], rates[2], thrust_c))

    def send_statustext(self, severity: int, text: str) -> int:
        """STATUSTEXT from the companion, chunked per MAVLink 2 rules. Returns chunks sent."""
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = chunk_text(text, self._statustext_id)
        for data, sid, seq in chunks:
            self._send(lambda mav, d=data, i=sid, s=seq: mav.statustext_send(
                int(severity), d.ljust(50, b"\x00"), i, s))
        return len(chunks)

    def send_named_value_float(self, time_boot_ms: int, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name up to 10 ASCII characters) for ground-station plots."""
        raw = name.encode("ascii", errors="replace")
        if not 0 < len(raw) <= 10:
            raise ValueError(f"NAMED_VALUE_FLOAT name must be 1..10 characters, got {name!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"NAMED_VALUE_FLOAT {name} is not finite: {value}")
        self._send(lambda mav: mav.named_value_float_send(
            int(time_boot_ms) & 0xFFFFFFFF, raw.ljust(10, b"\x00"), float(value)))

    def send_named_value_int(self, time_boot_ms: int, name: str, value: int) -> None:
        """NAMED_VALUE_INT (name up to 10 ASCII characters), e.g. a state or a counter."""
        raw = name.encode("ascii", errors="replace")
        if not 0 < len(raw) <= 10:
            raise ValueError(f"NAMED_VALUE_INT name must be 1..10 characters, got {name!r}")
        self._send(lambda mav: mav.named_value_int_send(
            int(time_boot_ms) & 0xFFFFFFFF, raw.ljust(10, b"\x00"), int(value)))

    # ------------------------------------------------------------------------ commands

    def _on_ack(self, msg: Any) -> None:
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if tsys not in (0, self.source_system) or tcomp not in (0, self.source_component):
            return  # an ACK for another client on the same link
        if (msg.command == CMD_DO_SET_MODE and int(msg.result) == RESULT_ACCEPTED
                and self._mode_requested is not None):
            # noted here, as the ACK is handled, not when set_mode() resumes: a lockstep
            # run then knows it at the same tick every time
            self.mode_accepted = (self._mode_requested, self.now())
        for command, fut in list(self._ack_waiters):
            if command == msg.command and not fut.done():
                fut.set_result(msg)

    async def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        ack_timeout_s: float = 1.0,
        retries: int = 3,
        in_progress_timeout_s: float = 5.0,
        temporarily_rejected_retries: int = 0,
        statustext_grace_s: float = 0.3,
    ) -> CommandResult:
        """Send COMMAND_LONG and await its COMMAND_ACK (MAVLINK.md 4.3, command discipline).

        Resends after `ack_timeout_s` without an answer, at most `retries` times, with
        `confirmation` counting up. IN_PROGRESS keeps waiting up to `in_progress_timeout_s`.
        TEMPORARILY_REJECTED is retried after 0.5 s `temporarily_rejected_retries` times.
        On a refusal the STATUSTEXTs the autopilot sent with it are in the result.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes 7 params, got {len(params)}")
        ts, tc = self._target()
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        async with lock:
            loop = asyncio.get_running_loop()
            start = self.now()
            attempts = 0
            confirmation = 0
            result: int | None = None
            rejected_left = temporarily_rejected_retries
            sends_left = retries + 1
            while sends_left > 0:
                fut: asyncio.Future = loop.create_future()
                waiter = (command, fut)
                self._ack_waiters.append(waiter)
                try:
                    self._send(lambda mav, c=confirmation: mav.command_long_send(
                        ts, tc, command, c, *p))
                    attempts += 1
                    sends_left -= 1
                    confirmation = min(confirmation + 1, 255)
                    ack = await self._await_ack(fut, ack_timeout_s, in_progress_timeout_s,
                                                command)
                finally:
                    with contextlib.suppress(ValueError):
                        self._ack_waiters.remove(waiter)
                if ack is None:
                    continue  # no answer: resend
                result = int(ack.result)
                if result == RESULT_TEMPORARILY_REJECTED and rejected_left > 0:
                    rejected_left -= 1
                    sends_left = max(sends_left, 1)
                    await asyncio.sleep(0.5)
                    continue
                break
            if result not in (None, RESULT_ACCEPTED) and statustext_grace_s > 0:
                await asyncio.sleep(statustext_grace_s)  # PX4 sends the reason around the ACK
            texts = self.statustexts(since_s=start - 0.05)
            return CommandResult(command, result, attempts, self.now() - start,
                                 texts if result != RESULT_ACCEPTED else
                                 [t for t in texts if t[0] <= 4])

    async def _await_ack(self, fut: asyncio.Future, ack_timeout_s: float,
                         in_progress_timeout_s: float, command: int) -> Any | None:
        try:
            ack = await wait_within(asyncio.shield(fut), ack_timeout_s)
        except asyncio.TimeoutError:
            return None
        if int(ack.result) != RESULT_IN_PROGRESS:
            return ack
        deadline = self.now() + in_progress_timeout_s
        while self.now() < deadline:  # IN_PROGRESS: the final ACK follows, no resend
            fut2: asyncio.Future = asyncio.get_running_loop().create_future()
            waiter = (command, fut2)
            self._ack_waiters.append(waiter)
            try:
                ack2 = await wait_within(fut2, max(0.01, deadline - self.now()))
            except asyncio.TimeoutError:
                return ack
            finally:
                with contextlib.suppress(ValueError):
                    self._ack_waiters.remove(waiter)
            if int(ack2.result) != RESULT_IN_PROGRESS:
                return ack2
        return ack

    async def wait_heartbeat_state(self, predicate: Callable[[HeartbeatState], bool],
                                   timeout_s: float) -> HeartbeatState | None:
        """The first autopilot HEARTBEAT (current one included) satisfying `predicate`."""
        if self.heartbeat is not None and predicate(self.heartbeat):
            return self.heartbeat
        deadline = self.now() + timeout_s
        while self.now() < deadline:
            msg = await self.wait_message("HEARTBEAT", max(0.01, deadline - self.now()))
            if msg is None:
                break
            if self.heartbeat is not None and predicate(self.heartbeat):
                return self.heartbeat
        return None

    def resolve_mode(self, name: str) -> modes.ModeInfo:
        """A mode name/alias of the connected autopilot's dialect (raises modes.ModeError)."""
        if self.identity is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        return modes.resolve(self.identity.dialect, name)

    async def set_mode(self, name: str, *, confirm_timeout_s: float = 3.0,
                       **command_kwargs: Any) -> CommandResult:
        """DO_SET_MODE to `name` (canonical name, alias or label of this dialect), then wait
        until the HEARTBEAT shows it. Raises modes.ModeError for an unknown name."""
        info = self.resolve_mode(name)
        p1, p2, p3 = info.set_mode_params()
        if self.heartbeat is not None and self.heartbeat.armed:
            p1 = float(int(p1) | modes.MODE_FLAG_SAFETY_ARMED)  # as MAVSDK / QGC send it
        self._mode_requested = info.name
        res = await self.command_long(CMD_DO_SET_MODE, [p1, p2, p3], **command_kwargs)
        if res.accepted:
            hb = await self.wait_heartbeat_state(
                lambda h: h.mode is not None and h.mode.name == info.name, confirm_timeout_s)
            res.confirmed = hb is not None
            now_label = self.heartbeat.mode_label if self.heartbeat else "unknown"
            res.detail = (f"mode is now {info.label}" if hb is not None else
                          f"accepted, but the HEARTBEAT still shows {now_label} after "
                          f"{confirm_timeout_s:g} s")
        return res

    async def arm(self, force: bool = False, *, confirm_timeout_s: float = 3.0,
                  **command_kwargs: Any) -> CommandResult:
        magic = 0.0
        if force:
            dialect = self.identity.dialect if self.identity else "px4"
            magic = float(PX4_FORCE_MAGIC if dialect == "px4" else ARDUPILOT_FORCE_ARM_MAGIC)
        return await self._arm_disarm(True, magic, confirm_timeout_s, command_kwargs)

    async def disarm(self, force: bool = False, *, confirm_timeout_s: float = 3.0,
                     **command_kwargs: Any) -> CommandResult:
        return await self._arm_disarm(False, float(PX4_FORCE_MAGIC) if force else 0.0,
                                      confirm_timeout_s, command_kwargs)

    async def _arm_disarm(self, arm: bool, magic: float, confirm_timeout_s: float,
                          command_kwargs: dict) -> CommandResult:
        res = await self.command_long(CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0, magic],
                                      **command_kwargs)
        if res.accepted:
            hb = await self.wait_heartbeat_state(lambda h: h.armed == arm, confirm_timeout_s)
            res.confirmed = hb is not None
            word = "armed" if arm else "disarmed"
            res.detail = (f"vehicle is {word}" if hb is not None else
                          f"accepted, but the HEARTBEAT does not show {word} after "
                          f"{confirm_timeout_s:g} s")
        return res

    async def takeoff(self, alt_m: float, *, confirm_timeout_s: float = 5.0,
                      **command_kwargs: Any) -> CommandResult:
        """Take off to `alt_m` above home, the way each autopilot expects it.

        PX4: MIS_TAKEOFF_ALT := alt_m, then NAV_TAKEOFF with NaN params (p7 would be AMSL).
        ArduPilot: NAV_TAKEOFF p7 = alt_m (needs an armed vehicle in GUIDED).
        Confirmed when the mode shows TAKEOFF or EXTENDED_SYS_STATE shows taking off / in air.
        """
        if not (math.isfinite(alt_m) and 0.5 <= alt_m <= 500.0):
            raise ValueError(f"takeoff altitude must be 0.5..500 m, got {alt_m}")
        ident = self.identity
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        if self.age_s("EXTENDED_SYS_STATE") > 2.0:
            with contextlib.suppress(LinkError):
                await self.set_message_interval("EXTENDED_SYS_STATE", 5.0)
        if ident.dialect == "px4":
            try:
                await self.param_set("MIS_TAKEOFF_ALT", float(alt_m), PARAM_REAL32)
            except LinkError as exc:
                log.warning("could not set MIS_TAKEOFF_ALT: %s", exc)
            nan = float("nan")
            params = [nan, nan, nan, nan, nan, nan, nan]
        else:
            params = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(alt_m)]
        res = await self.command_long(CMD_NAV_TAKEOFF, params, **command_kwargs)
        if res.accepted:
            deadline = self.now() + confirm_timeout_s
            ok = False
            while self.now() < deadline and not ok:
                hb = self.heartbeat
                landed = self.landed_state()
                ok = (hb is not None and hb.mode is not None and hb.mode.name == "takeoff") or (
                    landed in (2, 3))
                if not ok:
                    await self.wait_message("*", 0.1)
            res.confirmed = ok
            res.detail = ("vehicle is taking off" if ok else
                          f"accepted, but no sign of a takeoff after {confirm_timeout_s:g} s")
        return res

    # ----------------------------------------------------------------------- parameters

    async def param_get(self, name: str, *, timeout_s: float = 1.0,
                        retries: int = 2) -> ParamValue:
        """PARAM_REQUEST_READ by name; raises ParamTimeout when the autopilot stays silent."""
        ident = self.identity
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        if not 0 < len(name) <= 16:
            raise ValueError(f"parameter names are 1..16 characters, got {name!r}")
        ts, tc = self._target()
        for _ in range(retries + 1):
            waiting = asyncio.ensure_future(self.wait_message(
                "PARAM_VALUE", timeout_s, lambda m: m.param_id == name))
            await asyncio.sleep(0)  # subscribe before sending
            self._send(lambda mav: mav.param_request_read_send(ts, tc, name.encode(), -1))
            msg = await waiting
            if msg is not None:
                return self._decode_param(msg)
        raise ParamTimeout(f"the autopilot did not answer for parameter {name} "
                           f"({retries + 1} requests): it may not exist in this firmware")

    def _decode_param(self, msg: Any) -> ParamValue:
        assert self.identity is not None
        value = decode_value(self.identity.dialect, float(msg.param_value), int(msg.param_type))
        return ParamValue(msg.param_id, value, int(msg.param_type), int(msg.param_index),
                          int(msg.param_count))

    async def param_set(self, name: str, value: float, param_type: int | None = None, *,
                        timeout_s: float = 1.0, retries: int = 2) -> ParamValue:
        """PARAM_SET with the parameter's stored type, checked against the PARAM_VALUE echo.

        The type comes from `param_type`, else from an earlier PARAM_VALUE, else it is read
        first (PX4 ignores a PARAM_SET of the wrong type without a word)."""
        ident = self.identity
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        if param_type is None:
            param_type = self._param_types.get(name)
        if param_type is None:
            param_type = (await self.param_get(name, timeout_s=timeout_s)).param_type
        try:
            raw = encode_value(ident.dialect, value, param_type)
        except ParamEncodingError as exc:
            raise LinkError(f"{name}: {exc}") from None
        ts, tc = self._target()
        for _ in range(retries + 1):
            waiting = asyncio.ensure_future(self.wait_message(
                "PARAM_VALUE", timeout_s, lambda m: m.param_id == name))
            await asyncio.sleep(0)
            self._send(lambda mav: mav.param_set_send(ts, tc, name.encode(), raw, param_type))
            msg = await waiting
            if msg is None:
                continue
            echoed = self._decode_param(msg)
            if values_equal(echoed.value, value, echoed.param_type):
                return echoed
            raise ParamRejected(f"{name}: asked for {value}, the autopilot kept {echoed.value}")
        raise ParamTimeout(f"no answer to setting {name} = {value} (unknown parameter, or "
                           "wrong type)")

    # -------------------------------------------------------------------------- streams

    async def set_message_interval(self, msg: str | int, rate_hz: float,
                                   **command_kwargs: Any) -> CommandResult:
        """SET_MESSAGE_INTERVAL: `rate_hz` > 0 sets the rate, 0 stops the stream."""
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / float(rate_hz)
        msg_id = message_id(msg)
        # Remembered whatever the answer, so a reboot or a reopen asks for it again.
        if rate_hz > 0:
            self._streams[msg_id] = float(rate_hz)
        else:
            self._streams.pop(msg_id, None)
        return await self.command_long(
            CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us], **command_kwargs)

    async def measure_rates(self, names: Iterable[str], duration_s: float = 1.0
                            ) -> dict[str, float]:
        """Messages per second of each type over the next `duration_s`."""
        names = [n.upper() for n in names]
        counts = dict.fromkeys(names, 0)

        def count(msg: Any) -> None:
            t = msg.get_type()
            if t in counts:
                counts[t] += 1
        unsubscribe = self.subscribe("*", count)
        try:
            await asyncio.sleep(duration_s)
        finally:
            unsubscribe()
        return {n: c / duration_s for n, c in counts.items()}

    async def configure_streams(self, rates_hz: Mapping[str, float], *,
                                measure_s: float = 1.0, min_fraction: float = 0.8
                                ) -> list[StreamCheck]:
        """Request each stream's rate, then measure what arrives (MAVLINK.md 4.1 step 6)."""
        results: dict[str, int | None] = {}
        for name, hz in rates_hz.items():
            res = await self.set_message_interval(name, hz, retries=2)
            results[name.upper()] = res.result
        await asyncio.sleep(min(0.3, measure_s))  # let the new rates settle
        measured = await self.measure_rates(results, measure_s)
        return [StreamCheck(n, float(rates_hz[k]), results[n], measured[n], min_fraction)
                for k in rates_hz for n in [k.upper()]]

    async def request_message(self, msg: str | int, timeout_s: float = 1.5) -> Any | None:
        """REQUEST_MESSAGE (512) and wait for the message itself; None if it did not come."""
        name = message_name(message_id(msg))
        waiting = asyncio.ensure_future(self.wait_message(name, timeout_s))
        await asyncio.sleep(0)
        res = await self.command_long(CMD_REQUEST_MESSAGE, [float(message_id(msg))],
                                      ack_timeout_s=min(1.0, timeout_s), retries=1)
        got = await waiting
        if got is None and not res.accepted:
            return None
        return got

    def has_set_attitude_target(self, autopilot_version_msg: Any) -> bool:
        caps = int(getattr(autopilot_version_msg, "capabilities", 0))
        return bool(caps & AUTOPILOT_VERSION_CAP_SET_ATTITUDE_TARGET)


PARAM_TYPE_INT32 = PARAM_INT32
PARAM_TYPE_REAL32 = PARAM_REAL32
