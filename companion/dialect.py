"""The autopilot dialect, shared by the companion and the SITL stand-in.

A `str`-based enum: configs, the command line and JSON logs carry the same strings ("px4",
"ardupilot") as before they are parsed, and `str()`/f-strings print the bare value.
"""

from __future__ import annotations

import argparse
from enum import Enum


class Dialect(str, Enum):
    """Which autopilot firmware speaks on the link (docs/WIRE.md §2 PX4, §3 ArduPilot)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"

    __str__ = str.__str__  # "px4", not "Dialect.PX4", in logs and messages

    @property
    def label(self) -> str:
        """The firmware's name as people write it ("PX4", "ArduPilot")."""
        return "PX4" if self == Dialect.PX4 else "ArduPilot"


DIALECT_NAMES: tuple[str, ...] = tuple(d.value for d in Dialect)


def dialect_argument(text: str) -> Dialect:
    """argparse `type=` of a --dialect option: the Dialect, or argparse's invalid-choice error."""
    try:
        return Dialect(text)
    except ValueError:
        names = ", ".join(repr(n) for n in DIALECT_NAMES)
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {names})") from None
