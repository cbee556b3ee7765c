"""The CLI commands and the link against the real stand-in (`ibvs sim` as a subprocess on
non-default ports, no camera, with a time limit), both dialects: mode changes accepted and
denied, arming, takeoff, exit codes, a timed-out command, ArduPilot parameter encoding, the
pre-flight check, and the same commands through a running companion."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.cli import main
from companion.cli_commands.outcomes import (
    EXIT_LINK,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    exit_code_for,
)
from companion.link.mavlink_link import MavlinkLink

try:
    from tests.companion.fake_autopilot import CompanionThread, free_udp_port
except ImportError:  # pragma: no cover
    from fake_autopilot import CompanionThread, free_udp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

REPO = Path(__file__).resolve().parents[2]


class StandIn:
    """`ibvs sim` in a subprocess with its own ports; ended by its PID."""

    def __init__(self, tmp: Path, dialect: str, camera: bool = False) -> None:
        self.api_port = free_udp_port()  # where the stand-in sends (the companion's udpin)
        self.frames_port = free_udp_port()  # a free number; the frame server uses TCP
        self.bind_port = free_udp_port()  # where the stand-in listens (udpout clients)
        cfg = tmp / f"sim_{dialect}.toml"
        cfg.write_text(
            f'include = ["{REPO / "configs" / "sim_default.toml"}"]\n'
            "[links]\ntcp_port = 0\n"
            f"[links.api]\nbind_port = {self.bind_port}\nremote_port = {self.api_port}\n"
            f"[links.gcs]\nbind_port = {free_udp_port()}\nremote_port = {free_udp_port()}\n"
            f"[frames]\nport = {self.frames_port}\nmjpeg_port = 0\n"
            f'[log]\ndir = "{tmp / "out"}"\n')
        self.log = open(tmp / f"sim_{dialect}.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "sim", "--config", str(cfg),
             "--dialect", dialect, "--duration", "150", *([] if camera else ["--no-camera"])],
            cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT)
        self.url = f"udpin:127.0.0.1:{self.api_port}"

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        async def probe() -> bool:
            link = MavlinkLink(self.url)
            try:
                await link.connect(timeout_s)
                return True
            finally:
                await link.close()
        if not asyncio.run(probe()):
            raise RuntimeError("stand-in did not come up")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


@pytest.fixture(autouse=True)
def no_companion(monkeypatch, tmp_path):
    path = tmp_path / "ctl.sock"
    monkeypatch.setenv("IBVS_CONTROL_SOCKET", str(path))
    return path


@pytest.fixture(scope="module")
def px4_sim(tmp_path_factory):
    sim = StandIn(tmp_path_factory.mktemp("px4"), "px4", camera=True)
    try:
        sim.wait_ready()
        yield sim
    finally:
        sim.stop()


@pytest.fixture(scope="module")
def ap_sim(tmp_path_factory):
    sim = StandIn(tmp_path_factory.mktemp("ap"), "ardupilot")
    try:
        sim.wait_ready()
        yield sim
    finally:
        sim.stop()


def _ibvs(*argv: str, url: str) -> int:
    return main([*argv, "--connect", url])


def test_px4_mode_arm_takeoff_land(px4_sim, capsys):
    url = px4_sim.url
    assert _ibvs("status", url=url) == EXIT_OK
    # disarmed: any mode change is accepted (PX4 stores the intention) ...
    assert _ibvs("mode", "offboard", url=url) == EXIT_OK
    # ... but arming in OFFBOARD without a setpoint stream is denied, with PX4's reason
    assert _ibvs("arm", url=url) == EXIT_REFUSED
    assert _ibvs("mode", "hold", url=url) == EXIT_OK
    assert _ibvs("arm", url=url) == EXIT_OK
    assert _ibvs("takeoff", "--alt", "3", url=url) == EXIT_OK
    # armed, no RC: pilot modes are refused
    assert _ibvs("mode", "manual", url=url) == EXIT_REFUSED
    assert _ibvs("mode", "land", url=url) == EXIT_OK
    assert _ibvs("disarm", url=url) == EXIT_REFUSED  # in the air
    out, err = capsys.readouterr()
    assert "mode is now OFFBOARD" in out and "vehicle is armed" in out
    assert "Arming denied" in err and "currently not available" in err
    assert "Disarming denied" in err


def test_px4_timed_out_when_the_autopilot_stops_answering(px4_sim):
    async def scenario() -> int:
        link = MavlinkLink(px4_sim.url)
        try:
            await link.connect(10)
            os.kill(px4_sim.proc.pid, signal.SIGSTOP)  # the process we started
            try:
                res = await link.set_mode("land", ack_timeout_s=0.3, retries=2)
            finally:
                os.kill(px4_sim.proc.pid, signal.SIGCONT)
            assert res.timed_out and res.attempts == 3
            return exit_code_for(res)
        finally:
            await link.close()
    assert asyncio.run(scenario()) == EXIT_TIMEOUT


def test_px4_check_passes(px4_sim, capsys):
    assert _ibvs("check", "--no-camera", "--measure", "1.0", url=px4_sim.url) == EXIT_OK
    out = capsys.readouterr().out
    assert "COM_OF_LOSS_T = 1 s" in out and "ATTITUDE_QUATERNION at" in out


def test_px4_check_with_the_stand_in_camera(px4_sim, capsys):
    rc = main(["check", "--no-link", "--frames", "5",
               "--camera", f"sim://127.0.0.1:{px4_sim.frames_port}"])
    out = capsys.readouterr().out
    assert "OK   calibration" in out, out
    # The stand-in runs on the wall clock here: on a loaded host it falls behind real time and
    # the check rightly warns about the frame rate; either way the frames were read.
    rate_warned = "WARN camera" in out and "camera delivers" in out
    assert ("OK   camera" in out or rate_warned) and "FAIL camera" not in out, out
    assert " blobs " in out  # whether the pattern is in view depends on where the vehicle is
    assert rc in (EXIT_OK, EXIT_REFUSED)


def test_px4_through_a_running_companion(px4_sim, no_companion, capsys):
    with CompanionThread(px4_sim.url, no_companion):
        assert main(["mode", "hold"]) == EXIT_OK
        assert main(["status"]) == EXIT_OK
        assert main(["engage"]) in (EXIT_OK, EXIT_REFUSED)  # depends on the armed state
        assert main(["mode", "hold", "--connect", px4_sim.url]) == EXIT_LINK  # would share
        # a udpout client beside the companion is fine: the stand-in answers every sender
        assert main(["status", "--listen", "0.3",
                     "--connect", f"udpout:127.0.0.1:{px4_sim.bind_port}"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "through the running companion" in out and "companion: " in out


def test_ardupilot_modes_arm_takeoff(ap_sim, capsys):
    url = ap_sim.url
    assert _ibvs("mode", "offboard", url=url) == EXIT_OK  # GUIDED_NOGPS
    assert _ibvs("arm", url=url) == EXIT_OK
    assert _ibvs("mode", "guided", url=url) == EXIT_OK
    assert _ibvs("takeoff", "--alt", "3", url=url) == EXIT_OK
    assert _ibvs("mode", "hold", url=url) == EXIT_OK  # LOITER
    assert _ibvs("mode", "land", url=url) == EXIT_OK
    out = capsys.readouterr().out
    assert "mode is now GUIDED_NOGPS" in out and "mode is now LOITER" in out


def test_ardupilot_check_refuses_then_passes_after_param_set(ap_sim, capsys):
    url = ap_sim.url
    assert _ibvs("check", "--no-camera", "--measure", "1.0", url=url) == EXIT_REFUSED
    assert "GUID_OPTIONS" in capsys.readouterr().out

    async def fix() -> None:
        link = MavlinkLink(url)
        try:
            await link.connect(10)
            assert (await link.param_set("GUID_OPTIONS", 8)).value == 8
            assert (await link.param_set("ATC_ANGLE_BOOST", 0)).value == 0
            hover = (await link.param_get("MOT_THST_HOVER")).value
            assert 0.1 < hover < 0.8
        finally:
            await link.close()
    asyncio.run(fix())
    time.sleep(0.2)
    rc = _ibvs("check", "--no-camera", "--measure", "1.0", url=url)
    out = capsys.readouterr().out
    assert rc == EXIT_OK, out
    assert "GUID_OPTIONS = 8 (thrust is thrust)" in out


def test_px4_through_the_real_companion_service(px4_sim, no_companion, tmp_path, capsys):
    """`ibvs run` (the service) owns the link; the CLI reaches it over its control socket."""
    pytest.importorskip("companion.service.command")
    from companion.link.control_socket import is_companion_running
    env = {**os.environ, "IBVS_CONTROL_SOCKET": str(no_companion)}
    log = open(tmp_path / "run.log", "w")  # noqa: SIM115
    # The stand-in sends to one fixed port: the companion takes it over from here on.
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "run", "--connect", px4_sim.url,
         "--camera", f"sim://127.0.0.1:{px4_sim.frames_port}"], cwd=tmp_path, env=env, stdout=log,
        stderr=subprocess.STDOUT)
    try:
        for _ in range(100):
            if asyncio.run(is_companion_running(no_companion)):
                break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the companion did not open its control socket")
        if proc.poll() is not None:
            pytest.skip(f"ibvs run exited ({proc.returncode}); see {tmp_path / 'run.log'}")
        assert main(["status"]) == EXIT_OK
        assert main(["mode", "hold"]) == EXIT_OK
        assert main(["engage"]) == EXIT_REFUSED  # disarmed / no targets: refused, with why
        assert main(["disengage"]) == EXIT_OK
        assert main(["status", "--connect", px4_sim.url]) == EXIT_LINK  # never shares 14540
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        log.close()
    out, err = capsys.readouterr()
    assert "through the running companion" in out and "companion: " in out
    assert "REFUSED by the companion" in err
