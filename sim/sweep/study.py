"""The variants of a study: gains and scenario settings varied as a grid or listed in a file,
each variant flown on the campaign's seeds (docs/SWEEP.md "Studies").

A variant is a set of settings over the campaign's own options, each `KEY = VALUE`:
- `gains`: the gains profile (tuned, paper, unshaped or a TOML file);
- a scenario knob (`latency`, `centroid-noise`, `gusts`, `mass-spread`, `wind`, `envelope`)
  as its option's text (sim/sweep/knobs.py);
- `TABLE.KEY` (e.g. `gains.k`, `estimator.lambda`): a config key over the gains profile's
  tables, its value a TOML value.

`--grid KEY=V1,V2,...` adds an axis (values of `wind` and `envelope`, which hold commas, are
separated by `;`); a study file (TOML) lists `[[variant]]` tables of settings (and an optional
`name`) and a `[grid]` table of axes (KEY = [V1, V2, ...]). The variants are every listed
variant (or the campaign's own settings when none is) times every combination of the axes.
Parsing is pure and raises ValueError naming the key or file and what is wrong.
"""

from __future__ import annotations

import itertools
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# knob setting -> the argparse dest of its option (sim/sweep/knobs.py KNOB_OPTIONS)
KNOB_SETTINGS = {"centroid-noise": "centroid_noise", "latency": "latency", "wind": "wind",
                 "gusts": "gusts", "mass-spread": "mass_spread", "envelope": "envelope"}
COMMA_VALUED = ("wind", "envelope")  # their grid values are separated by ";"
PROFILE = "gains"
MAX_VARIANTS = 1000


@dataclass(frozen=True)
class Variant:
    """One variant's settings (in the order given) and its name."""

    name: str = ""
    settings: dict[str, Any] = field(default_factory=dict)

    def profile(self) -> str | None:
        return self.settings.get(PROFILE)

    def knobs(self) -> dict[str, str]:
        """Knob settings by argparse dest."""
        return {KNOB_SETTINGS[k]: str(v) for k, v in self.settings.items() if k in KNOB_SETTINGS}

    def config_keys(self) -> dict[str, Any]:
        """The `TABLE.KEY` settings."""
        return {k: v for k, v in self.settings.items() if "." in k}

    def slug(self, index: int) -> str:
        """A folder name for its flights: the index, then the name's safe characters."""
        safe = re.sub(r"[^A-Za-z0-9._=+-]+", "_", self.name).strip("_")[:60]
        return f"v{index:02d}" + (f"-{safe}" if safe else "")


def check_key(key: str) -> None:
    if key == PROFILE or key in KNOB_SETTINGS:
        return
    table, _, name = key.rpartition(".")
    if not table or not name or not all(re.fullmatch(r"[A-Za-z0-9_-]+", p)
                                        for p in key.split(".")):
        raise ValueError(f"{key!r} is neither 'gains', a knob ({', '.join(KNOB_SETTINGS)}) "
                         "nor a config key TABLE.KEY")


def parse_value(key: str, text: str) -> Any:
    """A grid value from the command line: a knob's or the profile's text as it is, a config
    key's as a TOML value (a bare word that is not one is taken as a string)."""
    text = text.strip()
    if not text:
        raise ValueError(f"--grid {key}: an empty value")
    if key == PROFILE or key in KNOB_SETTINGS:
        return text
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_axis(text: str) -> tuple[str, list[Any]]:
    """`KEY=V1,V2,...` -> (KEY, [values])."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep:
        raise ValueError(f"--grid {text!r}: expected KEY=V1,V2,...")
    check_key(key)
    separator = ";" if key in COMMA_VALUED else ","
    parsed = [parse_value(key, v) for v in values.split(separator)]
    return key, parsed


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    return f"{value:g}" if isinstance(value, float) else str(value)


def default_name(settings: dict[str, Any]) -> str:
    return " ".join(f"{k}={_value_text(v)}" for k, v in settings.items())


def expand(listed: list[dict[str, Any]], axes: list[tuple[str, list[Any]]]) -> list[Variant]:
    """Every listed variant (the campaign's own settings when none is) times every
    combination of the axes' values; one variant with no settings when there is nothing."""
    bases = listed or [{}]
    keys = [k for k, _ in axes]
    if len(set(keys)) != len(keys):
        raise ValueError(f"a grid axis is given twice: {', '.join(keys)}")
    combos = list(itertools.product(*(values for _, values in axes)))
    if len(bases) * len(combos) > MAX_VARIANTS:
        raise ValueError(f"{len(bases) * len(combos)} variants: at most {MAX_VARIANTS}")
    variants: list[Variant] = []
    for base in bases:
        base = dict(base)
        name = base.pop("name", None)
        for key in base:
            check_key(key)
        for combo in combos:
            clash = set(base) & set(keys)
            if clash:
                raise ValueError(f"{', '.join(sorted(clash))}: both in a variant and a grid axis")
            settings = {**base, **dict(zip(keys, combo, strict=True))}
            grid_part = default_name(dict(zip(keys, combo, strict=True)))
            label = " ".join(p for p in (name, grid_part) if p) if name else default_name(settings)
            variants.append(Variant(label, settings))
    names = [v.name for v in variants]
    if len(variants) > 1 and len(set(names)) != len(names):
        raise ValueError("two variants have the same name: give each a distinct `name`")
    return variants


def read_study(path: Path) -> tuple[list[dict[str, Any]], list[tuple[str, list[Any]]]]:
    """A study file's listed variants and grid axes."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"--study {path}: cannot read it: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--study {path}: not valid TOML: {exc}") from None
    unknown = set(data) - {"variant", "grid"}
    if unknown:
        raise ValueError(f"--study {path}: unknown tables {', '.join(sorted(unknown))} "
                         "(expected [[variant]] and [grid])")
    listed = data.get("variant", [])
    if not isinstance(listed, list) or not all(isinstance(v, dict) for v in listed):
        raise ValueError(f"--study {path}: `variant` must be an array of tables [[variant]]")
    for v in listed:
        bad = [k for k, value in v.items() if isinstance(value, dict)]
        if bad:
            raise ValueError(f"--study {path}: write {bad[0]}'s keys as quoted dotted keys, "
                             f'e.g. "{bad[0]}.KEY" = VALUE')
        if "name" in v and not isinstance(v["name"], str):
            raise ValueError(f"--study {path}: a variant's name must be a string")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ValueError(f"--study {path}: [grid] must be a table of KEY = [values]")
    axes: list[tuple[str, list[Any]]] = []
    for key, values in _dotted(grid).items():
        check_key(key)
        if not isinstance(values, list) or not values:
            raise ValueError(f"--study {path}: grid {key} must be a non-empty list of values")
        axes.append((key, values))
    return listed, axes


def _dotted(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A grid table with its sub-tables (`[grid.gains] k = [...]`) as dotted keys."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_dotted(value, full + "."))
        else:
            out[full] = value
    return out


def set_keys(tables: dict[str, Any], keys: dict[str, Any]) -> dict[str, Any]:
    """A copy of config `tables` with each dotted key set (its tables created as needed)."""
    out = _copy(tables)
    for key, value in keys.items():
        *path, leaf = key.split(".")
        node = out
        for part in path:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"{key}: {part} is a value, not a table")
            node = child
        node[leaf] = value
    return out


def _copy(tables: dict[str, Any]) -> dict[str, Any]:
    return {k: _copy(v) if isinstance(v, dict) else v for k, v in tables.items()}


def dotted_keys(tables: dict[str, Any], prefix: str = "") -> set[str]:
    """Every leaf of nested config tables as a dotted key."""
    return set(_dotted(tables, prefix))
