"""The companion service against a small fake autopilot and a fake camera, in-process over
UDP loopback: start-up, engage, disengage on mode change, failsafes, garbage, bad config.

The fake autopilot speaks just enough MAVLink (PX4 or ArduPilot HEARTBEAT, ATTITUDE_QUATERNION,
HIGHRES_IMU, EXTENDED_SYS_STATE, LOCAL_POSITION_NED, COMMAND_ACK, PARAM_VALUE,
AUTOPILOT_VERSION) and records every SET_ATTITUDE_TARGET. Waits are bounded loops with
timeouts; nothing asserts on wall-clock durations.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import socket
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
from pymavlink import mavutil

import companion.link.mavlink_link  # noqa: F401  (sets MAVLINK20 before pymavlink loads)
from companion.config import CONFIG_DIR
from companion.core.camera_model import CameraModel, world_to_body
from companion.io.frame_protocol import Frame
from companion.io.frame_source import SourceBase
from companion.link import modes
from companion.service import state_machine as sm
from companion.service.config import CompanionConfig, load_companion_config
from companion.service.flight_log import read_flight_log
from companion.service.service import CompanionService
from companion.vision.synthetic import SyntheticBlob, render_frame

try:
    from tests.companion.fake_autopilot import FakePort
except ImportError:  # pragma: no cover - depends on pytest's import mode
    from fake_autopilot import FakePort

pytestmark = pytest.mark.timeout(60)

POSE = np.array([0.3, 0.2, -1.5])


_handed_out: set[int] = set()


def free_udp_port() -> int:
    """A free loopback UDP port, never one this test module handed out before."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port


# ------------------------------------------------------------------------------ the fakes


@dataclass
class FakeAutopilot:
    port: int
    dialect: str = "px4"
    armed: bool = False
    mode: str = "hold"
    landed_state: int = 2  # in air
    send_attitude: bool = True
    send_position: bool = True
    params: dict = field(default_factory=dict)
    setpoints: list = field(default_factory=list)  # (local time, mode, q, thrust)
    commands: list = field(default_factory=list)
    statustexts: list = field(default_factory=list)
    named_floats: dict = field(default_factory=dict)
    key: bytes | None = None  # MAVLink 2 signing key: sign everything, check what arrives

    def __post_init__(self) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}",
                                               source_system=1, source_component=1)
        if self.key is not None:
            self.conn.setup_signing(self.key, sign_outgoing=True)
        self.t0 = time.monotonic()
        self._task: asyncio.Task | None = None

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.t0) * 1000)

    @property
    def custom_mode(self) -> int:
        return modes.resolve(self.dialect, self.mode).custom_mode

    def heartbeat(self) -> None:
        info = modes.resolve(self.dialect, self.mode)
        autopilot = 12 if self.dialect == "px4" else 3
        self.conn.mav.heartbeat_send(2, autopilot, info.base_mode(self.armed), info.custom_mode, 4)

    async def run(self) -> None:
        i = 0
        while True:
            ms = self.boot_ms()
            if i % 10 == 0:
                self.heartbeat()  # 10 Hz: quick detection in tests
                self.conn.mav.extended_sys_state_send(0, self.landed_state)
                if self.send_position:
                    self.conn.mav.local_position_ned_send(ms, *POSE, 0, 0, 0)
            if self.send_attitude:
                self.conn.mav.attitude_quaternion_send(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                self.conn.mav.highres_imu_send(ms * 1000, 0, 0, -9.80665, 0, 0, 0, 0, 0, 0, 0,
                                               0, 0, 20.0, 0x3FFF)
            self._receive()
            i += 1
            await asyncio.sleep(0.01)

    def _receive(self) -> None:
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception:
                continue
            if msg is None:
                return
            t = msg.get_type()
            if t == "SET_ATTITUDE_TARGET":
                self.setpoints.append((time.monotonic(), self.mode, list(msg.q), msg.thrust))
            elif t == "COMMAND_LONG":
                self._command(msg)
            elif t == "PARAM_REQUEST_READ":
                name = msg.param_id
                if name in self.params:
                    value = self.params[name]
                    ptype = 9 if isinstance(value, float) else 6  # REAL32 / INT32 (C cast)
                    self.conn.mav.param_value_send(name.encode(), float(value), ptype,
                                                   len(self.params), 0)
            elif t == "STATUSTEXT":
                self.statustexts.append(msg.text)
            elif t == "NAMED_VALUE_FLOAT":
                self.named_floats[msg.name] = msg.value

    def _command(self, msg) -> None:
        self.commands.append((msg.command, msg.param1, msg.param2, msg.param3))
        result = 0
        if msg.command == 512 and int(msg.param1) == 148:
            self.conn.mav.command_ack_send(msg.command, 0)
            self.conn.mav.autopilot_version_send(64 | 4, 0x01020300, 0, 0, 0, bytes(8), bytes(8),
                                                 bytes(8), 0, 0, 0)
            return
        if msg.command == 176:  # DO_SET_MODE
            info = modes.from_set_mode_command(self.dialect, msg.param1, msg.param2, msg.param3)
            if info is None:
                result = 3
            else:
                self.mode = info.name
        self.conn.mav.command_ack_send(msg.command, result)
        if msg.command == 176:
            self.heartbeat()

    def set_mode_by_pilot(self, mode: str) -> None:
        self.mode = mode
        self.heartbeat()

    def start(self) -> None:
        self._task = asyncio.create_task(self.run())

    async def fall_silent(self) -> None:
        """Stop answering and sending (its socket stays open), as a hung autopilot would."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def stop(self) -> None:
        await self.fall_silent()
        self.conn.close()


class FakeCamera(SourceBase):
    """25 Hz frames of the pattern seen level from POSE, stamped on the fake's clock. A
    `FrameSource` without lockstep ticks: the service reads it free-running, in its own task."""

    def __init__(self, cfg: CompanionConfig, ap: FakeAutopilot) -> None:
        super().__init__("fake camera", None)
        self.ap = ap
        self.show_targets = True
        cam = CameraModel.from_config(cfg.camera)
        pts_body = world_to_body(cfg.targets.points_inertial(), POSE, np.eye(3))
        px = cam.project_cam(cam.body_to_cam(pts_body))
        depth = -POSE[2]
        blobs = [SyntheticBlob(float(x), float(y), tuple(b.rgb), cfg.camera.fx_px * b.radius_m / depth)
                 for (x, y), b in zip(px, cfg.targets.blobs, strict=False)]
        w, h = cfg.camera.width_px, cfg.camera.height_px
        self.image = render_frame(w, h, blobs, seed=1, noise_sigma=1.0)
        self.blank = render_frame(w, h, [], seed=1, noise_sigma=1.0)
        self.seq = 0
        self._next = time.monotonic()

    def read(self, timeout_s: float = 1.0) -> Frame:
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = max(self._next + 0.04, time.monotonic() - 0.04)
        self.seq += 1
        image = self.image if self.show_targets else self.blank
        return Frame(self.seq, self.ap.boot_ms() * 1000 - 20_000, image)

    def close(self) -> None:
        pass


def make_config(tmp_path, port: int, **service_overrides) -> CompanionConfig:
    cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
    svc = cfg.service.model_copy(update={
        "link_url": f"udpin:127.0.0.1:{port}", "log_dir": str(tmp_path),
        "failsafe_hover_s": 0.3, "failsafe_retry_s": 1.0, "targets_lost_timeout_s": 0.3,
        "control_socket": str(tmp_path / "ctl.sock"), "stream_check_s": 0.2,
        **service_overrides})
    return cfg.model_copy(update={"service": svc})


async def wait_for(predicate, timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


class Harness:
    def __init__(self, tmp_path, dialect="px4", params=None, control_socket=False, key=None,
                 **overrides):
        self.port = free_udp_port()
        self.cfg = make_config(tmp_path, self.port, **overrides)
        self.ap = FakeAutopilot(self.port, dialect=dialect, params=params or {}, key=key)
        self.camera = FakeCamera(self.cfg, self.ap)
        self.service = CompanionService(self.cfg, frame_source=self.camera,
                                        control_socket=control_socket)

    async def __aenter__(self) -> Harness:
        await self.service.start()
        self.ap.start()
        await wait_for(lambda: self.service.machine.state == sm.State.READY, 5.0, "ready")
        await wait_for(lambda: self.service.setup.done, 8.0, "autopilot setup")
        await wait_for(lambda: self.service.control.targets_visible, 5.0, "targets in view")
        return self

    async def __aexit__(self, *exc) -> None:
        await self.service.shutdown()
        await self.ap.stop()

    async def engage(self) -> sm.Reply:
        self.ap.armed = True
        self.ap.set_mode_by_pilot("offboard" if self.ap.dialect == "px4" else "guided_nogps")
        await wait_for(lambda: self.service.observe(self.service.clock.now()).in_control_mode,
                       3.0, "mode seen")
        return await self.service.request(sm.Request.ENGAGE)


def finite_setpoints(setpoints) -> bool:
    return all(np.all(np.isfinite(q)) and math.isfinite(th) and 0 <= th <= 1
               for _, _, q, th in setpoints)


# ---------------------------------------------------------------------------------- tests


async def test_ready_streams_neutral_setpoints_px4(tmp_path):
    async with Harness(tmp_path) as h:
        n = len(h.ap.setpoints)
        await wait_for(lambda: len(h.ap.setpoints) > n + 10, 3.0, "setpoints")
        _, _, q, thrust = h.ap.setpoints[-1]
        np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-6)  # level, yaw 0 held
        assert thrust == pytest.approx(h.cfg.vehicle.hover_thrust, abs=0.01)  # airborne
        # Streams were requested, the version asked for.
        requested = {int(p1) for c, p1, *_ in h.ap.commands if c == 511}
        assert {31, 105, 245, 32} <= requested
        assert any(c == 512 for c, *_ in h.ap.commands)


async def test_engage_then_disengage_on_mode_change_at_the_heartbeats_receipt(tmp_path):
    async with Harness(tmp_path) as h:
        reply = await h.engage()
        assert reply.accepted, reply.message
        assert h.service.machine.state == sm.State.ENGAGED
        await wait_for(lambda: h.service.control.latest is not None
                       and h.service.control.latest.terms is not None, 3.0, "a control frame")
        await wait_for(lambda: any(t.startswith("IBVS engaged") for t in h.ap.statustexts),
                       2.0, "the transition's STATUSTEXT at the autopilot")
        # The pilot switches to POSCTL: record the step count and the state when that
        # HEARTBEAT arrives (this subscriber runs after the service's own).
        seen: dict = {}

        def on_hb(msg):
            if "hb_step" not in seen and msg.custom_mode == modes.resolve("px4", "position").custom_mode:
                seen["hb_step"] = h.service.steps
                seen["state"] = h.service.machine.state
        unsub = h.service.link.subscribe("HEARTBEAT", on_hb)
        h.ap.set_mode_by_pilot("position")
        await wait_for(lambda: h.service.machine.state == sm.State.READY, 2.0, "disengaged")
        unsub()
        i = next(i for i, tr in enumerate(h.service.transitions)
                 if tr.to_state == sm.State.READY and "left the control mode" in tr.reason)
        # Disengaged on the HEARTBEAT's receipt, before any further step could send a
        # control setpoint.
        assert seen["state"] == sm.State.READY
        assert h.service.transition_steps[i] == seen["hb_step"]
        # Never re-engages by itself, even back in OFFBOARD.
        h.ap.set_mode_by_pilot("offboard")
        await asyncio.sleep(0.3)
        assert h.service.machine.state == sm.State.READY
        assert finite_setpoints(h.ap.setpoints)
    # The flight log has each mode change at its receipt, on the service clock.
    reports = [r for r in read_flight_log(h.service.log_path) if r.get("kind") == "heartbeat"]
    modes_seen = [(r["mode"], r["in_control_mode"]) for r in reports]
    assert modes_seen[-3:] == [("OFFBOARD", True), ("POSCTL", False), ("OFFBOARD", True)], reports


async def test_engage_refused_when_disarmed(tmp_path):
    async with Harness(tmp_path) as h:
        reply = await h.service.request(sm.Request.ENGAGE)
        assert not reply.accepted and "not armed" in reply.message
        assert h.service.machine.state == sm.State.READY


async def test_failsafe_targets_lost_then_hold(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        h.camera.show_targets = False
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 3.0, "failsafe")
        assert "targets lost" in h.service.machine.reason
        # Level at hover thrust while in failsafe.
        await asyncio.sleep(0.1)
        _, _, q, thrust = h.ap.setpoints[-1]
        R_z = 1 - 2 * (q[1] ** 2 + q[2] ** 2)
        assert R_z == pytest.approx(1.0, abs=1e-3)
        assert thrust == pytest.approx(h.service.control.hover_thrust, abs=0.02)
        # Then it asks for hold (position valid); the autopilot switches; back to ready.
        await wait_for(lambda: h.ap.mode == "hold", 3.0, "hold requested")
        await wait_for(lambda: h.service.machine.state == sm.State.READY, 2.0, "ready")
        assert "hold" in h.service.mode_requests


async def test_failsafe_attitude_stale_lands_without_position(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        h.ap.send_position = False
        await asyncio.sleep(1.2)  # let the position go stale
        h.ap.send_attitude = False
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 3.0, "failsafe")
        assert "attitude stream stale" in h.service.machine.reason
        await wait_for(lambda: h.ap.mode == "land", 3.0, "land requested")
        assert h.service.mode_requests[0] == "land"


async def test_failsafe_depth_out_of_bounds(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        from companion.core.law import AdaptiveState

        beyond = 2.0 * h.cfg.limits.max_depth_m  # outside whatever the vehicle config allows
        h.service.control.adaptive = AdaptiveState(dhat=beyond, rhohat=1.0)
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 2.0, "failsafe")
        assert "depth estimate" in h.service.machine.reason


async def test_failsafe_q_near_singular(tmp_path):
    async with Harness(tmp_path, q_min_eigenvalue=50.0) as h:  # every view is "singular"
        assert (await h.engage()).accepted
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 2.0, "failsafe")
        assert "singular" in h.service.machine.reason


async def test_garbage_mavlink_is_rejected_not_fatal(tmp_path):
    async with Harness(tmp_path) as h:
        rng = np.random.default_rng(0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(50):
                s.sendto(rng.integers(0, 256, int(rng.integers(1, 300))).astype(np.uint8).tobytes(),
                         ("127.0.0.1", h.port))
            s.sendto(b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" + b"\x00" * 11, ("127.0.0.1", h.port))
        n = len(h.ap.setpoints)
        await wait_for(lambda: len(h.ap.setpoints) > n + 10, 3.0, "setpoints after garbage")
        c = h.service.link.counters
        assert c.garbage + c.bad_crc > 0
        assert finite_setpoints(h.ap.setpoints)
        assert h.service.machine.state == sm.State.READY


async def test_ardupilot_refuses_without_guid_options_and_streams_only_in_guided_nogps(tmp_path):
    params = {"GUID_OPTIONS": 0, "ATC_ANGLE_BOOST": 1}
    async with Harness(tmp_path, dialect="ardupilot", params=params) as h:
        h.ap.mode = "guided"
        await asyncio.sleep(0.3)
        assert not h.ap.setpoints  # a setpoint in GUIDED would end position hold
        reply = await h.engage()
        assert not reply.accepted
        assert "GUID_OPTIONS" in reply.message and "ATC_ANGLE_BOOST" in reply.message
        await wait_for(lambda: len(h.ap.setpoints) > 5, 3.0, "neutral stream in GUIDED_NOGPS")
        assert all(m == "guided_nogps" for _, m, _, _ in h.ap.setpoints)


async def test_ardupilot_engages_with_params_set(tmp_path):
    params = {"GUID_OPTIONS": 8, "ATC_ANGLE_BOOST": 0}
    async with Harness(tmp_path, dialect="ardupilot", params=params) as h:
        reply = await h.engage()
        assert reply.accepted, reply.message


async def test_control_socket_engage_and_status(tmp_path):
    from companion.link.control_socket import ControlClient, ControlError

    harness = Harness(tmp_path, control_socket=True)
    async with harness as h, ControlClient(h.cfg.service.control_socket) as client:
        status = await client.request("status")
        assert status["companion"]["state"] == "ready"
        with pytest.raises(ControlError) as err:
            await client.request("engage")
        assert err.value.code == "refused" and "not armed" in str(err.value)
        h.ap.armed = True
        h.ap.set_mode_by_pilot("offboard")
        await asyncio.sleep(0.3)
        result = await client.request("engage")
        assert result["state"] == "engaged"
        result = await client.request("disengage")
        assert result["state"] == "ready"


async def test_flight_log_and_tlog(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        await asyncio.sleep(0.5)
        log_path, tlog_path = h.service.log_path, h.service.tlog_path
    records = list(read_flight_log(log_path))
    assert records[0]["kind"] == "header"
    assert records[0]["config"]["gains"]["k"] == pytest.approx(h.service.cfg.gains.k)
    assert "software_version" in records[0]
    kinds = {r["kind"] for r in records}
    assert {"step", "frame", "event", "autopilot"} <= kinds
    engaged_frames = [r for r in records if r["kind"] == "frame" and r["engaged"] and r["W"]]
    assert engaged_frames and engaged_frames[-1]["L_meas"] is not None
    tlog = mavutil.mavlink_connection(str(tlog_path))
    types = set()
    while True:
        m = tlog.recv_match()
        if m is None:
            break
        types.add(m.get_type())
    assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "SET_ATTITUDE_TARGET"} <= types


async def test_named_value_floats_published(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        await wait_for(lambda: {"dhat", "rhohat", "delta", "L_meas"} <= set(h.ap.named_floats),
                       3.0, "named values")


# ----------------------------------------------------------------------- ibvs run errors


def run_args(**kw) -> argparse.Namespace:
    base = dict(config=str(CONFIG_DIR / "companion_default.toml"), connect=None, baud=None,
                camera=None, lockstep=False, engage_on_mode=False, log_dir=None, duration=0.5,
                verbose=False)
    base.update(kw)
    return argparse.Namespace(**base)


def test_bad_config_gives_clear_error(tmp_path, capsys):
    from companion.service import command

    bad = tmp_path / "bad.toml"
    bad.write_text('include = ["%s"]\n[service]\nsetpoint_rate_hz = 5\nbogus = 1\n'
                   % (CONFIG_DIR / "companion_default.toml"))
    assert command.run(run_args(config=str(bad))) == command.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "service.setpoint_rate_hz" in err and "service.bogus" in err
    assert "Traceback" not in err
    assert command.run(run_args(config=str(tmp_path / "nope.toml"))) == command.EXIT_CONFIG
    assert "no such config file" in capsys.readouterr().err


def test_missing_camera_gives_clear_error(tmp_path, capsys):
    from companion.service import command

    cfg = tmp_path / "c.toml"
    cfg.write_text('include = ["%s"]\n[service]\ncamera_open_timeout_s = 0.3\ntlog = false\n'
                   % (CONFIG_DIR / "companion_default.toml"))
    port = free_udp_port()  # nothing listens on this TCP port either (almost surely)
    code = command.run(run_args(config=str(cfg), camera=f"sim://127.0.0.1:{port}",
                                log_dir=str(tmp_path), connect=f"udpin:127.0.0.1:{free_udp_port()}"))
    assert code == command.EXIT_CAMERA
    err = capsys.readouterr().err
    assert "camera" in err and "ibvs sim" in err and "Traceback" not in err
    code = command.run(run_args(config=str(cfg), camera=str(tmp_path / "none.mp4"),
                                log_dir=str(tmp_path), connect=f"udpin:127.0.0.1:{free_udp_port()}"))
    assert code == command.EXIT_CAMERA
    assert "no such video file" in capsys.readouterr().err


def test_bad_override_gives_clear_error(tmp_path, capsys):
    from companion.service import command

    assert command.run(run_args(connect="bogus://x")) == command.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "link_url" in err and "unknown connection string" in err and "Traceback" not in err


if os.environ.get("IBVS_SERVICE_DEBUG"):
    import logging

    logging.basicConfig(level=logging.DEBUG)


# ------------------------------------------------------------- against the real stand-in


def free_tcp_port() -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port


class StandIn:
    """`ibvs sim --lockstep` as a subprocess on free loopback ports (ended by its pid)."""

    def __init__(self, tmp_path, dialect: str = "px4", faults: str = "") -> None:
        import subprocess
        import sys

        self.api_port, self.companion_port = free_udp_port(), free_udp_port()
        self.frames_port = free_tcp_port()
        self.config = tmp_path / "both.toml"
        self.config.write_text(f"""
include = ["{CONFIG_DIR / 'sim_default.toml'}", "{CONFIG_DIR / 'companion_default.toml'}"]
[links]
tcp_port = 0
[links.api]
bind_port = {self.api_port}
remote_port = {self.companion_port}
[links.gcs]
bind_port = {free_udp_port()}
remote_port = {free_udp_port()}
enabled = false
[frames]
port = {self.frames_port}
mjpeg_port = 0
[log]
dir = "{tmp_path / 'sim'}"
[faults]
{faults}
[service]
link_url = "udpin:127.0.0.1:{self.companion_port}"
camera_source = "sim://127.0.0.1:{self.frames_port}"
clock = "lockstep"
log_dir = "{tmp_path}"
failsafe_hover_s = 0.5
""")
        # Output to a file, never a pipe nobody reads (a full pipe would block the stand-in).
        self.output = tmp_path / "sim-output.txt"
        with open(self.output, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "companion.cli", "sim", "--config", str(self.config),
                 "--lockstep", "--lockstep-peers", "1", "--dialect", dialect,
                 "--duration", "300"],
                stdout=out, stderr=subprocess.STDOUT)

    def tail(self) -> str:
        return self.output.read_text(errors="replace")[-2000:]

    async def start_companion(self) -> CompanionService:
        """A companion started against this stand-in (its frame server may still be binding)."""
        cfg = load_companion_config(self.config)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"the stand-in exited ({self.proc.returncode}):\n{self.tail()}")
            service = CompanionService(cfg, control_socket=False)
            try:
                await service.start()
                return service
            except Exception:
                await asyncio.sleep(0.2)
        pytest.fail(f"could not start the companion against the stand-in:\n{self.tail()}")

    def close(self) -> None:
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


async def wait_sim_time(service: CompanionService, t_s: float, wall_s: float = 60.0) -> None:
    await wait_for(lambda: service.clock.now() >= t_s, wall_s, f"autopilot time {t_s} s")


@pytest.mark.slow
@pytest.mark.timeout(180)
async def test_against_the_stand_in_engage_disengage_and_targets_lost(tmp_path):
    sim = StandIn(tmp_path, faults='occlude_blobs = ["red"]\nocclude_start_s = 45.0\n'
                                   'occlude_end_s = 60.0')
    try:
        service = await sim.start_companion()
        try:
            link = service.link
            await wait_for(lambda: service.machine.state == sm.State.READY, 20.0, "ready")
            await wait_for(lambda: service.setup.done, 20.0, "setup")
            assert (await link.arm()).ok
            assert (await link.takeoff(3.0)).ok
            await wait_sim_time(service, service.clock.now() + 15.0)
            assert (await link.set_mode("offboard")).ok  # our neutral stream made it possible
            await wait_for(lambda: service.control.targets_visible, 10.0, "targets in view")
            reply = await service.request(sm.Request.ENGAGE)
            assert reply.accepted, reply.message
            delta0 = service.control.telemetry.delta_norm
            await wait_sim_time(service, service.clock.now() + 8.0)
            assert service.machine.state == sm.State.ENGAGED
            assert service.control.telemetry.delta_norm < 0.3 * delta0  # converging
            # The pilot takes over (HOLD): disengaged at once, at the HEARTBEAT's receipt
            # (this subscriber runs after the service's own), before any further step.
            seen: dict = {}
            hold = modes.resolve("px4", "hold").custom_mode

            def on_hb(msg):
                if msg.custom_mode == hold and "step" not in seen:
                    seen["step"] = service.steps
                    seen["state"] = service.machine.state
            unsub = link.subscribe("HEARTBEAT", on_hb)
            assert (await link.set_mode("hold")).ok
            await wait_for(lambda: service.machine.state == sm.State.READY, 10.0, "ready")
            unsub()
            i = next(i for i, tr in enumerate(service.transitions)
                     if tr.to_state == sm.State.READY and "left the control mode" in tr.reason)
            assert service.transition_steps[i] == seen["step"]
            assert seen["state"] == sm.State.READY
            # Back in OFFBOARD (the pilot again), engaged again; then the red disc is hidden.
            assert (await link.set_mode("offboard")).ok
            assert (await service.request(sm.Request.ENGAGE)).accepted
            await wait_for(lambda: service.machine.state == sm.State.FAILSAFE, 60.0, "failsafe")
            assert "targets lost" in service.machine.reason
            await wait_for(lambda: service.machine.state == sm.State.READY, 20.0, "hold taken")
            assert service.mode_requests and service.mode_requests[0] == "hold"
            assert link.heartbeat.mode.name == "hold"
            # The disc is back after 60 s: engage again, then the attitude streams stop.
            await wait_sim_time(service, 61.0)
            await wait_for(lambda: service.control.targets_visible, 10.0, "targets back")
            assert (await link.set_mode("offboard")).ok
            assert (await service.request(sm.Request.ENGAGE)).accepted
            for name in ("ATTITUDE_QUATERNION", "ATTITUDE"):
                await link.set_message_interval(name, 0)
            await wait_for(lambda: service.machine.state == sm.State.FAILSAFE, 30.0, "failsafe")
            assert "attitude stream stale" in service.machine.reason
            await wait_for(lambda: service.machine.state == sm.State.READY, 20.0, "hold taken")
            assert service.watchdog.steps > 100
            # The stand-in dies: its ticks stop, time runs on in wall time, heartbeat lost.
            sim.close()
            await wait_for(lambda: service.machine.state == sm.State.WAITING_FOR_AUTOPILOT,
                           15.0, "heartbeat lost")
        finally:
            await service.shutdown()
    finally:
        sim.close()


async def test_debug_view_serves_annotated_frames_while_watched(tmp_path):
    import urllib.request

    async with Harness(tmp_path, debug_view_port=free_tcp_port()) as h:
        url = h.service.debug_view.url

        def fetch() -> bytes:
            with urllib.request.urlopen(url, timeout=5) as resp:
                return resp.read(30000)
        data = await asyncio.get_running_loop().run_in_executor(None, fetch)
        assert b"\xff\xd8" in data  # a JPEG in the multipart stream


@pytest.mark.slow
@pytest.mark.timeout(120)
# It used to hang about one run in three on a loaded host: asyncio.wait_for (3.11) dropped
# the shutdown's cancel when a tick arrived at that moment, so the setpoint loop ran on
# (companion.link.timeouts; replayed deterministically in test_cancellation.py).
async def test_against_the_ardupilot_stand_in(tmp_path):
    sim = StandIn(tmp_path, dialect="ardupilot")
    try:
        service = await sim.start_companion()
        try:
            link = service.link
            await wait_for(lambda: service.setup.done, 20.0, "setup")
            assert (await link.set_mode("guided")).ok
            assert (await link.arm()).ok
            assert (await link.takeoff(3.0)).ok
            await wait_sim_time(service, service.clock.now() + 12.0)
            assert service.setpoints_sent == 0  # a setpoint in GUIDED would end position hold
            assert (await link.set_mode("guided_nogps")).ok
            await wait_for(lambda: service.control.targets_visible, 10.0, "targets in view")
            reply = await service.request(sm.Request.ENGAGE)
            if "GUID_OPTIONS" in reply.message or "ATC_ANGLE_BOOST" in reply.message:
                assert not reply.accepted
                await link.param_set("GUID_OPTIONS", 8)
                await link.param_set("ATC_ANGLE_BOOST", 0)
                reply = await service.request(sm.Request.ENGAGE)
            assert reply.accepted, reply.message
            delta0 = service.control.telemetry.delta_norm
            await wait_sim_time(service, service.clock.now() + 10.0)
            assert service.machine.state == sm.State.ENGAGED
            assert service.control.telemetry.delta_norm < 0.3 * delta0
        finally:
            await service.shutdown()
    finally:
        sim.close()


async def test_frame_to_setpoint_latency_is_reported(tmp_path):
    """A benchmark, not a pass/fail on time: prints the service's frame -> setpoint figures."""
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        await wait_for(lambda: len(h.service.frame_to_setpoint_ms) >= 20, 5.0, "frames")
        lat = np.array(h.service.frame_to_setpoint_ms)
        print(f"frame->setpoint 640x480 (fake camera): median {np.median(lat):.2f} ms, "
              f"p99 {np.percentile(lat, 99):.2f} ms over {len(lat)} frames")
        assert h.service.status()["frame_to_setpoint_ms_median"] is not None


async def test_heartbeat_lost_stops_commanding(tmp_path):
    async with Harness(tmp_path, heartbeat_timeout_s=0.5) as h:
        assert (await h.engage()).accepted
        await h.ap.fall_silent()
        await wait_for(lambda: h.service.machine.state == sm.State.WAITING_FOR_AUTOPILOT, 3.0,
                       "heartbeat lost")
        assert "heartbeat lost" in h.service.machine.reason
        sent = h.service.setpoints_sent
        await asyncio.sleep(0.2)
        assert h.service.setpoints_sent == sent  # nothing is streamed blind


def test_calibration_file_is_applied_and_checked(tmp_path, capsys):
    from companion.service import command

    calib = tmp_path / "cam.toml"
    calib.write_text("[camera]\nmodel = 'pinhole'\nwidth_px = 640\nheight_px = 480\n"
                     "fx_px = 300.0\nfy_px = 300.0\ncx_px = 320.0\ncy_px = 240.0\n"
                     "distortion = [0.0, 0.0, 0.0, 0.0, 0.0]\n")
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('include = ["%s"]\n[camera]\ncalibration_file = "cam.toml"\n'
                        % (CONFIG_DIR / "companion_default.toml"))
    cfg = load_companion_config(cfg_file)
    assert cfg.camera.fx_px == pytest.approx(300.0) and cfg.camera.model == "pinhole"
    cfg_file.write_text('include = ["%s"]\n[camera]\ncalibration_file = "missing.yaml"\n'
                        % (CONFIG_DIR / "companion_default.toml"))
    assert command.run(run_args(config=str(cfg_file))) == command.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "missing.yaml" in err and "Traceback" not in err


async def test_engage_on_mode_fires_once(tmp_path):
    async with Harness(tmp_path, engage_on_mode=True) as h:
        h.ap.armed = True
        h.ap.set_mode_by_pilot("offboard")
        await wait_for(lambda: h.service.machine.state == sm.State.ENGAGED, 3.0, "auto engage")
        h.ap.set_mode_by_pilot("hold")
        await wait_for(lambda: h.service.machine.state == sm.State.READY, 3.0, "disengaged")
        h.ap.set_mode_by_pilot("offboard")
        await asyncio.sleep(0.4)
        assert h.service.machine.state == sm.State.READY  # never re-engages by itself


def test_ibvs_run_is_registered():
    from companion.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["run", "--help"])
    assert exc.value.code == 0


async def test_hover_thrust_from_the_autopilot_parameter(tmp_path):
    async with Harness(tmp_path, params={"MPC_THR_HOVER": 0.42},
                       hover_thrust_source="autopilot") as h:
        assert h.service.control.hover_thrust == pytest.approx(0.42)
        n = len(h.ap.setpoints)
        await wait_for(lambda: len(h.ap.setpoints) > n + 5, 3.0, "setpoints")
        assert h.ap.setpoints[-1][3] == pytest.approx(0.42, abs=0.01)  # neutral in the air


async def test_bad_frames_are_logged_rejections_not_spam(tmp_path):
    async with Harness(tmp_path) as h:
        h.camera.image = np.zeros((10, 10, 3), np.uint8)  # wrong size for the configured camera
        await asyncio.sleep(0.5)
        assert h.service.events_suppressed > 3
        assert not h.service.control.targets_visible or h.service.machine.state == sm.State.READY
        assert finite_setpoints(h.ap.setpoints)


async def test_failsafe_non_finite_numbers(tmp_path, monkeypatch):
    from companion.core import law

    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        real = law.compute_law

        def poisoned(*args, **kwargs):
            terms = real(*args, **kwargs)
            return law.LawTerms(U=terms.U * np.nan, eps=terms.eps, delta=terms.delta, W=terms.W)
        monkeypatch.setattr(law, "compute_law", poisoned)
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 2.0, "failsafe")
        assert "non-finite" in h.service.machine.reason
        assert finite_setpoints(h.ap.setpoints)  # the NaN never reached the wire


async def _scripted_lockstep_run(tmp_path) -> list[str]:
    """Arm, take off, OFFBOARD, engage at fixed simulated times; the truth rows up to 20 s."""
    sim = StandIn(tmp_path)
    try:
        service = await sim.start_companion()
        done: set[str] = set()
        tasks: list[asyncio.Task] = []

        def script(t: float) -> None:
            link = service.link
            # One message per action (link.takeoff sets a parameter first: two round trips).
            nan = float("nan")
            plan = [(1.0, "arm", link.arm),
                    (1.5, "takeoff", lambda: link.command_long(22, [nan] * 7)),
                    (12.0, "offboard", lambda: link.set_mode("offboard")),
                    (13.0, "engage", lambda: service.request(sm.Request.ENGAGE))]
            for at, name, action in plan:
                if t >= at and name not in done:
                    done.add(name)
                    tasks.append(asyncio.ensure_future(action()))
            if t >= 20.0:
                service.stop()
        service.tick_hooks.append(script)
        try:
            await wait_for(lambda: service.stopping, 60.0, "the scripted run")
            results = [task.result() for task in tasks]
            assert results[-1].accepted, results[-1].message
        finally:
            await service.shutdown()
    finally:
        sim.close()
    (truth,) = (tmp_path / "sim").glob("*/truth.csv")
    return [row for row in truth.read_text().splitlines()[1:] if float(row.split(",")[0]) <= 20.0]


@pytest.mark.slow
@pytest.mark.timeout(180)
async def test_lockstep_runs_are_repeatable(tmp_path):
    """Same seed, same script in simulated time: the same flight, row for row."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = await _scripted_lockstep_run(tmp_path / "a")
    second = await _scripted_lockstep_run(tmp_path / "b")
    assert len(first) > 1900  # 20 s at 100 Hz
    engaged = [r for r in first if float(r.split(",")[0]) > 14.0]
    assert engaged and all(",offboard," in r for r in engaged)
    diff = next((i for i, (a, b) in enumerate(zip(first, second, strict=False)) if a != b), None)
    assert diff is None, f"runs differ from row {diff}:\n{first[diff]}\n{second[diff]}"
    assert len(first) == len(second)


def test_our_accepted_mode_switch_counts_before_the_heartbeat_shows_it(tmp_path):
    """flying_our_setpoints: from the HEARTBEAT, or from the autopilot's ACCEPTED answer to
    our own DO_SET_MODE when that is newer than the last HEARTBEAT (up to a second sooner)."""
    from companion.link.port import ModeAccepted

    port = FakePort("px4")
    service = CompanionService(make_config(tmp_path, free_udp_port()), link=port,
                               open_camera=False, control_socket=False)
    inputs = service.inputs
    port.push_heartbeat("hold", received_s=5.0)
    assert not inputs.flying_our_setpoints()
    port.mode_accepted = ModeAccepted("offboard", 5.5)  # accepted after the last HEARTBEAT
    assert inputs.flying_our_setpoints()
    port.push_heartbeat("hold", received_s=6.0)  # a newer HEARTBEAT still shows HOLD
    assert not inputs.flying_our_setpoints()
    port.push_heartbeat("offboard", received_s=6.5)
    assert inputs.flying_our_setpoints()


def test_the_link_and_the_fake_both_implement_the_port():
    from companion.link.mavlink_link import MavlinkLink
    from companion.link.port import AutopilotPort

    assert isinstance(MavlinkLink("udpout:127.0.0.1:9"), AutopilotPort)
    assert isinstance(FakePort(), AutopilotPort)


async def test_a_step_through_the_port_sends_one_batch_with_the_setpoint_last(tmp_path):
    """The service on the in-process port: samples in, one step, what went out."""
    from companion.link.port import AttitudeSample, ImuSample, PositionStamp

    port = FakePort("px4")
    port.landed = 2  # in air
    service = CompanionService(make_config(tmp_path, free_udp_port()), link=port,
                               open_camera=False, control_socket=False)
    service.inputs.subscribe(port)
    await port.open()
    port.push_heartbeat("hold", armed=True)
    for k in range(5):
        port.push("attitude", AttitudeSample(1.0 + 0.01 * k, (1.0, 0.0, 0.0, 0.0),
                                             (0.0, 0.0, 0.0)))
    port.push("imu", ImuSample(1.04, (0.0, 0.0, -9.80665), True))
    port.push("position", PositionStamp(1.04))
    assert service.inputs.attitude_t == pytest.approx(1.04)
    service.step(1.05)
    assert port.batches == 1
    assert port.sent[-1][0] == "SET_ATTITUDE_TARGET"  # the setpoint goes last
    _, (_, q, thrust) = port.sent[-1]
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-6)
    assert thrust == pytest.approx(service.control.hover_thrust, abs=0.01)
    assert service.machine.state == sm.State.READY
