"""Starting a SITL (sim/sitl/launch.py): what is missing is said before anything starts, and
the instance number moves every port, so two flights can run side by side."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from sim.demo.child_env import companion_cli_env
from sim.sitl.launch import Autopilot, SitlError, find_sitl
from sim.sitl.params import ARDUPILOT_PARAMS, PX4_PARAMS


def _fake_tree(tmp_path, autopilot: Autopilot):
    """An executable where each tree keeps its SITL, and the files found beside it."""
    if autopilot == Autopilot.ARDUPILOT_SITL:
        binary = tmp_path / "build" / "sitl" / "bin" / "arducopter"
        parm = tmp_path / "Tools" / "autotest" / "default_params" / "copter.parm"
        parm.parent.mkdir(parents=True)
        parm.write_text("FRAME_CLASS 1\n")
    else:
        binary = tmp_path / "build" / "px4_sitl_sih" / "bin" / "px4"
        rcs = binary.parent.parent / "etc" / "init.d-posix" / "rcS"
        rcs.parent.mkdir(parents=True)
        rcs.write_text("")
    binary.parent.mkdir(parents=True, exist_ok=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(binary.stat().st_mode | stat.S_IXUSR)
    return binary


def test_a_missing_binary_names_the_option_and_the_environment_variable(monkeypatch):
    monkeypatch.delenv("IBVS_PX4_SITL", raising=False)
    with pytest.raises(SitlError, match=r"--sitl-binary PATH or \$IBVS_PX4_SITL"):
        find_sitl(Autopilot.PX4_SITL, None)


def test_a_file_that_is_not_a_sitl_is_refused(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("")
    with pytest.raises(SitlError, match="not an executable file"):
        find_sitl(Autopilot.ARDUPILOT_SITL, text)
    binary = _fake_tree(tmp_path, Autopilot.PX4_SITL)
    (binary.parent.parent / "etc" / "init.d-posix" / "rcS").unlink()
    with pytest.raises(SitlError, match="rcS beside the binary"):
        find_sitl(Autopilot.PX4_SITL, binary)
    with pytest.raises(SitlError, match="--sitl-instance must be one of"):
        find_sitl(Autopilot.PX4_SITL, binary, instance=5)


def test_arducopter_finds_copter_parm_in_its_tree_and_moves_its_ports(tmp_path):
    binary = _fake_tree(tmp_path, Autopilot.ARDUPILOT_SITL)
    for instance in (0, 4):
        sitl = find_sitl(Autopilot.ARDUPILOT_SITL, binary, instance)
        argv = sitl.argv(tmp_path)
        assert argv[argv.index("-I") + 1] == str(instance)
        assert f"udpclient:127.0.0.1:{14540 + instance}" in argv  # the companion
        assert f"udpclient:127.0.0.1:{14550 + instance}" in argv  # the follow camera
        assert f"udpclient:127.0.0.1:{14545 + instance}" in argv  # the demo
        assert sitl.rc_port == 5501 + 10 * instance and sitl.system_id == 1
        defaults = argv[argv.index("--defaults") + 1].split(",")
        assert defaults[0].endswith("copter.parm")
        written = dict(line.split() for line in Path(defaults[1]).read_text().splitlines())
        assert {k: float(v) for k, v in written.items()} == ARDUPILOT_PARAMS


def test_px4_gets_its_parameters_from_the_environment_and_its_id_from_the_instance(tmp_path):
    binary = _fake_tree(tmp_path, Autopilot.PX4_SITL)
    sitl = find_sitl(Autopilot.PX4_SITL, binary, 1)
    env = sitl.env({})
    assert env["PX4_SIM_MODEL"] == "sihsim_quadx"
    assert {k[len("PX4_PARAM_"):]: float(v) for k, v in env.items()
            if k.startswith("PX4_PARAM_")} == PX4_PARAMS
    assert sitl.system_id == 2 and sitl.autopilot_address == "127.0.0.1:14581"
    assert sitl.ports().frames == 5611 and sitl.demo_url == "udpout:127.0.0.1:14281"


def test_ibvs_demo_without_a_sitl_binary_says_what_to_give(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "IBVS_ARDUPILOT_SITL"}
    result = subprocess.run(
        [sys.executable, "-m", "companion.cli", "demo", "--autopilot", "ardupilot-sitl",
         "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60,
        env=companion_cli_env(env))
    assert result.returncode == 2, result.stdout + result.stderr
    assert "IBVS_ARDUPILOT_SITL" in result.stdout and "Traceback" not in result.stderr


def test_no_two_instances_share_a_port(tmp_path):
    """Flights on different instances run side by side: every port any of them uses (the
    SITL's, the companion's, the camera's, the demo's) belongs to one instance only."""
    owners: dict[int, int] = {}
    for autopilot in (Autopilot.ARDUPILOT_SITL, Autopilot.PX4_SITL):
        binary = _fake_tree(tmp_path / autopilot.value, autopilot)
        for instance in range(5):
            sitl = find_sitl(autopilot, binary, instance)
            p = sitl.ports()
            used = {p.api_bind, p.companion, p.gcs_bind, p.gcs, p.frames, p.mjpeg,
                    p.debug_view, int(sitl.demo_url.rsplit(":", 1)[1])}
            if sitl.rc_port is not None:
                used |= {sitl.rc_port, 5760 + 10 * instance}  # RC in, SERIAL0's TCP port
            for port in used:
                assert owners.setdefault(port, instance) == instance, (autopilot, port)
