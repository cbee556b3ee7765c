"""`ibvs run --config FILE`: start the onboard companion service.

Every way to fail at start-up (a bad config, a camera that does not open, a link that does
not open, another companion already running) prints one clear message and returns a distinct
exit code; never a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from typing import Any

from pydantic import ValidationError

from companion.config import CONFIG_DIR, ConfigError, format_validation_error

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_CAMERA = 4
EXIT_LINK = 5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(CONFIG_DIR / "companion_default.toml"),
                        help="companion config (TOML; default: configs/companion_default.toml)")
    parser.add_argument("--connect", metavar="URL",
                        help="MAVLink connection (overrides service.link_url), e.g. "
                             "udpin:127.0.0.1:14540, udpout:127.0.0.1:14580, /dev/ttyAMA0")
    parser.add_argument("--baud", type=int, help="serial baud rate (overrides service.baud)")
    parser.add_argument("--camera", metavar="SOURCE",
                        help="camera source (overrides service.camera_source): sim://HOST:PORT, "
                             "a device index, a V4L2 path, an RTSP/HTTP URL or a video file")
    parser.add_argument("--lockstep", action="store_true",
                        help="pace the service by a lockstep stand-in's ticks (docs/LOCKSTEP.md)")
    parser.add_argument("--engage-on-mode", action="store_true",
                        help="engage once when the autopilot enters OFFBOARD/GUIDED_NOGPS armed")
    parser.add_argument("--log-dir", help="directory for the flight log and .tlog")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S seconds of wall time (tests, demos)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")


def _with_overrides(cfg: Any, args: argparse.Namespace) -> Any:
    updates: dict[str, Any] = {}
    if args.connect:
        updates["link_url"] = args.connect
    if args.baud:
        updates["baud"] = args.baud
    if args.camera:
        updates["camera_source"] = args.camera
    if args.lockstep:
        updates["clock"] = "lockstep"
    if args.engage_on_mode:
        updates["engage_on_mode"] = True
    if args.log_dir:
        updates["log_dir"] = args.log_dir
    if not updates:
        return cfg
    from companion.service.config import ServiceConfig

    merged = {**cfg.service.model_dump(by_alias=True), **updates}
    try:
        service = ServiceConfig.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(format_validation_error("command line", exc)) from None
    return cfg.model_copy(update={"service": service})


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from companion.service.config import load_companion_config

    try:
        cfg = _with_overrides(load_companion_config(args.config), args)
    except ConfigError as exc:
        print(f"ibvs run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        return asyncio.run(_main(cfg, args))
    except KeyboardInterrupt:
        return EXIT_OK


async def _main(cfg: Any, args: argparse.Namespace) -> int:
    from companion.core.errors import CoreError
    from companion.service.camera import CameraError
    from companion.service.service import CompanionService, ServiceError

    try:
        service = CompanionService(cfg, config_path=args.config)
    except (CoreError, ValueError) as exc:  # e.g. a goal or camera the core cannot use
        print(f"ibvs run: {args.config}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, service.stop)
    try:
        code = await service.run(duration_s=args.duration)
    except CameraError as exc:
        print(f"ibvs run: camera: {exc}", file=sys.stderr)
        return EXIT_CAMERA
    except ServiceError as exc:
        print(f"ibvs run: {exc}", file=sys.stderr)
        return EXIT_LINK
    print(f"ibvs run: stopped; flight log {service.log_path}", file=sys.stderr)
    return code
