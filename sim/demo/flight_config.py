"""The one TOML file both processes of a flight read (`--config`): the default configs and
the gains as includes, then this flight's ports, logs, clock and the spec's own tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import tomli_w

from companion.config import CONFIG_DIR
from companion.dialect import Dialect
from sim.demo.ports import Ports
from sim.demo.spec import IDEAL_CAMERA_TABLES, FlightSpec, gains_file
from sim.sitl.params import sitl_hover_param

HEADER = "# Written by `ibvs demo`: both processes read this file.\n"


def flight_tables(spec: FlightSpec, ports: Ports, out_dir: Path,
                  control_socket: Path) -> dict[str, Any]:
    """The config as nested tables: the flight's own settings, then `spec.tables` over them
    (a table name may be dotted, "links.api"; a sub-table given as a dict is merged)."""
    tables: dict[str, Any] = {
        "links": {"tcp_port": 0,
                  "api": {"bind_port": ports.api_bind, "remote_port": ports.companion},
                  "gcs": {"bind_port": ports.gcs_bind, "remote_port": ports.gcs}},
        "frames": {"port": ports.frames, "mjpeg_port": ports.mjpeg if spec.realtime else 0},
        "log": {"dir": str(out_dir / "truth")},
        # the plan follows the position on the GCS link: 1 Hz there by default
        "telemetry": {"normal": {"LOCAL_POSITION_NED": 10.0, "HEARTBEAT": 1.0}},
        "autopilot": {"dialect": spec.dialect},
        # the vehicle waits on the floor below the start; the takeoff climbs to it
        "scenario": {"spawn_ned_m": [float(spec.start_ned_m[0]), float(spec.start_ned_m[1]),
                                     0.0]},
        "service": {
            "link_url": f"udpin:127.0.0.1:{ports.companion}",
            # where the stand-in's API link sends from: nobody else is taken for it, not even
            # a stranger who talks first (docs/SAFETY.md 4)
            "autopilot_address": f"127.0.0.1:{ports.api_bind}",
            "camera_source": f"sim://127.0.0.1:{ports.frames}",
            "clock": "realtime" if spec.realtime else "lockstep",
            "log_dir": str(out_dir / "companion"),
            "control_socket": str(control_socket),
            "debug_view_port": ports.debug_view if spec.realtime else 0,
            "seed": spec.seed,
        },
    }
    if spec.dialect == Dialect.ARDUPILOT:
        # Set once on a vehicle used with the companion (docs/GAINS.md §6.8):
        # the thrust field is a thrust, and no angle boost on top of the companion's thrust.
        tables["autopilot"]["params"] = {"GUID_OPTIONS": 8, "ATC_ANGLE_BOOST": 0}
    if spec.signing_passphrase:
        tables["signing"] = {"passphrase": spec.signing_passphrase}
        tables["autopilot"].setdefault("params", {})["MAV_SIGN_CFG"] = 1  # PX4: required
        tables["service"].update(signing_passphrase=spec.signing_passphrase,
                                 signing_state_file=str(out_dir / "companion" / "signing.json"))
    camera_tables = IDEAL_CAMERA_TABLES if spec.camera == "ideal" else {}
    if spec.airframe != "standin":
        camera_tables = {**camera_tables, "physics": {"airframe": spec.airframe}}
        # the SITL's airframe hovers at its own thrust: the autopilot's hover parameter and
        # the companion's source of it as a SITL flight sets them (sim/sitl/params.py)
        tables["autopilot"].setdefault("params", {}).update(sitl_hover_param(spec.dialect))
        tables["service"]["hover_thrust_source"] = "autopilot"
    for name, values in [*camera_tables.items(), *spec.tables.items()]:
        base = tables
        for part in name.split("."):
            base = base.setdefault(part, {})
        for key, value in values.items():
            if isinstance(value, dict) and isinstance(base.get(key), dict):
                base[key] = {**base[key], **value}
            else:
                base[key] = value
    return tables


def flight_config(spec: FlightSpec, ports: Ports, out_dir: Path, control_socket: Path) -> str:
    """The flight's TOML text (the header comment, the includes, then the tables)."""
    includes = [CONFIG_DIR / "sim_default.toml", CONFIG_DIR / "companion_default.toml",
                gains_file(spec.gains)]
    document = {"include": [str(p) for p in includes],
                **flight_tables(spec, ports, out_dir, control_socket)}
    return HEADER + tomli_w.dumps(document)
