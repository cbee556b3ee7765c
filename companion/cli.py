"""The `ibvs` command line: one entry point, subcommands registered lazily.

Each subcommand lives in the module that owns it and exposes
`add_arguments(parser)` and `run(args) -> int`. Modules are imported only when their
subcommand is used, so a slow or optional dependency of one command never slows another.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module path, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "paper": ("sim.paper.command", "reproduce the paper's Section V simulation"),
    "bench": ("companion.bench", "print timing figures (benchmarks, never pass/fail)"),
    "sim": ("sim.command", "start the SITL stand-in (JSBSim + MAVLink + camera)"),
    "run": ("companion.service.command", "start the onboard companion service"),
    "mode": ("companion.cli_commands.mode", "change the autopilot flight mode"),
    "arm": ("companion.cli_commands.arm", "arm the vehicle"),
    "disarm": ("companion.cli_commands.disarm", "disarm the vehicle"),
    "takeoff": ("companion.cli_commands.takeoff", "take off to a height"),
    "status": ("companion.cli_commands.status", "print autopilot and companion status"),
    "engage": ("companion.cli_commands.engage", "engage the visual servo in the running companion"),
    "disengage": ("companion.cli_commands.disengage", "disengage the visual servo"),
    "check": ("companion.cli_commands.check", "pre-flight check of link, streams, params, camera"),
    "calibrate-colours": ("companion.cli_commands.calibrate_colours",
                          "fit the targets' colour ranges from a camera or an image"),
    "signing": ("companion.cli_commands.signing", "MAVLink 2 signing: make a key, install it"),
    "plot": ("companion.plotting.command", "draw the paper's figures from a flight log"),
    "demo": ("sim.demo.command", "one-command demo: stand-in + companion, closed loop"),
    "sweep": ("sim.sweep.command", "Monte Carlo campaign of randomized demo flights"),
}


def _load(name: str):
    module_path, _ = SUBCOMMANDS[name]
    try:
        return importlib.import_module(module_path)
    except ModuleNotFoundError as exc:
        if exc.name and module_path.startswith(exc.name):
            return None
        raise


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ibvs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = _load(name)
            if module is not None:
                module.add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    if selected not in SUBCOMMANDS:
        selected = None
    parser = build_parser(selected)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = _load(args.command)
    if module is None:
        print(f"ibvs {args.command}: not available in this build yet", file=sys.stderr)
        return 3
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"ibvs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
