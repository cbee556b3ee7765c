"""The lockstep protocol's wire, the code twin of docs/LOCKSTEP.md (and of the lockstep part
of docs/FRAME_PROTOCOL.md): the NAMED_VALUE_INT names and values, what each means, tick
arithmetic, and pure encoders/decoders of the control messages.

The stand-in's side (`sim/lockstep.py`), the companion's (`companion/service/pacing.py`,
`companion/link/tick_gate.py`) and the demo's classic peer (`sim/demo/orchestrator.py`) all
speak through this module, so a name or a value exists once. Pure: no sockets, no pymavlink.

The messages (all NAMED_VALUE_INT, from the peer's or the stand-in's own sysid/compid):

| direction | name | time_boot_ms | value |
| --- | --- | --- | --- |
| peer -> stand-in, join / leave | LOCKSTEP | 0 | `Join`: 1 classic, 2 pipelined, 0 leave |
| stand-in -> peer, answer | LOCKSTEP | the stand-in's time t_k | tick_ms, or 0 (left, or not in lockstep) |
| stand-in -> peer, tick marker | TICK | t_k | seq of the last frame published, -1 if none |
| peer -> stand-in, acknowledgement | TICK | t_k | 0 (a SET_ATTITUDE_TARGET stamped t_k acknowledges too) |
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

TICK = "TICK"
LOCKSTEP = "LOCKSTEP"
# Lockstep control messages are between the stand-in and its peers: never forwarded.
CONTROL_NAMES = frozenset({TICK, LOCKSTEP})

DEFAULT_TICK_MS = 20  # `[lockstep] tick_ms`
NOT_IN_LOCKSTEP = 0  # the answer to a leave, or to any join by a stand-in not in lockstep
NO_FRAME = -1  # a marker's value before the first frame was published
ACK_VALUE = 0  # a TICK acknowledgement's value


class Join(IntEnum):
    """The value of a peer's LOCKSTEP message (docs/LOCKSTEP.md "Joining and leaving")."""

    LEAVE = 0
    CLASSIC = 1  # answers each tick before time goes on
    PIPELINED = 2  # the stand-in runs one tick ahead of it ("Pipelined peers")

    @property
    def lag_ticks(self) -> int:
        """How many ticks the stand-in runs ahead of such a peer."""
        return 1 if self is Join.PIPELINED else 0

    @classmethod
    def of(cls, value: int) -> Join:
        """A received join value; any other non-zero value joins as a classic peer."""
        value = int(value)
        if value == cls.PIPELINED:
            return cls.PIPELINED
        return cls.CLASSIC if value else cls.LEAVE


@dataclass(frozen=True, slots=True)
class NamedValueInt:
    """A NAMED_VALUE_INT's fields, as both programs' senders take them."""

    time_boot_ms: int
    name: str
    value: int

    @property
    def name_bytes(self) -> bytes:
        return self.name.encode("ascii")


# ------------------------------------------------------------------------ tick arithmetic

def to_ms(t_s: float) -> int:
    """A time in seconds as the tick time on the wire (time_boot_ms)."""
    return int(round(t_s * 1000))


def to_us(t_s: float) -> int:
    """A tick time in seconds as a frame-stream time (tick records' exposure_us)."""
    return int(round(t_s * 1e6))


def to_s(time_boot_ms: int) -> float:
    return time_boot_ms / 1000.0


def owed_ms(now_ms: int, lag_ticks: int, tick_ms: int) -> int:
    """The tick a peer must have acknowledged for time to leave `now_ms`: this one for a
    classic peer, the one before for a pipelined peer."""
    return now_ms - lag_ticks * tick_ms


def text_name(raw: str | bytes) -> str:
    """A NAMED_VALUE_INT's name as text (pymavlink gives str or bytes, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def is_control(name: str | bytes) -> bool:
    """A lockstep control message's name (TICK or LOCKSTEP)."""
    return text_name(name) in CONTROL_NAMES


def is_tick(name: str | bytes) -> bool:
    return text_name(name) == TICK


def is_lockstep(name: str | bytes) -> bool:
    return text_name(name) == LOCKSTEP


# ------------------------------------------------------------------------ encoders

def join(mode: Join) -> NamedValueInt:
    """A peer's join (CLASSIC, PIPELINED) or leave (LEAVE)."""
    return NamedValueInt(0, LOCKSTEP, int(mode))


def join_answer(now_ms: int, tick_ms: int) -> NamedValueInt:
    """The stand-in's answer: `tick_ms` to a peer it waits for, NOT_IN_LOCKSTEP otherwise."""
    return NamedValueInt(now_ms, LOCKSTEP, tick_ms)


def tick_marker(now_ms: int, last_frame_seq: int) -> NamedValueInt:
    """The stand-in's end-of-tick marker for t_k = `now_ms`."""
    return NamedValueInt(now_ms, TICK, last_frame_seq)


def tick_ack(tick_ms: int) -> NamedValueInt:
    """A peer's acknowledgement of the tick at `tick_ms`, when it sends no setpoint."""
    return NamedValueInt(tick_ms, TICK, ACK_VALUE)


# ------------------------------------------------------------------------ decoders

@dataclass(frozen=True, slots=True)
class TickMarker:
    """Tick k ended at `time_ms`; frames up to `last_frame_seq` were published (NO_FRAME)."""

    time_ms: int
    last_frame_seq: int


@dataclass(frozen=True, slots=True)
class JoinAnswer:
    """The stand-in's answer to a join or leave."""

    time_ms: int
    tick_ms: int  # NOT_IN_LOCKSTEP: not (or no longer) a peer

    @property
    def joined(self) -> bool:
        return self.tick_ms > 0

    @property
    def tick_s(self) -> float:
        return self.tick_ms / 1000.0


def from_standin(name: str | bytes, time_boot_ms: int,
                 value: int) -> TickMarker | JoinAnswer | None:
    """A NAMED_VALUE_INT the stand-in sent, as lockstep control (None: not lockstep)."""
    text = text_name(name)
    if text == TICK:
        return TickMarker(int(time_boot_ms), int(value))
    if text == LOCKSTEP:
        return JoinAnswer(int(time_boot_ms), int(value))
    return None


@dataclass(frozen=True, slots=True)
class TickAck:
    """A peer acknowledged every tick up to `time_ms`."""

    time_ms: int


def from_peer(name: str | bytes, time_boot_ms: int, value: int) -> Join | TickAck | None:
    """A NAMED_VALUE_INT a peer sent, as lockstep control (None: not lockstep)."""
    text = text_name(name)
    if text == TICK:
        return TickAck(int(time_boot_ms))
    if text == LOCKSTEP:
        return Join.of(value)
    return None
