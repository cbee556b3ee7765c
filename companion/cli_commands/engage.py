"""`ibvs engage`: ask the running companion to start the visual servo.

The companion refuses (exit 3, saying why) unless the autopilot is armed and in the
attitude-offboard mode (PX4 OFFBOARD, ArduPilot GUIDED_NOGPS) and the targets are in view.
"""

from __future__ import annotations

import argparse

from companion.cli_commands._common import EXIT_OK, add_link_arguments, companion_request, say
from companion.cli_commands._common import run_async as _run_async


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_link_arguments(parser)


def describe(result: dict) -> str:
    state = result.get("state", "?")
    detail = result.get("detail") or result.get("reason") or ""
    return f"companion state: {state}" + (f" ({detail})" if detail else "")


def run(args: argparse.Namespace) -> int:
    async def go() -> int:
        code, result = await companion_request(args, "engage")
        if code == EXIT_OK and result is not None:
            say(f"OK: {describe(result)}")
        return code

    return _run_async(go())
