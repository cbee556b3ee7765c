"""The `ibvs` commands' exit codes and the line that reports each outcome, as pure
functions of the typed results (companion/client.py, CommandResult): shared by the command
modules, which print them, and by `ibvs demo`'s flight plan, which logs them.

Exit codes: 0 accepted and confirmed by the HEARTBEAT; 2 bad usage; 3 refused / denied;
4 timed out (no answer, or no confirmation); 5 no link / no companion / companion error.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.client import (
    CompanionBadRequest,
    CompanionError,
    CompanionRefused,
    CompanionTimeout,
    ServoReply,
)
from companion.link.mavlink_link import CommandResult

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_REFUSED = 3
EXIT_TIMEOUT = 4
EXIT_LINK = 5


@dataclass(frozen=True)
class Outcome:
    """An exit code and the line that says why (for stdout when OK, else for stderr)."""

    code: int
    line: str

    @property
    def ok(self) -> bool:
        return self.code == EXIT_OK


def exit_code_for(result: CommandResult) -> int:
    """Exit code for a CommandResult: 0 only when accepted AND confirmed."""
    if result.result is None:
        return EXIT_TIMEOUT
    if not result.accepted:
        return EXIT_REFUSED
    if result.confirmed is False:
        return EXIT_TIMEOUT
    return EXIT_OK


def command_outcome(result: CommandResult) -> Outcome:
    """What the autopilot reported about a command."""
    code = exit_code_for(result)
    prefix = {EXIT_OK: "OK", EXIT_REFUSED: "REFUSED"}.get(code, "TIMED OUT")
    return Outcome(code, f"{prefix}: {result.describe()}")


def servo_outcome(reply: ServoReply) -> Outcome:
    """The companion accepted engage/disengage (a refusal is a CompanionRefused)."""
    return Outcome(EXIT_OK, f"OK: {reply.describe()}")


def error_outcome(exc: CompanionError) -> Outcome:
    """The companion refused, timed out, found the request bad, or could not be reached."""
    if isinstance(exc, CompanionRefused):
        return Outcome(EXIT_REFUSED, f"REFUSED by the companion: {exc}")
    if isinstance(exc, CompanionTimeout):
        return Outcome(EXIT_TIMEOUT, f"TIMED OUT: {exc}")
    if isinstance(exc, CompanionBadRequest):
        return Outcome(EXIT_USAGE, f"bad request: {exc}")
    return Outcome(EXIT_LINK, f"COMPANION: {exc}")
