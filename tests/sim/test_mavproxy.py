"""MAVProxy 1.8.75, a real ground station, against the stand-in's GCS link (docs/WIRE.md §7.2).

MAVProxy is installed into a virtual environment of its own under a cache directory
(`$IBVS_CACHE_DIR`, default `~/.cache/ibvs`), with `--no-deps` plus the few modules a console
session imports, so the project's headless OpenCV environment is never touched. The test is
skipped (with the reason) only when the package registry cannot be reached.
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from standin_harness import RunningSim

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

MAVPROXY_VERSION = "1.8.75"
SPEED = 2.0  # the stand-in at twice real time: MAVProxy's own timeouts are generous
PACKAGES = [f"mavproxy=={MAVPROXY_VERSION}", "pymavlink==2.4.50", "pyserial", "pynmeagps",
            "defusedxml", "future", "lxml"]
_NETWORK_HINTS = ("No matching distribution", "Could not find a version", "connection",
                  "Connection", "Temporary failure", "Network is unreachable", "timed out")


def _mavproxy() -> Path:
    cache = Path(os.environ.get("IBVS_CACHE_DIR", Path.home() / ".cache" / "ibvs"))
    venv = cache / f"mavproxy-{MAVPROXY_VERSION}"
    exe = venv / "bin" / "mavproxy.py"
    if exe.exists():
        return exe
    cache.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q",
           "--disable-pip-version-check"]
    for args in (["--no-deps", PACKAGES[0], PACKAGES[1]], PACKAGES[2:]):
        proc = subprocess.run(pip + args, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            out = proc.stderr + proc.stdout
            if any(h in out for h in _NETWORK_HINTS):
                pytest.skip(f"cannot install MAVProxy: package registry unreachable: "
                            f"{out.strip().splitlines()[-1]}")
            raise RuntimeError(f"pip failed installing MAVProxy:\n{out}")
    assert exe.exists(), f"MAVProxy installed but {exe} is missing"
    return exe


class Console:
    """A MAVProxy process whose stdout is read by a thread into a queue."""

    def __init__(self, exe: Path, port: int):
        self.proc = subprocess.Popen(
            [str(exe), f"--master=udpin:127.0.0.1:{port}", "--no-state"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, cwd=str(exe.parent))
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, text: str, timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n"
                             + "\n".join(self.seen[-25:]))

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5)


def _until(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not predicate():
        time.sleep(0.05)
    return bool(predicate())


def test_mavproxy_mode_params_arm_takeoff_land_disarm():
    exe = _mavproxy()
    with RunningSim("px4", speed=SPEED) as rs:
        console = Console(exe, rs.gcs_port)
        try:
            console.expect("Detected vehicle 1:1", 15)
            console.expect("online system 1", 10)
            console.expect(f"Received {len(rs.sim.ap.params)} parameters", 20)
            console.send("long DO_SET_MODE 1 4 3")
            console.expect("DO_SET_MODE: ACCEPTED")
            console.send("arm throttle")
            console.expect("COMPONENT_ARM_DISARM: ACCEPTED")
            console.expect("ARMED")
            console.send("takeoff 3")
            console.expect("NAV_TAKEOFF: ACCEPTED")
            console.expect("Mode TAKEOFF")
            console.expect("Mode LOITER", 15)
            assert rs.sim.truth.position_ned[2] == pytest.approx(-3.0, abs=0.3)
            console.send("param set MPC_THR_HOVER 0.42")
            assert _until(lambda: abs(rs.sim.ap.params.get("MPC_THR_HOVER") - 0.42) < 1e-6)
            console.send("param show MPC_THR_HOVER")
            console.expect("MPC_THR_HOVER    0.41999")
            console.send("param set COM_OBL_RC_ACT 4")
            assert _until(lambda: rs.sim.ap.params.get("COM_OBL_RC_ACT") == 4)
            console.send("param show COM_OBL_RC_ACT")
            console.expect("COM_OBL_RC_ACT   4")
            assert rs.sim.ap.params.get("COM_OBL_RC_ACT") == 4
            console.send("long NAV_LAND 0 0 0 0 0 0 0")
            console.expect("NAV_LAND: ACCEPTED")
            console.expect("Mode LAND")
            console.expect("DISARMED", 20)  # auto-disarm after touchdown
            console.send("disarm")
            console.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        finally:
            console.close()


def test_mavproxy_ardupilot_modes_arm_takeoff_land():
    exe = _mavproxy()
    with RunningSim("ardupilot", speed=SPEED) as rs:
        console = Console(exe, rs.gcs_port)
        try:
            console.expect("online system 1", 15)
            console.expect(f"Received {len(rs.sim.ap.params)} parameters", 20)
            console.send("mode GUIDED_NOGPS")
            console.expect("Mode GUIDED_NOGPS")
            console.send("mode GUIDED")
            console.expect("Mode GUIDED")
            console.send("arm throttle")
            console.expect("COMPONENT_ARM_DISARM: ACCEPTED")
            console.expect("ARMED")
            console.send("takeoff 2")
            console.expect("NAV_TAKEOFF: ACCEPTED")
            assert _until(lambda: rs.sim.truth.position_ned[2] < -1.8, 8)
            console.send("param set GUID_OPTIONS 8")
            assert _until(lambda: rs.sim.ap.params.get("GUID_OPTIONS") == 8)
            console.send("mode LAND")
            console.expect("Mode LAND")
            console.expect("DISARMED", 20)
        finally:
            console.close()
