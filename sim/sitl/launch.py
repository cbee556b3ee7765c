"""Starting a real autopilot's SITL for a flight: which binary, its arguments, environment,
working folder and ports, per autopilot and instance number (docs/SITL.md §2-3).

Instance I moves every port, so two flights can run side by side:

| | ArduCopter SITL (`-I I`) | PX4 SIH (`-i I`) |
| --- | --- | --- |
| companion (API) | `--serial0 udpclient:127.0.0.1:14540+I` | 14580+I -> 14540+I |
| follow camera (truth) | `--serial1 udpclient:127.0.0.1:14550+I` | GCS link -> 14550+I |
| the demo (plan, pilot) | `--serial2 udpclient:127.0.0.1:14545+I` | onboard link 14280+I (we send first) |
| RC input | UDP 5501+10 I | none |
| system id | 1 | I+1 |
| frames, camera view, companion view | TCP 5610+I, 8090+I, 8095+I | the same |
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from companion.dialect import Dialect
from sim.demo.ports import Ports
from sim.sitl.params import ARDUPILOT_PARAMS, PX4_PARAMS, parm_file_text

# 0-4: each instance's ports are its own (the demo's 14545+I would be instance I+5's companion
# port, the camera view 8090+I instance I+5's companion view)
INSTANCES = tuple(range(5))
# Where to find each SITL when no --sitl-binary is given (the tests read the same ones)
BINARY_ENV = {"ardupilot-sitl": "IBVS_ARDUPILOT_SITL", "px4-sitl": "IBVS_PX4_SITL"}
COPTER_DEFAULTS_ENV = "IBVS_ARDUPILOT_DEFAULTS"


class Autopilot(str, Enum):
    """Who flies the vehicle in `ibvs demo`: the stand-in, or a real autopilot's SITL."""

    STANDIN = "standin"
    ARDUPILOT_SITL = "ardupilot-sitl"
    PX4_SITL = "px4-sitl"

    def __str__(self) -> str:
        return self.value

    @property
    def dialect(self) -> Dialect | None:
        return {Autopilot.ARDUPILOT_SITL: Dialect.ARDUPILOT,
                Autopilot.PX4_SITL: Dialect.PX4}.get(self)


class SitlError(ValueError):
    """A SITL cannot be started as asked; the message says what is missing."""


@dataclass(frozen=True)
class SitlSetup:
    """One SITL of a flight: what to run, where, and how to reach it."""

    autopilot: Autopilot
    binary: Path
    instance: int = 0
    copter_defaults: Path | None = None  # ArduCopter: the autotest's copter.parm

    @property
    def system_id(self) -> int:
        return self.instance + 1 if self.autopilot == Autopilot.PX4_SITL else 1

    @property
    def companion_port(self) -> int:
        return 14540 + self.instance

    @property
    def follow_port(self) -> int:
        return 14550 + self.instance

    @property
    def demo_url(self) -> str:
        """The demo's own link (flight plan, pilot): pymavlink connection string."""
        if self.autopilot == Autopilot.PX4_SITL:
            return f"udpout:127.0.0.1:{14280 + self.instance}"
        return f"udpin:127.0.0.1:{14545 + self.instance}"

    @property
    def rc_port(self) -> int | None:
        """ArduCopter SITL's RC input (8 little-endian uint16 PWM values per datagram)."""
        return 5501 + 10 * self.instance if self.autopilot == Autopilot.ARDUPILOT_SITL else None

    @property
    def autopilot_address(self) -> str:
        """Where the SITL's API link sends from ("" for ArduCopter: an ephemeral port)."""
        if self.autopilot == Autopilot.PX4_SITL:
            return f"127.0.0.1:{14580 + self.instance}"
        return ""

    def ports(self) -> Ports:
        """The flight's ports in the stand-in demo's terms (sim/demo/ports.py)."""
        i = self.instance
        return Ports(api_bind=14580 + i, companion=self.companion_port, gcs_bind=18570 + i,
                     gcs=self.follow_port, frames=5610 + i, mjpeg=8090 + i,
                     debug_view=8095 + i)

    def argv(self, work_dir: Path) -> list[str]:
        """The SITL's command line; ArduCopter's parameter file is written to `work_dir`."""
        if self.autopilot == Autopilot.PX4_SITL:
            return [str(self.binary), "-i", str(self.instance), "-d",
                    str(self.binary.parent.parent / "etc")]
        parm = work_dir / "companion.parm"
        parm.write_text(parm_file_text(ARDUPILOT_PARAMS))
        return [str(self.binary), "--model", "quad", "--speedup", "1", "-w",
                "-I", str(self.instance),
                "--defaults", f"{self.copter_defaults},{parm}",
                "--serial0", f"udpclient:127.0.0.1:{self.companion_port}",
                "--serial1", f"udpclient:127.0.0.1:{self.follow_port}",
                "--serial2", f"udpclient:127.0.0.1:{14545 + self.instance}"]

    def env(self, base: dict[str, str]) -> dict[str, str]:
        if self.autopilot != Autopilot.PX4_SITL:
            return dict(base)
        # PX4's rcS sets PX4_PARAM_<name> at every start (the airframe is SIH's quad-X)
        return {**base, "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx",
                **{f"PX4_PARAM_{k}": f"{v:g}" for k, v in PX4_PARAMS.items()}}


def find_sitl(autopilot: Autopilot, binary: str | Path | None, instance: int = 0,
              copter_defaults: str | Path | None = None) -> SitlSetup:
    """The SITL to fly: `binary` or its environment variable (BINARY_ENV); SitlError naming
    what is missing or wrong."""
    if autopilot == Autopilot.STANDIN:
        raise SitlError("the stand-in is not a SITL")
    env_name = BINARY_ENV[autopilot.value]
    given = binary if binary else os.environ.get(env_name, "")
    if not given:
        raise SitlError(f"{autopilot}: give the SITL binary with --sitl-binary PATH or "
                        f"${env_name} (docs/SITL.md)")
    path = Path(given).expanduser().resolve()
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise SitlError(f"{autopilot}: {path} is not an executable file")
    if instance not in INSTANCES:
        raise SitlError(f"--sitl-instance must be one of {INSTANCES}, got {instance}")
    defaults = None
    if autopilot == Autopilot.ARDUPILOT_SITL:
        # <tree>/build/sitl/bin/arducopter -> <tree>/Tools/autotest/default_params/copter.parm
        guess = path.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm" \
            if len(path.parents) > 3 else None
        chosen = copter_defaults or os.environ.get(COPTER_DEFAULTS_ENV) or guess
        defaults = Path(chosen).expanduser().resolve() if chosen else None
        if defaults is None or not defaults.is_file():
            raise SitlError(f"ardupilot-sitl: no copter.parm at {defaults}; give it with "
                            f"--sitl-defaults PATH or ${COPTER_DEFAULTS_ENV}")
    else:
        etc = path.parent.parent / "etc"
        if not (etc / "init.d-posix" / "rcS").is_file():
            raise SitlError(f"px4-sitl: no {etc}/init.d-posix/rcS beside the binary (expected "
                            "<build>/bin/px4 and <build>/etc)")
    return SitlSetup(autopilot, path, instance, defaults)
