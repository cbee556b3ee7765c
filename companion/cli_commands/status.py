"""`ibvs status`: what the autopilot (and the running companion, if any) reports.

Through a running companion: its state (idle / ready / engaged / failsafe ...) and its view of
the link. Without one: a short listen on --connect (default udpin:127.0.0.1:14540).
"""

from __future__ import annotations

import argparse
import asyncio
import json

from companion.cli_commands._common import (
    add_link_arguments,
    companion_request,
    companion_running,
    run_async,
    say,
    with_link,
)
from companion.cli_commands.outcomes import EXIT_LINK, EXIT_OK


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    parser.add_argument("--listen", type=float, default=1.5, metavar="S",
                        help="without a companion: how long to listen for telemetry (1.5 s)")
    add_link_arguments(parser)


def format_link(snap: dict) -> list[str]:
    """Lines a pilot reads, from MavlinkLink.snapshot()."""
    lines = []
    ap = snap.get("autopilot")
    hb = snap.get("heartbeat")
    if ap is None:
        return [f"autopilot: none heard on {snap.get('url')}"]
    lines.append(f"autopilot: system {ap['system_id']} ({ap['dialect']}) on {snap.get('url')}")
    if hb is not None:
        armed = "ARMED" if hb["armed"] else "disarmed"
        lines.append(f"  mode {hb['mode_label']} ({hb['mode']}), {armed}, "
                     f"status {hb['system_status']}, heartbeat {hb['age_s']:.1f} s ago")
    if snap.get("landed_state"):
        lines.append(f"  landed state: {snap['landed_state']}")
    rates = {k: v for k, v in (snap.get("rates_hz") or {}).items() if v > 0}
    if rates:
        lines.append("  streams: " + ", ".join(f"{k} {v:g} Hz" for k, v in sorted(rates.items())))
    c = snap.get("counters") or {}
    bad = {k: c[k] for k in ("bad_crc", "garbage", "other_systems") if c.get(k)}
    if bad:
        lines.append("  link noise: " + ", ".join(f"{k} {v}" for k, v in bad.items()))
    refused = {k: c[k] for k in ("bad_signature", "foreign_autopilot_ids", "other_autopilots",
                                 "invalid_values", "stamps_ahead", "stamps_behind") if c.get(k)}
    signing = snap.get("signing")
    lines.append("  signing: " + ("off" if signing is None else (
        "required" if signing["required"] else "on, unsigned accepted")))
    if refused:
        lines.append("  refused: " + ", ".join(f"{k} {v}" for k, v in refused.items()))
    if snap.get("link_lost"):
        lines.append(f"  LINK LOST: {snap['link_lost']}")
    for sev, text in snap.get("statustexts", [])[-5:]:
        lines.append(f"  autopilot said [{sev}]: {text}")
    return lines


def format_companion(comp: dict) -> list[str]:
    lines = [f"companion: {comp.get('state', '?')}"]
    logging_ = comp.get("logging") or {}
    if logging_.get("degraded"):
        stopped = [v for k, v in logging_.items() if k != "degraded" and v not in ("ok", "off")]
        lines.append("  LOGGING DEGRADED (flying goes on): " + "; ".join(stopped))
    for key, value in comp.items():
        if key != "state":
            lines.append(f"  {key}: {value}")
    return lines


def run(args: argparse.Namespace) -> int:
    async def direct(link) -> int:
        await asyncio.sleep(max(0.0, args.listen))
        snap = link.snapshot()
        snap["statustexts"] = link.statustexts()
        if args.json:
            say(json.dumps({"companion": None, "link": snap}, indent=2, default=str))
        else:
            say("companion: not running")
            for line in format_link(snap):
                say(line)
        return EXIT_OK if snap.get("heartbeat") else EXIT_LINK

    async def go() -> int:
        if not args.connect and await companion_running(args):
            code, status = await companion_request(args, lambda companion: companion.status())
            if status is None:
                return code
            if args.json:
                say(json.dumps(status.raw, indent=2, default=str))
            else:
                for line in format_companion(status.companion) + format_link(status.link):
                    say(line)
            return EXIT_OK
        return await with_link(args, direct)

    return run_async(go())
