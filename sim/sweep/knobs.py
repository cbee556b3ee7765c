"""The scenario knobs and the pilot envelope on the command line, shared by `ibvs sweep` and
`ibvs demo` (docs/SWEEP.md "Knobs"), so that `ibvs demo --seed K --randomize` with a
campaign's options flies its flight K.

Each knob is a value or a range `LO-HI` drawn per flight (sim/sweep/scenario.py); parsing is
pure and raises ValueError naming the option and what is wrong with it.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import fields, replace

from sim.scoring import Envelope
from sim.sweep.scenario import Ranges

# option -> (argparse dest, the Ranges field it sets = the config key, the key's table)
RANGE_OPTIONS = {
    "--centroid-noise": ("centroid_noise", "centroid_noise_px", "vision"),
    "--latency": ("latency", "latency_ms", "camera"),
    "--gusts": ("gusts", "gust_std_m_s", "physics"),
}
MAX_CENTROID_NOISE_PX = 50.0  # VisionConfig's bound on centroid_noise_px
MAX_MASS_SPREAD = 0.75  # true mass 0.25..1.75 of the assumed: inside PhysicsConfig's bounds


# every knob option: (option, metavar, help); each is read as text and parsed below
KNOB_OPTIONS = (
    ("--centroid-noise", "PX", "Gaussian noise (sigma, px) on each centroid the companion "
     "detects ([vision] centroid_noise_px), a value or a range LO-HI"),
    ("--latency", "MS", "camera exposure-to-arrival latency ([camera] latency_ms, default 40), "
     "a value or a range LO-HI, e.g. 40-80"),
    ("--wind", "N,E,D", "constant wind, m/s NED ([physics] wind_ned_m_s); a negative first "
     "component as --wind=-1,0,0"),
    ("--gusts", "STD", "Gauss-Markov gust std per axis, m/s ([physics] gust_std_m_s, 2 s time "
     "constant), a value or a range LO-HI (randomized default 0-0.25)"),
    ("--mass-spread", "F", "true mass drawn in 1-F..1+F of the assumed mass ([physics] "
     "mass_scale; randomized default 0.15)"),
    ("--envelope", "KEY=V,...", "the pilot envelope's limits (docs/SCORING.md §9), e.g. "
     "height_excursion_m=1,path_ratio=1.5; keys: " + ", ".join(f.name for f in fields(Envelope))),
)


def add_knob_arguments(parser: argparse.ArgumentParser) -> None:
    for option, metavar, text in KNOB_OPTIONS:
        parser.add_argument(option, metavar=metavar, help=text)


def parse_range(option: str, text: str) -> tuple[float, float]:
    """`V` -> (V, V); `LO-HI` -> (LO, HI); both finite, 0 <= LO <= HI."""
    parts = text.strip().split("-")
    try:
        if len(parts) not in (1, 2):
            raise ValueError
        lo, hi = float(parts[0]), float(parts[-1])
    except ValueError:
        raise ValueError(f"{option}: expected a number or a range LO-HI, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ValueError(f"{option}: need finite 0 <= LO <= HI, got {text!r}")
    return lo, hi


def parse_wind(text: str) -> tuple[float, float, float]:
    try:
        wind = tuple(float(v) for v in text.split(","))
    except ValueError:
        wind = ()
    if len(wind) != 3 or not all(math.isfinite(v) for v in wind):
        raise ValueError(f"--wind: expected three numbers N,E,D (m/s), got {text!r}")
    return wind  # type: ignore[return-value]


def parse_envelope(text: str | None) -> Envelope:
    if not text:
        return Envelope()
    known = {f.name for f in fields(Envelope)}
    limits: dict[str, float] = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise ValueError(f"--envelope: {item!r} is not KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(known))}")
        try:
            limits[key] = float(value)
        except ValueError:
            raise ValueError(f"--envelope: {key} needs a number, got {value!r}") from None
    return Envelope(**limits)


def ranges_from_args(args: argparse.Namespace) -> Ranges:
    """The campaign's Ranges: the defaults with each knob given on the command line."""
    changes: dict = {}
    for option, (dest, name, _) in RANGE_OPTIONS.items():
        if getattr(args, dest) is not None:
            changes[name] = parse_range(option, getattr(args, dest))
    noise = changes.get("centroid_noise_px")
    if noise is not None and noise[1] > MAX_CENTROID_NOISE_PX:
        raise ValueError(f"--centroid-noise must be at most {MAX_CENTROID_NOISE_PX:g} px "
                         f"([vision] centroid_noise_px), got {args.centroid_noise}")
    if args.wind is not None:
        changes["wind_ned_m_s"] = parse_wind(args.wind)
    if args.mass_spread is not None:
        spread = _number("--mass-spread", args.mass_spread)
        if not 0 <= spread <= MAX_MASS_SPREAD:
            raise ValueError(f"--mass-spread must be 0..{MAX_MASS_SPREAD:g}, got {spread:g}")
        changes["mass_scale"] = (1.0 - spread, 1.0 + spread)
    return replace(Ranges(), **changes)


def fixed_tables(args: argparse.Namespace) -> dict[str, dict]:
    """The knobs of a flight that is not randomized, as config tables: each must be one
    value (a range or a mass spread is drawn, which only --randomize does)."""
    ranges_from_args(args)  # the same checks as a campaign's
    if args.mass_spread is not None:
        raise ValueError("--mass-spread draws the mass per flight: it needs --randomize")
    tables: dict[str, dict] = {}
    for option, (dest, key, table) in RANGE_OPTIONS.items():
        text = getattr(args, dest)
        if text is None:
            continue
        lo, hi = parse_range(option, text)
        if lo != hi:
            raise ValueError(f"{option} {text}: a range is drawn per flight: it needs --randomize")
        tables.setdefault(table, {})[key] = lo
    if args.wind is not None:
        tables.setdefault("physics", {})["wind_ned_m_s"] = list(parse_wind(args.wind))
    return tables


def knob_options(args: argparse.Namespace) -> str:
    """The knobs given, as command-line text (for the replay command), in a fixed order."""
    words = []
    for option, _, _ in KNOB_OPTIONS:
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:
            value = value.strip()
            # "--wind=-1,0,0": a value that starts with "-" would read as an option
            words.append(f"{option}={value}" if value.startswith("-") else f"{option} {value}")
    return " ".join(words)


def _number(option: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{option}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{option}: expected a finite number, got {text!r}")
    return value
