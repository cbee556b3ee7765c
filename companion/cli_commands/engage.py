"""`ibvs engage`: ask the running companion to start the visual servo.

The companion refuses (exit 3, saying why) unless the autopilot is armed and in the
attitude-offboard mode (PX4 OFFBOARD, ArduPilot GUIDED_NOGPS) and the targets are in view.
"""

from __future__ import annotations

import argparse

from companion.cli_commands._common import add_link_arguments, companion_request, run_async, show
from companion.cli_commands.outcomes import servo_outcome


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    async def go() -> int:
        code, reply = await companion_request(args, lambda companion: companion.engage())
        return show(servo_outcome(reply)) if reply is not None else code

    return run_async(go())
