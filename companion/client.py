"""Typed requests to a running companion over its control socket.

The protocol (JSON lines on a Unix socket) and the server are in
companion/link/control_socket.py; this is the caller's side with one method per request:

    async with CompanionClient(path) as companion:
        result = await companion.arm()          # CommandResult, from the autopilot
        reply = await companion.engage()        # ServoReply, from the companion itself

Commands the companion forwards to the autopilot (mode, arm, disarm, takeoff) return the
autopilot's `CommandResult` (its COMMAND_ACK, STATUSTEXTs and the HEARTBEAT's confirmation):
an autopilot's refusal is a result, not an error. Everything the companion itself says no to,
and every failure to reach it, raises a `CompanionError` subclass, one per error code of the
protocol. `ibvs mode/arm/...` print these outcomes; `ibvs demo`'s flight plan sends its
commands through the same methods.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.link.control_socket import (
    ControlClient,
    ControlError,
    default_socket_path,
    is_companion_running,
)
from companion.link.mavlink_link import CommandResult

# A forwarded command waits in the companion for the autopilot's ACK (with retries) and the
# HEARTBEAT's confirmation; a request the companion answers itself is quick.
COMMAND_TIMEOUT_S = 30.0
REQUEST_TIMEOUT_S = 10.0


class CompanionError(Exception):
    """The companion could not be asked, or did not do what was asked; `code` is the control
    socket's error code."""

    code = "error"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class NoCompanion(CompanionError):
    """Nothing answers on the control socket."""

    code = "no_companion"


class CompanionRefused(CompanionError):
    """The companion said no (engage while not armed ...); the message says why."""

    code = "refused"


class CompanionTimeout(CompanionError):
    """The companion did not answer in time."""

    code = "timeout"


class CompanionBadRequest(CompanionError):
    """The companion found the request malformed (a mode this autopilot does not have ...)."""

    code = "bad_request"


_ERRORS: dict[str, type[CompanionError]] = {
    cls.code: cls for cls in (NoCompanion, CompanionRefused, CompanionTimeout,
                              CompanionBadRequest)}


def _typed(exc: ControlError) -> CompanionError:
    cls = _ERRORS.get(exc.code, CompanionError)
    return cls(str(exc), code=exc.code)


@dataclass(frozen=True)
class ServoReply:
    """The companion's answer to engage/disengage: its state after the request."""

    state: str
    detail: str = ""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ServoReply:
        return cls(state=str(d.get("state", "?")),
                   detail=str(d.get("detail") or d.get("reason") or ""))

    def describe(self) -> str:
        return f"companion state: {self.state}" + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True)
class CompanionStatus:
    """`status`: the companion's own state and its view of the autopilot link."""

    companion: dict[str, Any]  # the service's state (state, reason, last_step_t, ...)
    link: dict[str, Any]  # MavlinkLink.snapshot()
    raw: dict[str, Any]  # the answer as sent, for machine-readable output

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CompanionStatus:
        return cls(companion=d.get("companion") or {}, link=d.get("link") or {}, raw=d)

    @property
    def state(self) -> str:
        return str(self.companion.get("state", "?"))


class CompanionClient:
    """One connection to the running companion's control socket (opened on first use)."""

    def __init__(self, socket_path: str | os.PathLike | None = None) -> None:
        self.path = Path(socket_path) if socket_path is not None else default_socket_path()
        self._control = ControlClient(self.path)

    async def connect(self) -> None:
        try:
            await self._control.connect()
        except ControlError as exc:
            raise _typed(exc) from None

    async def close(self) -> None:
        await self._control.close()

    async def __aenter__(self) -> CompanionClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def running(self) -> bool:
        """True when a companion answers on this socket (a separate, short connection)."""
        return await is_companion_running(self.path)

    # --- forwarded to the autopilot
    async def mode(self, name: str, timeout_s: float = COMMAND_TIMEOUT_S) -> CommandResult:
        return await self._command("mode", {"name": name}, timeout_s)

    async def arm(self, force: bool = False,
                  timeout_s: float = COMMAND_TIMEOUT_S) -> CommandResult:
        return await self._command("arm", {"force": force}, timeout_s)

    async def disarm(self, force: bool = False,
                     timeout_s: float = COMMAND_TIMEOUT_S) -> CommandResult:
        return await self._command("disarm", {"force": force}, timeout_s)

    async def takeoff(self, alt_m: float,
                      timeout_s: float = COMMAND_TIMEOUT_S) -> CommandResult:
        return await self._command("takeoff", {"alt_m": alt_m}, timeout_s)

    # --- answered by the companion
    async def engage(self, timeout_s: float = REQUEST_TIMEOUT_S) -> ServoReply:
        return ServoReply.from_dict(await self._request("engage", {}, timeout_s))

    async def disengage(self, timeout_s: float = REQUEST_TIMEOUT_S) -> ServoReply:
        return ServoReply.from_dict(await self._request("disengage", {}, timeout_s))

    async def status(self, timeout_s: float = REQUEST_TIMEOUT_S) -> CompanionStatus:
        return CompanionStatus.from_dict(await self._request("status", {}, timeout_s))

    async def link_status(self, timeout_s: float = REQUEST_TIMEOUT_S) -> dict[str, Any]:
        """The companion's MavlinkLink.snapshot() plus the autopilot's recent STATUSTEXTs."""
        return await self._request("link_status", {}, timeout_s)

    async def param_value(self, name: str,
                          timeout_s: float = REQUEST_TIMEOUT_S) -> float | int:
        """An autopilot parameter read through the companion: an int for integer types
        (companion/link/params.py). CompanionRefused when the autopilot did not answer."""
        return (await self._request("param_get", {"name": name}, timeout_s))["value"]

    async def _command(self, op: str, args: dict[str, Any], timeout_s: float) -> CommandResult:
        return CommandResult.from_dict(await self._request(op, args, timeout_s))

    async def _request(self, op: str, args: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        try:
            return await self._control.request(op, args, timeout_s=timeout_s)
        except ControlError as exc:
            raise _typed(exc) from None
