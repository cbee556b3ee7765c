"""`ibvs signing keygen PATH` and `ibvs signing setup`: make a MAVLink 2 signing key, and
install it on an autopilot with SETUP_SIGNING over the link given (docs/SAFETY.md 5).

SETUP_SIGNING is never acknowledged; the command checks the result itself: it reopens the
link with the new key, signing required, and waits for a correctly signed HEARTBEAT. An
autopilot already keyed accepts SETUP_SIGNING only signed with its current key: pass it with
--current-key-file / --current-passphrase. Send it over a link only you can reach (USB,
loopback): the key travels in clear.
"""

from __future__ import annotations

import argparse
import asyncio
import os

from companion.cli_commands._common import err, say
from companion.cli_commands.outcomes import EXIT_LINK, EXIT_OK, EXIT_USAGE
from companion.link.signing import (
    SigningError,
    SigningSettings,
    default_state_path,
    settings_from,
    timestamp_now,
    write_key_file,
)

SETUP_CHECK_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="signing_command", metavar="ACTION", required=True)
    keygen = sub.add_parser("keygen", help="write a new random 32-byte key, owner-only")
    keygen.add_argument("path")
    setup = sub.add_parser("setup", help="install a key on the autopilot (SETUP_SIGNING)")
    setup.add_argument("--connect", required=True, metavar="URL",
                       help="the link to the autopilot, e.g. udpout:127.0.0.1:14580 (the "
                            "stand-in), /dev/ttyACM0 (USB)")
    setup.add_argument("--baud", type=int, default=None)
    setup.add_argument("--key-file", default="", help="the new key (32 bytes, owner-only)")
    setup.add_argument("--passphrase", default="",
                       help="the new key as SHA-256 of this passphrase (MAVProxy's)")
    setup.add_argument("--current-key-file", default="",
                       help="the autopilot's current key, if it has one")
    setup.add_argument("--current-passphrase", default="")
    setup.add_argument("--sysid", type=int, default=1, help="autopilot system id (1)")
    setup.add_argument("--compid", type=int, default=1, help="autopilot component id (1)")
    setup.add_argument("--wait", type=float, default=10.0, metavar="S")
    setup.add_argument("--state-file", default="",
                       help="this command's signing timestamps (default beside the "
                            "companion's, signing-cli-state.json)")


def run(args: argparse.Namespace) -> int:
    if args.signing_command == "keygen":
        try:
            path = write_key_file(args.path, os.urandom(32))
        except (OSError, SigningError) as exc:
            err(f"cannot write {args.path}: {exc}")
            return EXIT_USAGE
        say(f"wrote a new signing key to {path} (mode 0600)")
        return EXIT_OK
    state = args.state_file or str(default_state_path().with_name("signing-cli-state.json"))
    try:
        new = settings_from(args.key_file, args.passphrase, True, state)
        current = settings_from(args.current_key_file, args.current_passphrase, True, state)
    except (OSError, SigningError) as exc:
        err(str(exc))
        return EXIT_USAGE
    if not new.enabled:
        err("give the new key: --key-file PATH or --passphrase TEXT")
        return EXIT_USAGE
    return asyncio.run(_setup(args, new, current))


async def _setup(args: argparse.Namespace, new: SigningSettings,
                 current: SigningSettings) -> int:
    from companion.link.mavlink_link import LinkError, MavlinkLink

    def link(signing: SigningSettings) -> MavlinkLink:
        return MavlinkLink(args.connect, baud=args.baud, autopilot_system=args.sysid,
                           autopilot_component=args.compid,
                           signing=signing if signing.enabled else None)

    first = link(current)
    try:
        ident = await first.connect(args.wait)
        key = new.key
        assert key is not None
        first.transport.send(lambda mav: mav.setup_signing_send(
            ident.system_id, ident.component_id, list(key), timestamp_now()))
        await asyncio.sleep(0.3)  # never acknowledged: let it leave before closing
    except LinkError as exc:
        err(f"LINK: {exc}")
        return EXIT_LINK
    finally:
        await first.close()
    check = link(new)  # signatures required: only a keyed autopilot is heard now
    try:
        await check.connect(min(args.wait, SETUP_CHECK_S))
    except LinkError as exc:
        err(f"SETUP_SIGNING sent, but no HEARTBEAT signed with the new key arrived ({exc}). "
            "Is the autopilot keyed already (give --current-key-file), armed, or not "
            "reachable on this link?")
        return EXIT_LINK
    finally:
        await check.close()
    say(f"autopilot {ident.system_id}/{ident.component_id} signs with the new key "
        f"(on {args.connect})")
    return EXIT_OK
