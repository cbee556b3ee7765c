"""`ibvs disarm`: disarm the vehicle; exits 0 only when the HEARTBEAT shows it disarmed.

Autopilots refuse to disarm in the air; `--force` (21196) stops the motors anyway: the vehicle
falls. Use it only on the ground or in an emergency.
"""

from __future__ import annotations

import argparse

from companion.cli_commands._common import add_link_arguments, report, route, run_async


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="disarm even in the air (motors stop: the vehicle falls)")
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    async def direct(link) -> int:
        return report(await link.disarm(force=args.force))

    return run_async(route(args, lambda companion: companion.disarm(force=args.force),
                           direct))
