"""`ibvs disengage`: ask the running companion to stop the visual servo (back to ready,
holding the vehicle in closed loop, docs/SAFETY.md 13). The pilot then takes over with a mode
or the RC."""

from __future__ import annotations

import argparse

from companion.cli_commands._common import add_link_arguments, companion_request, run_async, show
from companion.cli_commands.outcomes import servo_outcome


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    async def go() -> int:
        code, reply = await companion_request(args, lambda companion: companion.disengage())
        return show(servo_outcome(reply)) if reply is not None else code

    return run_async(go())
