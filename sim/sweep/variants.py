"""What each variant of a campaign flies: its gains, knobs, ranges and envelope resolved over
the campaign's own options, checked before anything flies (docs/SWEEP.md "Studies").

A variant that sets config keys flies a gains file of its own: the profile's tables (its
includes resolved) with those keys set, shipped with each flight (a worker on another machine
needs no copy of it) and written to DIR/variants/ for the replay command.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import tomli_w

from companion.config import ConfigError, read_toml
from companion.dialect import Dialect
from sim.scoring import Envelope
from sim.sweep.scenario import Ranges
from sim.sweep.study import Variant, dotted_keys, set_keys

VARIANTS_DIR = "variants"


@dataclass(frozen=True)
class VariantPlan:
    """A variant resolved: what its flights fly, where their folders go."""

    name: str
    settings: dict[str, Any]
    folder: str  # under DIR/flights/ ("" for a campaign of one variant without settings)
    gains: str  # the profile or file, as given
    gains_tables: dict[str, Any] | None  # its own gains file's tables (None: `gains` as it is)
    ranges: Ranges
    envelope: Envelope
    knobs: str  # the knob options as command-line text (for the replay)

    def identity(self) -> dict:
        """What decides this variant's flights (for the campaign's description)."""
        return {"name": self.name, "settings": self.settings, "gains": self.gains,
                "ranges": asdict(self.ranges), "envelope": asdict(self.envelope),
                "knobs": self.knobs}

    def replay_gains(self, out_dir: Path) -> str:
        """The --gains of its replay command."""
        if self.gains_tables is None:
            return self.gains
        return str(out_dir / VARIANTS_DIR / f"{self.folder}.toml")


def resolve(variants: list[Variant], args: argparse.Namespace) -> list[VariantPlan]:
    """Each variant over the campaign's options `args` (its --gains, --dialect and knobs);
    ValueError naming the variant and what is wrong."""
    from sim.demo.spec import gains_file
    from sim.sweep.knobs import knob_options, parse_envelope, ranges_from_args

    plans = []
    single = len(variants) == 1 and not variants[0].settings
    for index, variant in enumerate(variants):
        where = f"variant {variant.name!r}: " if variant.settings else ""
        try:
            knob_args = argparse.Namespace(**{**vars(args), **variant.knobs()})
            ranges, envelope = ranges_from_args(knob_args), parse_envelope(knob_args.envelope)
            gains = variant.profile() or args.gains
            tables = None
            if variant.config_keys():
                base = read_toml(gains_file(gains))
                base.pop("_source", None)
                tables = set_keys(base, variant.config_keys())
        except (ValueError, ConfigError) as exc:
            raise ValueError(f"{where}{exc}") from None
        plan = VariantPlan(variant.name, variant.settings,
                           "" if single else variant.slug(index + 1), gains, tables, ranges,
                           envelope, knob_options(knob_args))
        if tables is not None:
            try:
                check_config(plan, args.dialect, variant.config_keys())
            except (ValueError, ConfigError) as exc:
                raise ValueError(f"{where}{exc}") from None
        plans.append(plan)
    return plans


def check_config(plan: VariantPlan, dialect: Dialect, keys: dict[str, Any]) -> None:
    """Both programs load the flight config this variant gives (unknown keys, bad values
    and the companion's safe envelope refused here, before anything flies); a key the flight
    or its scenario sets itself, which would override the variant's, is refused too."""
    from companion.service.config import load_companion_config
    from sim.config import load_sim_config
    from sim.demo.flight_config import flight_config, flight_tables
    from sim.demo.ports import Ports
    from sim.sweep.campaign import flight_spec

    with tempfile.TemporaryDirectory(prefix="ibvs-variant-") as tmp:
        folder = Path(tmp)
        gains_path = write_gains(folder / "gains.toml", plan.gains_tables or {})
        spec, _ = flight_spec(0, dialect, str(gains_path), folder, plan.ranges,
                              envelope=plan.envelope)
        socket_path = folder / "companion.sock"
        overridden = dotted_keys(flight_tables(spec, Ports(), folder, socket_path)) & set(keys)
        if overridden:
            raise ValueError(f"{', '.join(sorted(overridden))}: set by the flight or its "
                             "scenario (use the knob, or leave it to the flight)")
        config = folder / "flight.toml"
        config.write_text(flight_config(spec, Ports(), folder, socket_path))
        load_companion_config(config)
        load_sim_config(config)


def write_gains(path: Path, tables: dict[str, Any]) -> Path:
    """A variant's gains file (its tables, no includes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# A study variant's gains: the profile's tables with its keys set.\n"
                    + tomli_w.dumps(tables))
    return path


def write_replay_files(plans: list[VariantPlan], out_dir: Path) -> None:
    """DIR/variants/<folder>.toml of every variant that has a gains file of its own."""
    for plan in plans:
        if plan.gains_tables is not None:
            write_gains(Path(plan.replay_gains(out_dir)), plan.gains_tables)
