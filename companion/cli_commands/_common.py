"""What the `ibvs mode/arm/disarm/takeoff/status/engage/disengage/check` commands share.

Routing (docs/CONVENTIONS.md §5): when a companion runs (its control socket
answers) a command goes through it (companion/client.py), because the companion owns the
link; a `--connect` that would bind a local port (udpin/tcpin) or open a serial port is then
refused, since it would steal part of the companion's stream. Otherwise the command opens the
link itself (`--connect`, default udpin:127.0.0.1:14540) and closes it on exit.

Exit codes and the lines that report outcomes: companion/cli_commands/outcomes.py.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import socket
import sys
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from companion.cli_commands.outcomes import (
    EXIT_LINK,
    EXIT_OK,
    EXIT_USAGE,
    Outcome,
    command_outcome,
    error_outcome,
)
from companion.client import CompanionClient, CompanionError, NoCompanion
from companion.link.mavlink_link import CommandResult

T = TypeVar("T")
Forward = Callable[[CompanionClient], Awaitable[CommandResult]]

DEFAULT_URL = "udpin:127.0.0.1:14540"  # loopback, as the companion: docs/SAFETY.md 4


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("link")
    g.add_argument("--connect", metavar="URL", default=None,
                   help=f"autopilot link when no companion runs (default {DEFAULT_URL}); "
                        "udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyAMA0 ...")
    g.add_argument("--baud", type=int, default=None, help="serial baud rate (default 921600)")
    g.add_argument("--sysid", type=int, default=0,
                   help="autopilot system id to talk to (default: the first one heard)")
    g.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="how long to wait for the autopilot HEARTBEAT (default 10 s)")
    g.add_argument("--socket", default=None, metavar="PATH",
                   help="companion control socket (default: $XDG_RUNTIME_DIR/ibvs/...)")


def say(text: str) -> None:
    print(text, flush=True)


def err(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def show(outcome: Outcome) -> int:
    """Print an outcome's line (stdout when OK, else stderr); its exit code."""
    (say if outcome.ok else err)(outcome.line)
    return outcome.code


def report(result: CommandResult) -> int:
    """Print what the autopilot reported and return the exit code."""
    return show(command_outcome(result))


async def companion_running(args: argparse.Namespace) -> bool:
    return await CompanionClient(args.socket).running()


def direct_link_allowed(url: str) -> str | None:
    """None when `url` can be used beside a running companion, else why not."""
    from companion.link.urls import ConnectionUrlError, parse_connection_url
    try:
        parsed = parse_connection_url(url)
    except ConnectionUrlError:
        return None  # let the link report the bad URL
    if parsed.binds_local_port or parsed.is_serial:
        return (f"a companion is running and owns the autopilot link; {url} would share its "
                "port. Drop --connect to go through the companion, or use a udpout:/tcp: "
                "URL (e.g. udpout:127.0.0.1:14580 for the stand-in)")
    return None


def udp_port_taken(host: str, port: int) -> bool:
    """True when another process has bound this UDP port (a companion, MAVSDK, MAVProxy).

    pymavlink binds udpin ports with SO_REUSEADDR, so a second pymavlink would bind too and
    silently take part of the stream; a probe *without* SO_REUSEADDR fails instead.
    """
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
        return False
    except OSError as exc:
        return exc.errno == errno.EADDRINUSE
    finally:
        probe.close()


def port_taken_message(p: Any) -> str | None:
    """Why we must not bind this link's port (another process holds it), else None."""
    if p.kind == "udpin" and p.host is not None and p.port is not None and udp_port_taken(
            p.host, p.port):
        return (f"UDP port {p.port} is already in use by another process (a companion of "
                "another user, MAVSDK, MAVProxy?). Binding it too would split its stream. Go "
                "through the companion, or talk to the autopilot with --connect "
                "udpout:127.0.0.1:14580")
    return None


async def with_link(args: argparse.Namespace,
                    action: Callable[[Any], Awaitable[int]]) -> int:
    """Open the link from --connect, wait for the autopilot, run `action(link)`, close."""
    from companion.link.mavlink_link import LinkError, MavlinkLink
    from companion.link.urls import ConnectionUrlError
    url = args.connect or DEFAULT_URL
    try:
        link = MavlinkLink(url, baud=args.baud, autopilot_system=args.sysid)
    except ConnectionUrlError as exc:
        err(f"bad --connect: {exc}")
        return EXIT_USAGE
    taken = port_taken_message(link.parsed)
    if taken:
        err(taken)
        return EXIT_LINK
    try:
        await link.open()
        ident = await link.wait_autopilot(args.wait, progress=err)
        say(f"autopilot: system {ident.system_id}, {ident.dialect}, on {url}")
        return await action(link)
    except LinkError as exc:
        err(f"LINK: {exc}")
        return EXIT_LINK
    finally:
        await link.close()


async def route(args: argparse.Namespace, forward: Forward,
                direct: Callable[[Any], Awaitable[int]]) -> int:
    """Through the companion when one runs (`forward(client)`), else over our own link
    (`direct(link)`); see the module doc."""
    if await companion_running(args):
        if args.connect:
            why = direct_link_allowed(args.connect)
            if why:
                err(why)
                return EXIT_LINK
            return await with_link(args, direct)
        return await via_companion(args, forward)
    return await with_link(args, direct)


async def via_companion(args: argparse.Namespace, forward: Forward) -> int:
    """Send a forwarded autopilot command through the companion and report its ack."""
    try:
        async with CompanionClient(args.socket) as companion:
            result = await forward(companion)
    except CompanionError as exc:
        return show(error_outcome(exc))
    say("(through the running companion)")
    return report(result)


async def companion_request(args: argparse.Namespace,
                            ask: Callable[[CompanionClient], Awaitable[T]]
                            ) -> tuple[int, T | None]:
    """A request only a running companion can answer (engage, disengage, its status)."""
    companion = CompanionClient(args.socket)
    try:
        async with companion:
            return EXIT_OK, await ask(companion)
    except NoCompanion:
        err(f"no companion is running (nothing answers on {companion.path}); start one with "
            "`ibvs run --config FILE`")
        return EXIT_LINK, None
    except CompanionError as exc:
        return show(error_outcome(exc)), None


def run_async(coro: Awaitable[int]) -> int:
    # The commands print the outcome themselves; keep the link's log lines out of the way.
    logging.getLogger("companion.link").setLevel(logging.CRITICAL)
    try:
        return int(asyncio.run(coro))  # type: ignore[arg-type]
    except KeyboardInterrupt:
        err("interrupted")
        return 130
