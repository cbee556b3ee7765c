"""`ibvs disengage`: ask the running companion to stop the visual servo (back to ready,
streaming a neutral setpoint). The pilot then takes over with `ibvs mode hold` or the RC."""

from __future__ import annotations

import argparse

from companion.cli_commands._common import EXIT_OK, add_link_arguments, companion_request, say
from companion.cli_commands._common import run_async as _run_async
from companion.cli_commands.engage import describe


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    async def go() -> int:
        code, result = await companion_request(args, "disengage")
        if code == EXIT_OK and result is not None:
            say(f"OK: {describe(result)}")
        return code

    return _run_async(go())
