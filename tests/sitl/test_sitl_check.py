"""`ibvs check` against real SITLs: it passes on each as `ibvs demo --autopilot` configures it
(deploy/README.md §2), and fails, naming the parameter, when any one the README marks as
required is set wrong on the running SITL (then restored).

Skipped without the binaries' environment variables (docs/SITL.md §8).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time

import pytest

from sim.demo.child_env import companion_cli_env
from sim.demo.spec import FlightSpec
from sim.sitl.flight import prepare, sitl_spec_fields, start_autopilot_and_camera
from tests.sitl.conftest import INSTANCE, sitl_binary

EXIT_OK, EXIT_REFUSED = 0, 3  # companion/cli_commands/outcomes.py
# name -> a value deploy/README.md §2 says the check must refuse
WRONG = {
    "ardupilot-sitl": {"GUID_OPTIONS": 0, "GUID_TIMEOUT": 5.0, "ATC_ANGLE_BOOST": 1,
                       "MOT_THST_HOVER": 0.05},
    "px4-sitl": {"COM_OF_LOSS_T": 5.0, "COM_OBL_RC_ACT": 6, "MPC_THR_HOVER": 0.9},  # PX4 clamps it to MPC_THR_MIN .. MAX
}
MAV_PARAM_TYPE_REAL32 = 9
SYSTEM_ID = {"ardupilot-sitl": "MAV_SYSID", "px4-sitl": "MAV_SYS_ID"}


class Sitl:
    """A running SITL and its follow camera, a link to set its parameters, `ibvs check`."""

    def __init__(self, autopilot: str, out_dir) -> None:
        from pymavlink import mavutil

        spec = FlightSpec(seed=0, out_dir=out_dir,
                          **sitl_spec_fields(autopilot, sitl_binary(autopilot), INSTANCE))
        self.run = prepare(spec)
        self.processes = start_autopilot_and_camera(self.run, print)
        self.conn = mavutil.mavlink_connection(self.run.sitl.demo_url, source_system=255,
                                               source_component=190)
        self.sysid = self.run.sitl.system_id
        self.types: dict[str, int] = {}  # MAV_PARAM_TYPE of each parameter read

    def param(self, name: str, value: float | None = None, timeout_s: float = 10.0) -> float:
        """Set `name` (when `value` is given) and read it back: the value the autopilot
        reports (an echo of an earlier request may come first: a set is repeated until the
        report shows it, or the time is up)."""
        deadline = time.monotonic() + timeout_s
        seen = None
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # PX4's link answers who talks to it
            kind = self.types.get(name)
            if value is None or kind is None:
                self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            else:
                self.conn.mav.param_set_send(self.sysid, 1, name.encode(),
                                             self._encode(value, kind), kind)
            msg = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if msg is not None and msg.param_id == name:
                self.types[name] = msg.param_type
                seen = self._decode(msg.param_value, msg.param_type)
                if value is None or abs(seen - value) < 1e-6:
                    return seen
        if seen is None:
            raise AssertionError(f"no PARAM_VALUE of {name} within {timeout_s:g} s")
        return seen

    def _bytewise(self, kind: int) -> bool:
        """PX4 carries integer parameters as their bytes in the float field; ArduPilot as
        the integer's value."""
        return self.run.sitl.autopilot.value == "px4-sitl" and kind != MAV_PARAM_TYPE_REAL32

    def _encode(self, value: float, kind: int) -> float:
        if self._bytewise(kind):
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def _decode(self, value: float, kind: int) -> float:
        if self._bytewise(kind):
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return float(value)

    def check(self, config=None) -> subprocess.CompletedProcess:
        env = {**companion_cli_env(os.environ),
               "XDG_RUNTIME_DIR": str(self.run.socket_path.parent)}
        return subprocess.run(
            [sys.executable, "-m", "companion.cli", "check", "--config",
             str(config or self.run.cfg_path), "--frames", "5"],
            capture_output=True, text=True, timeout=120, env=env)

    def close(self) -> None:
        self.conn.close()
        for p in reversed(self.processes):
            p.stop()


@pytest.fixture(scope="module", params=["ardupilot-sitl", "px4-sitl"])
def sitl(request, tmp_path_factory):
    running = Sitl(request.param, tmp_path_factory.mktemp(request.param.replace("-", "_")))
    try:
        running.param(next(iter(WRONG[request.param])), timeout_s=60.0)  # up and answering
        yield request.param, running
    finally:
        running.close()


def test_check_passes_on_the_configured_sitl_and_fails_on_each_required_parameter(sitl):
    autopilot, running = sitl
    first = running.check()
    assert first.returncode == EXIT_OK, first.stdout + first.stderr
    for name, wrong in WRONG[autopilot].items():
        good = running.param(name)  # its type first
        assert abs(running.param(name, wrong) - wrong) < 1e-6
        try:
            result = running.check()
        finally:
            running.param(name, good)
        assert result.returncode == EXIT_REFUSED, f"{name}:\n{result.stdout}"
        assert any(line.startswith("FAIL") and name in line
                   for line in result.stdout.splitlines()), (name, result.stdout)


def test_check_names_the_system_id_parameter_of_the_current_release(sitl, tmp_path):
    autopilot, running = sitl
    pinned = tmp_path / "other_system.toml"
    pinned.write_text(f'include = ["{running.run.cfg_path}"]\n'
                      "[service]\nautopilot_system_id = 7\n")
    result = running.check(pinned)
    assert result.returncode == EXIT_REFUSED, result.stdout
    assert any(line.startswith("FAIL") and SYSTEM_ID[autopilot] in line
               for line in result.stdout.splitlines()), result.stdout
