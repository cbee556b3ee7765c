"""`ibvs sim --follow URL`: the stand-in's camera riding on another MAVLink vehicle.

No physics and no autopilot run here. The follower connects to any MAVLink vehicle (a real
PX4 or ArduPilot SITL, or another stand-in) with pymavlink, asks for its LOCAL_POSITION_NED
and ATTITUDE_QUATERNION (or ATTITUDE) streams, and renders the same camera (configured
intrinsics, mount, floor discs, noise) from the vehicle's pose, served by the same
FrameServer and MJPEG view as the stand-in's own camera. The companion can then fly the
vehicle with the camera it knows.

Time: position and attitude messages carry their own `time_boot_ms` stamps, never the same
ones. Both streams are kept on the vehicle's boot clock and the pose is *interpolated* to
each exposure time (linear in position, slerp in attitude): exposures sit on a fixed grid
(k / rate_hz on the vehicle clock), and frame k is rendered once both streams have a sample
at or after its exposure time, so no pose is ever extrapolated (the price: a frame leaves
about one position-message period after its exposure, like a camera's readout latency).
Frames carry that exposure time, on the followed vehicle's clock, as the protocol requires.

With `true_state` the pose is the simulator's own, not the autopilot's estimate: ArduPilot
SITL's SIM_STATE or PX4 SIH's HIL_STATE_QUATERNION, in the pattern frame of
sim/sitl/true_state.py (the vehicle's rest point at `[scenario] spawn_ned_m`), and every
sample is also written to a truth.csv in the stand-in's columns (sim/sitl/truth_csv.py), so
the camera and the flight's scores see the same pose.

`PoseInterpolator` (sim/pose_interpolation.py) is the pure part, tested alone; `Follower`
here is the shell (sockets, wall clock, stream requests, rendering, serving).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sim.pose_interpolation import (
    FollowError,
    Pose,
    PoseInterpolator,
    exposure_grid_start,
    quat_from_euler,
)
from sim.sitl.true_state import TruePoseTracker, from_hil_state_quaternion, from_sim_state
from sim.sitl.truth_csv import TruthCsv

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported

# Message ids (common.xml)
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
SIM_STATE = 108  # ArduPilot SITL's physics
HIL_STATE_QUATERNION = 115  # PX4 SIH's ground truth
EXTENDED_SYS_STATE = 245
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_TYPE_GCS = 6
MAV_TYPE_CAMERA = 30
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_COMP_ID_CAMERA = 100


# ------------------------------------------------------------------------------- the shell


class VehicleConnection(Protocol):
    """What the follower uses of a pymavlink connection (`mavutil.mavlink_connection`)."""

    mav: Any  # the MAVLink encoder: heartbeat_send, command_long_send, ...

    def recv_match(self, *, blocking: bool = ..., timeout: float | None = ...) -> Any: ...

    def close(self) -> None: ...


@dataclass
class FollowSummary:
    frames: int
    wall_time_s: float
    counters: dict


class Follower:
    """Follow a MAVLink vehicle at `url` (pymavlink connection string) and serve its camera.

    cfg: a SimConfig (only [camera], [targets] and [frames] are used). serve=False renders
    without opening the frame server and live view (tests, benchmarks).
    position_rate_hz / attitude_rate_hz: what the follower asks the vehicle for.
    stale_s: wall seconds without a stream before the follower says so (and re-requests).
    true_state: render from the simulator's true state (module docstring); truth_csv: where
    to write it (None: not written).
    """

    def __init__(self, url: str, cfg, *, seed: int = 0, serve: bool = True,
                 position_rate_hz: float = 50.0, attitude_rate_hz: float = 100.0,
                 max_gap_s: float = 0.25, stale_s: float = 1.0, true_state: bool = False,
                 truth_csv: Path | None = None, log: Callable[[str], None] = print) -> None:
        from pymavlink import mavutil

        from sim.camera.renderer import CameraRenderer

        self.url = url
        self.cfg = cfg
        self.log = log
        self.position_rate_hz = float(position_rate_hz)
        self.attitude_rate_hz = float(attitude_rate_hz)
        self.stale_s = float(stale_s)
        self.interp = PoseInterpolator(max_gap_s=max_gap_s)
        spawn = cfg.scenario.spawn_ned_m
        self.tracker = TruePoseTracker((spawn[0], spawn[1])) if true_state else None
        self.truth_csv = TruthCsv(truth_csv) if truth_csv is not None else None
        self._newest_boot_s: float | None = None  # the link's newest time_boot_ms
        seeds = np.random.SeedSequence(int(seed)).spawn(3)
        self.renderer = CameraRenderer(cfg.camera, cfg.targets, np.random.default_rng(seeds[2]),
                                       cfg.frames.noise_std)
        self.period_us = int(round(1e6 / cfg.camera.rate_hz))
        self.next_exposure_us: int | None = None
        self.seq = 0
        self.frames = 0
        self.last_frame: tuple[int, int, np.ndarray] | None = None
        self.counters: dict[str, int] = {}
        self.target: tuple[int, int] | None = None  # (sysid, compid) of the vehicle
        self._uses_quaternion = False
        self._last_rx_wall = {LOCAL_POSITION_NED: None, ATTITUDE: None}
        self._stale_said: set[int] = set()
        self._gap_said = False  # one line per run of frames that could not be made
        self._link_down = False
        self._second_request = False
        self._ardupilot = False
        self._next_request_wall = 0.0
        self._next_heartbeat_wall = 0.0
        self._stop = False
        self.frame_server = None
        self.mjpeg = None
        self.conn: VehicleConnection | None = None  # None once closed
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=255,
                                                   source_component=MAV_COMP_ID_CAMERA,
                                                   autoreconnect=True)
        except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds
            raise FollowError(f"--follow {url!r}: cannot open the connection: {exc} "
                              "(expected a pymavlink connection string such as "
                              "udpin:0.0.0.0:14550, udpout:127.0.0.1:14550 or "
                              "tcp:127.0.0.1:5760)") from None
        try:
            if serve and cfg.frames.port:
                from sim.camera.frame_server import FrameServer

                self.frame_server = FrameServer(
                    "127.0.0.1", cfg.frames.port, encoding=cfg.frames.encoding,
                    jpeg_quality=cfg.frames.jpeg_quality).start()
            if serve and cfg.frames.mjpeg_port:
                from companion.io.mjpeg import MjpegServer

                self.mjpeg = MjpegServer("127.0.0.1", cfg.frames.mjpeg_port,
                                         title="stand-in camera (following)").start()
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        if self.frame_server is not None:
            self.frame_server.close()
            self.frame_server = None
        if self.mjpeg is not None:
            self.mjpeg.close()
            self.mjpeg = None
        if self.truth_csv is not None:
            self.truth_csv.close()
            self.truth_csv = None
        if self.conn is not None:
            with contextlib.suppress(Exception):  # pymavlink's tcp close after a lost link
                self.conn.close()
            self.conn = None

    def stop(self) -> None:
        self._stop = True

    def connect_help(self) -> list[str]:
        lines = [f"stand-in camera following {self.url} (no physics, no autopilot): "
                 f"{self.renderer.width}x{self.renderer.height} at "
                 f"{self.cfg.camera.rate_hz:g} Hz, exposure times on the vehicle's clock"]
        if self.frame_server is not None:
            lines.append(f"  camera frames: {self.frame_server.url}")
        if self.mjpeg is not None:
            lines.append(f"  live view: http://127.0.0.1:{self.cfg.frames.mjpeg_port}/")
        lines.append("  waiting for the vehicle's HEARTBEAT...")
        return lines

    def _link(self) -> VehicleConnection:
        if self.conn is None:
            raise FollowError(f"the connection to {self.url} is closed")
        return self.conn

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # ------------------------------------------------------------------ the loop

    def run(self, duration_s: float | None = None) -> FollowSummary:
        """Follow until `duration_s` wall seconds have passed (None: until stop()/Ctrl-C)."""
        wall0 = time.monotonic()
        self._stop = False
        conn = self._link()
        while not self._stop:
            now = time.monotonic()
            if duration_s is not None and now - wall0 >= duration_s:
                break
            try:
                msg = conn.recv_match(blocking=True, timeout=0.02)
                now = time.monotonic()
                while msg is not None:
                    self._on_message(msg, now)
                    msg = conn.recv_match(blocking=False)
                self._housekeeping(now)
            except OSError as exc:  # a TCP vehicle went away: pymavlink reconnects on recv
                self._count("connection_errors")
                if not self._link_down:
                    self.log(f"connection to {self.url} lost ({exc}); retrying")
                    self._link_down = True
                time.sleep(0.5)
                continue
            self.render_due()
        return FollowSummary(self.frames, time.monotonic() - wall0, dict(self.counters))

    def _on_message(self, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count("bad_data")
            return
        if self._link_down:
            self._link_down = False
            self.log(f"connection to {self.url} is back")
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            if self.target is None and msg.type != MAV_TYPE_GCS and \
                    msg.autopilot != MAV_AUTOPILOT_INVALID:
                self.target = src
                self._ardupilot = msg.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA
                self.log(f"following system {src[0]} component {src[1]}")
                self._request_streams()  # once now, once more shortly (a command may be lost)
                self._next_request_wall = now + 2.0
                self._second_request = True
            if src == self.target and self.truth_csv is not None:
                self._truth_status(msg)
            return
        if self.target is None or src != self.target:
            return
        if self.tracker is not None:
            self._on_true_state_message(msg, mtype, now)
        elif mtype == "LOCAL_POSITION_NED":
            self._sample(LOCAL_POSITION_NED, msg.time_boot_ms / 1000.0,
                         (msg.x, msg.y, msg.z), now)
        elif mtype == "ATTITUDE_QUATERNION":
            self._uses_quaternion = True  # never mix the two attitude sources
            self._sample(ATTITUDE, msg.time_boot_ms / 1000.0,
                         (msg.q1, msg.q2, msg.q3, msg.q4), now)
        elif mtype == "ATTITUDE" and not self._uses_quaternion:
            self._sample(ATTITUDE, msg.time_boot_ms / 1000.0,
                         quat_from_euler(msg.roll, msg.pitch, msg.yaw), now)

    def _truth_status(self, heartbeat) -> None:
        from companion.link import modes

        info = modes.from_heartbeat(heartbeat.autopilot, heartbeat.custom_mode)
        name = info.name if info is not None else f"custom{heartbeat.custom_mode}"
        self.truth_csv.status(name, bool(heartbeat.base_mode & 128), heartbeat.system_status)

    def _on_true_state_message(self, msg, mtype: str, now: float) -> None:
        if mtype == "ATTITUDE":  # asked at SIM_STATE's rate: its time stamps
            self._newest_boot_s = msg.time_boot_ms / 1000.0
        sample = None
        if mtype == "SIM_STATE" and self._newest_boot_s is not None:
            sample = from_sim_state(msg, self._newest_boot_s)
        elif mtype == "HIL_STATE_QUATERNION":
            sample = from_hil_state_quaternion(msg)
        elif mtype == "EXTENDED_SYS_STATE" and self.truth_csv is not None:
            self.truth_csv.landed_state = msg.landed_state
        if sample is None:
            return
        state = self.tracker.update(sample)
        if state is None:
            return
        self._sample(LOCAL_POSITION_NED, state.t_s, state.position_ned, now)
        self._sample(ATTITUDE, state.t_s, state.quat_wxyz, now)
        if self.truth_csv is not None:
            self.truth_csv.write(state)

    def _sample(self, stream: int, t_s: float, value, now: float) -> None:
        s = self.interp.position if stream == LOCAL_POSITION_NED else self.interp.attitude
        if s.last_t is not None and t_s < s.last_t - 1.0:
            # the clock went back by more than any reordering: the vehicle rebooted
            self.log(f"{s.name} time went back from {s.last_t:.3f} s to {t_s:.3f} s: "
                     "vehicle rebooted? starting again")
            self.interp.reset()
            if self.tracker is not None:
                self.tracker.reset()
            self.next_exposure_us = None
            self._count("clock_resets")
        if stream == LOCAL_POSITION_NED:
            ok = self.interp.add_position(t_s, value)
        else:
            ok = self.interp.add_attitude(t_s, value)
        if not ok:
            self._count("samples_out_of_order")
            return
        self._last_rx_wall[stream] = now
        if stream in self._stale_said:
            self._stale_said.discard(stream)
            self.log(f"{s.name} is back")

    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat_wall:
            self._next_heartbeat_wall = now + 1.0
            self._link().mav.heartbeat_send(MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if self.target is None:
            return
        missing = []
        for stream, name in ((LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
                             (ATTITUDE, "ATTITUDE")):
            last = self._last_rx_wall[stream]
            if last is None or now - last > self.stale_s:
                missing.append(stream)
                if last is not None and stream not in self._stale_said:
                    self._stale_said.add(stream)
                    self.log(f"no {name} from the vehicle for {now - last:.1f} s: no frames "
                             "until it returns")
        if (missing or self._second_request) and now >= self._next_request_wall:
            self._second_request = False
            self._request_streams()
            self._next_request_wall = now + 2.0

    def _request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for the two streams (ArduPilot: also its stream groups)."""
        sysid, compid = self.target
        mav = self._link().mav
        self._count("stream_requests")
        if self.tracker is not None:
            # the truth, ATTITUDE at its rate for SIM_STATE's time stamps, the landed state
            truth = SIM_STATE if self._ardupilot else HIL_STATE_QUATERNION
            for msgid, hz in ((truth, self.position_rate_hz), (ATTITUDE, self.position_rate_hz),
                              (EXTENDED_SYS_STATE, 5.0)):
                mav.command_long_send(sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      msgid, 1e6 / hz, 0, 0, 0, 0, 0)
            return
        for msgid, hz in ((LOCAL_POSITION_NED, self.position_rate_hz),
                          (ATTITUDE_QUATERNION, self.attitude_rate_hz),
                          (ATTITUDE, self.attitude_rate_hz)):
            mav.command_long_send(sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  msgid, 1e6 / hz, 0, 0, 0, 0, 0)
        if self._ardupilot:
            for stream_id, hz in ((6, self.position_rate_hz), (10, self.attitude_rate_hz)):
                mav.request_data_stream_send(sysid, compid, stream_id, int(hz), 1)

    def render_due(self) -> None:
        """Render every exposure on the grid whose pose both streams now cover (run() calls
        this after each batch of messages)."""
        ready = self.interp.ready_until()
        if ready is None:
            return
        if self.next_exposure_us is None:
            self.next_exposure_us = exposure_grid_start(self.interp.earliest(), self.period_us)
        ready_us = int(math.floor(ready * 1e6 + 1e-3))
        if ready_us - self.next_exposure_us > 1_000_000:
            # more than a second behind (a long gap, or a slow host): jump to the newest
            behind = ready_us - self.next_exposure_us
            skipped = behind // self.period_us
            self.next_exposure_us += skipped * self.period_us
            self._count("frames_skipped_behind", int(skipped))
        while self.next_exposure_us <= ready_us:
            t_us = self.next_exposure_us
            self.next_exposure_us += self.period_us
            try:
                pose = self.interp.pose_at(t_us / 1e6)
            except FollowError as exc:
                self._count(f"frames_skipped_{type(exc).__name__}")
                if not self._gap_said:
                    self.log(f"no frame at {t_us / 1e6:.3f} s: {exc}")
                    self._gap_said = True
                continue
            self._gap_said = False
            self._publish(t_us, pose)

    def _publish(self, exposure_us: int, pose: Pose) -> None:
        image = self.renderer.render(pose.position_ned, pose.quat_wxyz)
        seq = self.seq
        self.seq += 1
        self.frames += 1
        if self.frame_server is not None:
            self.frame_server.publish(image, exposure_us, seq)
        if self.mjpeg is not None:
            self.mjpeg.publish(image)
        self.last_frame = (seq, exposure_us, image)


def run_follow(url: str, cfg, *, seed: int = 0, duration_s: float | None = None,
               true_state: bool = False, truth_csv: Path | None = None) -> int:
    """`ibvs sim --follow URL`: follow until Ctrl-C (or `duration_s` wall seconds)."""
    import sys

    try:
        follower = Follower(url, cfg, seed=seed, true_state=true_state, truth_csv=truth_csv,
                            log=lambda s: print(s, flush=True))
    except FollowError as exc:
        print(f"ibvs sim: {exc}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as exc:  # a port in use
        print(f"ibvs sim: {exc}", file=sys.stderr)
        return 1
    for line in follower.connect_help():
        print(line, flush=True)
    try:
        summary = follower.run(duration_s)
    except KeyboardInterrupt:
        summary = FollowSummary(follower.frames, 0.0, dict(follower.counters))
    finally:
        follower.close()
    print(f"stopped: {summary.frames} frames rendered", flush=True)
    if follower.target is None:
        print(f"ibvs sim: no MAVLink vehicle heard on {url}", file=sys.stderr)
        return 1
    return 0
