"""`ibvs mode NAME`: change the autopilot flight mode and confirm it in the HEARTBEAT.

Names: offboard, hold, land, position, manual, and each dialect's own (PX4: altctl,
stabilized, rtl, mission, takeoff...; ArduPilot: guided_nogps, guided, loiter, alt_hold,
poshold, stabilize...). `offboard` means GUIDED_NOGPS on ArduPilot, `hold` means LOITER.
"""

from __future__ import annotations

import argparse

from companion.cli_commands._common import add_link_arguments, err, report, route, run_async
from companion.cli_commands.outcomes import EXIT_USAGE
from companion.link import modes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help="flight mode: offboard, hold, land, position, manual, "
                                     "or a PX4/ArduPilot mode name (guided_nogps, loiter, ...)")
    parser.add_argument("--confirm-timeout", type=float, default=3.0, metavar="S",
                        help="how long to wait for the HEARTBEAT to show the mode (default 3)")
    add_link_arguments(parser)


def known_anywhere(name: str) -> bool:
    for dialect in modes.DIALECTS:
        try:
            modes.resolve(dialect, name)
            return True
        except modes.ModeError:
            pass
    return False


def run(args: argparse.Namespace) -> int:
    if not known_anywhere(args.name):
        err(f"unknown flight mode {args.name!r}. PX4 modes: {', '.join(modes.mode_names('px4'))}."
            f" ArduPilot modes: {', '.join(modes.mode_names('ardupilot'))}.")
        return EXIT_USAGE

    async def direct(link) -> int:
        try:
            info = link.resolve_mode(args.name)
        except modes.ModeError as exc:
            err(str(exc))
            return EXIT_USAGE
        print(f"asking for {info.label} ...", flush=True)
        return report(await link.set_mode(args.name, confirm_timeout_s=args.confirm_timeout))

    return run_async(route(args, lambda companion: companion.mode(args.name), direct))
