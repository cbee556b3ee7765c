"""What the link reports as plain data: a command's outcome, a stream check, the counters."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from companion.link.protocol import RESULT_ACCEPTED, RESULT_NAMES, command_name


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
    reboots: int = 0  # autopilot reboots believed (stamps on a new clock and a HEARTBEAT)
    stream_restores: int = 0  # times the requested streams were asked for again
    gate_overflows: int = 0  # tick gate opened because nothing released it (a bug)
    # Refused before anything acted on them (docs/SAFETY.md "Who may speak on the link"):
    bad_signature: int = 0  # unsigned or wrongly signed frames while signing is required
    foreign_autopilot_ids: int = 0  # the autopilot's ids from another address
    other_autopilots: int = 0  # HEARTBEATs of autopilots other than the pinned one
    invalid_values: int = 0  # non-finite or impossible values (companion.link.validation)
    stamps_ahead: int = 0  # stamps ahead of the autopilot's clock
    stamps_behind: int = 0  # stamps from another clock (old, or a reboot not yet proven)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)
