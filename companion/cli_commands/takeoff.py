"""`ibvs takeoff --alt M`: take off to M metres above home.

PX4: sets MIS_TAKEOFF_ALT and sends NAV_TAKEOFF (AUTO.TAKEOFF, then Hold at the height).
ArduPilot: NAV_TAKEOFF with the height; the vehicle must be armed in GUIDED.
Exits 0 once the autopilot accepted and reports taking off.
"""

from __future__ import annotations

import argparse
import math

from companion.cli_commands._common import add_link_arguments, err, report, route, run_async
from companion.cli_commands.outcomes import EXIT_USAGE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--alt", type=float, required=True, metavar="M",
                        help="height above home in metres (0.5 .. 500)")
    add_link_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.alt) and 0.5 <= args.alt <= 500.0):
        err(f"--alt must be between 0.5 and 500 m, got {args.alt}")
        return EXIT_USAGE

    async def direct(link) -> int:
        return report(await link.takeoff(args.alt))

    return run_async(route(args, lambda companion: companion.takeoff(args.alt), direct))
