"""`ibvs arm`: arm the vehicle; exits 0 only when the HEARTBEAT shows it armed."""

from __future__ import annotations

import argparse

from companion.cli_commands._common import add_link_arguments, report, route, run_async


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="skip the autopilot's pre-arm checks (PX4 21196 / ArduPilot 2989)")
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    async def direct(link) -> int:
        return report(await link.arm(force=args.force))

    return run_async(route(args, lambda companion: companion.arm(force=args.force), direct))
