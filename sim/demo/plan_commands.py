"""The flight plan's commands to the companion, sent with the typed client
(companion/client.py) the way `ibvs mode/arm/...` send them through a running companion.

Each runs in a worker thread (`CompanionCall`): the lockstep loop must go on acknowledging
ticks while the companion waits for the autopilot's answer and for the HEARTBEAT that
confirms it. Its outcome is the exit code and the line that `ibvs` would print
(companion/cli_commands/outcomes.py).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

from companion.cli_commands.outcomes import (
    Outcome,
    command_outcome,
    error_outcome,
    servo_outcome,
)
from companion.client import CompanionClient, CompanionError, ServoReply
from companion.link.mavlink_link import CommandResult

EXIT_CRASHED = 1  # the call itself failed (a bug, not an answer)


@dataclass(frozen=True)
class PlanCommand:
    label: str  # the command as `ibvs` reads it, for the flight's record
    request: Callable[[CompanionClient], Awaitable[CommandResult | ServoReply]]


def mode(name: str) -> PlanCommand:
    return PlanCommand(f"mode {name}", lambda companion: companion.mode(name))


def arm() -> PlanCommand:
    return PlanCommand("arm", lambda companion: companion.arm())


def disarm() -> PlanCommand:
    return PlanCommand("disarm", lambda companion: companion.disarm())


def takeoff(alt_m: float) -> PlanCommand:
    # the height as `ibvs takeoff --alt` carries it (6 significant digits), so the flight
    # is the same whichever way it is asked for
    text = f"{alt_m:g}"
    return PlanCommand(f"takeoff --alt {text}", lambda companion: companion.takeoff(float(text)))


def engage() -> PlanCommand:
    return PlanCommand("engage", lambda companion: companion.engage())


def outcome_of(reply: CommandResult | ServoReply) -> Outcome:
    return servo_outcome(reply) if isinstance(reply, ServoReply) else command_outcome(reply)


class CompanionCall(threading.Thread):
    """One plan command on its own connection to the companion, beside the lockstep loop."""

    def __init__(self, command: PlanCommand, socket_path: Path, t_sim: float) -> None:
        super().__init__(daemon=True)
        self.command = command
        self.socket_path = socket_path
        self.t_sim = t_sim  # the simulated time it was sent at
        self.outcome: Outcome | None = None

    def run(self) -> None:
        try:
            self.outcome = asyncio.run(self._send())
        except Exception as exc:  # noqa: BLE001 - reported as a failed step
            self.outcome = Outcome(EXIT_CRASHED, f"{type(exc).__name__}: {exc}")

    async def _send(self) -> Outcome:
        try:
            async with CompanionClient(self.socket_path) as companion:
                return outcome_of(await self.command.request(companion))
        except CompanionError as exc:
            return error_outcome(exc)
