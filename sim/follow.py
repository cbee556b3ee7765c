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

`PoseInterpolator` is the pure part (tested alone); `Follower` is the shell (sockets, wall
clock, stream requests, rendering, serving).
"""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported

# Message ids (common.xml)
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_TYPE_GCS = 6
MAV_TYPE_CAMERA = 30
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_COMP_ID_CAMERA = 100


class FollowError(ValueError):
    """No pose for that time; the message says which stream and why."""


class NoPoseYet(FollowError):
    """A stream has no sample yet."""


class ExtrapolationRefused(FollowError):
    """The time lies outside a stream's samples by more than the allowed bound."""


class StaleStream(FollowError):
    """The samples around the time are too far apart (the stream stalled or dropped out)."""


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions [w, x, y, z] (u = 0 -> q0, 1 -> q1).

    Takes the short way round (q and -q are the same attitude); u outside [0, 1]
    extrapolates along the same great circle. Returns a unit quaternion with w >= 0.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    dot = min(1.0, dot)
    theta = math.acos(dot)
    if theta < 1e-9:
        q = q0 + u * (q1 - q0)
    else:
        s = math.sin(theta)
        q = (math.sin((1.0 - u) * theta) / s) * q0 + (math.sin(u * theta) / s) * q1
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """[w, x, y, z] body -> NED of MAVLink ATTITUDE angles (Z-Y-X intrinsic)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    return -q if q[0] < 0 else q


@dataclass
class _Stream:
    """One time-stamped stream: sample times (s, increasing) and values."""

    name: str
    times: list[float] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    @property
    def last_t(self) -> float | None:
        return self.times[-1] if self.times else None

    def add(self, t_s: float, value: np.ndarray, history_s: float) -> bool:
        if self.times and t_s <= self.times[-1]:
            return False  # duplicate or out of order (UDP reorders): keep the newer one
        self.times.append(t_s)
        self.values.append(value)
        if t_s - self.times[0] > 2 * history_s:  # prune in batches, not per sample
            keep = bisect.bisect_left(self.times, t_s - history_s)
            del self.times[:keep]
            del self.values[:keep]
        return True

    def bracket(self, t_s: float, max_gap_s: float, max_extrapolation_s: float
                ) -> tuple[int, int, float]:
        """Indices (i, j) and weight u with value(t) = lerp(values[i], values[j], u)."""
        n = len(self.times)
        if n == 0:
            raise NoPoseYet(f"no {self.name} received yet")
        first, last = self.times[0], self.times[-1]
        if t_s < first - 1e-9 or t_s > last + max_extrapolation_s + 1e-9:
            raise ExtrapolationRefused(
                f"{self.name} samples cover {first:.3f}..{last:.3f} s; {t_s:.3f} s is outside "
                f"by more than {max_extrapolation_s * 1000:.0f} ms")
        k = bisect.bisect_left(self.times, t_s)
        if k < n and abs(self.times[k] - t_s) <= 1e-9:
            return k, k, 0.0  # exactly at a sample
        if n == 1:
            if abs(t_s - first) <= max_extrapolation_s + 1e-9:
                return 0, 0, 0.0
            raise ExtrapolationRefused(f"one {self.name} sample only, at {first:.3f} s")
        i, j = (k - 1, k) if k < n else (n - 2, n - 1)
        i = max(i, 0)
        gap = self.times[j] - self.times[i]
        if gap > max_gap_s:
            raise StaleStream(
                f"{self.name} has a gap of {gap * 1000:.0f} ms around {t_s:.3f} s "
                f"(more than {max_gap_s * 1000:.0f} ms: the stream stalled)")
        return i, j, (t_s - self.times[i]) / gap


@dataclass(frozen=True)
class Pose:
    t_s: float
    position_ned: np.ndarray
    quat_wxyz: np.ndarray


class PoseInterpolator:
    """Position and attitude samples on one clock (the vehicle's boot time, s) -> poses.

    max_gap_s: two neighbouring samples further apart than this are not interpolated
        between (StaleStream): a stream that stalled gives no pose rather than a guess.
    max_extrapolation_s: how far past a stream's newest sample a pose may still be given
        (extrapolated from the last two samples); 0 = interpolation only.
    history_s: how much of each stream is kept.
    """

    def __init__(self, max_gap_s: float = 0.25, max_extrapolation_s: float = 0.0,
                 history_s: float = 3.0) -> None:
        if not (max_gap_s > 0 and max_extrapolation_s >= 0 and history_s > 0):
            raise ValueError("max_gap_s and history_s must be > 0, max_extrapolation_s >= 0")
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.history_s = float(history_s)
        self.position = _Stream("LOCAL_POSITION_NED")
        self.attitude = _Stream("ATTITUDE")

    def reset(self) -> None:
        """Forget every sample (the vehicle rebooted: its clock started again)."""
        self.position = _Stream(self.position.name)
        self.attitude = _Stream(self.attitude.name)

    def add_position(self, t_s: float, position_ned) -> bool:
        """A LOCAL_POSITION_NED sample (x, y, z in m); False if older than the newest."""
        p = np.asarray(position_ned, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            return False
        return self.position.add(float(t_s), p, self.history_s)

    def add_attitude(self, t_s: float, quat_wxyz) -> bool:
        """An attitude sample [w, x, y, z] body -> NED (normalized here)."""
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not (math.isfinite(t_s) and math.isfinite(n) and n > 1e-6):
            return False
        q = q / n
        return self.attitude.add(float(t_s), -q if q[0] < 0 else q, self.history_s)

    def ready_until(self) -> float | None:
        """The latest time a pose can be given for (None: a stream is still empty)."""
        lp, la = self.position.last_t, self.attitude.last_t
        if lp is None or la is None:
            return None
        return min(lp, la) + self.max_extrapolation_s

    def earliest(self) -> float | None:
        """The earliest time both streams cover (None: a stream is still empty)."""
        if not self.position.times or not self.attitude.times:
            return None
        return max(self.position.times[0], self.attitude.times[0])

    def pose_at(self, t_s: float) -> Pose:
        """The pose at `t_s`: exact at samples, linear/slerp between them.

        Raises NoPoseYet, ExtrapolationRefused or StaleStream (all FollowError) naming the
        stream that cannot give one.
        """
        i, j, u = self.position.bracket(t_s, self.max_gap_s, self.max_extrapolation_s)
        p0, p1 = self.position.values[i], self.position.values[j]
        position = p0 if i == j else p0 + u * (p1 - p0)
        i, j, u = self.attitude.bracket(t_s, self.max_gap_s, self.max_extrapolation_s)
        q0, q1 = self.attitude.values[i], self.attitude.values[j]
        quat = q0 if i == j else slerp(q0, q1, u)
        return Pose(float(t_s), np.array(position, dtype=float), np.array(quat, dtype=float))


def exposure_grid_start(earliest_s: float, period_us: int) -> int:
    """The first exposure (us) on the grid k * period at or after `earliest_s`."""
    t_us = int(math.ceil(earliest_s * 1e6 - 1e-3))
    return -(-t_us // period_us) * period_us


# ------------------------------------------------------------------------------- the shell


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
    """

    def __init__(self, url: str, cfg, *, seed: int = 0, serve: bool = True,
                 position_rate_hz: float = 50.0, attitude_rate_hz: float = 100.0,
                 max_gap_s: float = 0.25, stale_s: float = 1.0,
                 log: Callable[[str], None] = print) -> None:
        from pymavlink import mavutil

        from sim.camera.renderer import CameraRenderer

        self.url = url
        self.cfg = cfg
        self.log = log
        self.position_rate_hz = float(position_rate_hz)
        self.attitude_rate_hz = float(attitude_rate_hz)
        self.stale_s = float(stale_s)
        self.interp = PoseInterpolator(max_gap_s=max_gap_s)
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

                self.frame_server = FrameServer("127.0.0.1", cfg.frames.port).start()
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
        conn = getattr(self, "conn", None)
        if conn is not None:
            with contextlib.suppress(Exception):  # pymavlink's tcp close after a lost link
                conn.close()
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

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # ------------------------------------------------------------------ the loop

    def run(self, duration_s: float | None = None) -> FollowSummary:
        """Follow until `duration_s` wall seconds have passed (None: until stop()/Ctrl-C)."""
        wall0 = time.monotonic()
        self._stop = False
        while not self._stop:
            now = time.monotonic()
            if duration_s is not None and now - wall0 >= duration_s:
                break
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.02)
                now = time.monotonic()
                while msg is not None:
                    self._on_message(msg, now)
                    msg = self.conn.recv_match(blocking=False)
                self._housekeeping(now)
            except OSError as exc:  # a TCP vehicle went away: pymavlink reconnects on recv
                self._count("connection_errors")
                if not self._link_down:
                    self.log(f"connection to {self.url} lost ({exc}); retrying")
                    self._link_down = True
                time.sleep(0.5)
                continue
            self._render_due()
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
            return
        if self.target is None or src != self.target:
            return
        if mtype == "LOCAL_POSITION_NED":
            self._sample(LOCAL_POSITION_NED, msg.time_boot_ms / 1000.0,
                         (msg.x, msg.y, msg.z), now)
        elif mtype == "ATTITUDE_QUATERNION":
            self._uses_quaternion = True  # never mix the two attitude sources
            self._sample(ATTITUDE, msg.time_boot_ms / 1000.0,
                         (msg.q1, msg.q2, msg.q3, msg.q4), now)
        elif mtype == "ATTITUDE" and not self._uses_quaternion:
            self._sample(ATTITUDE, msg.time_boot_ms / 1000.0,
                         quat_from_euler(msg.roll, msg.pitch, msg.yaw), now)

    def _sample(self, stream: int, t_s: float, value, now: float) -> None:
        s = self.interp.position if stream == LOCAL_POSITION_NED else self.interp.attitude
        if s.last_t is not None and t_s < s.last_t - 1.0:
            # the clock went back by more than any reordering: the vehicle rebooted
            self.log(f"{s.name} time went back from {s.last_t:.3f} s to {t_s:.3f} s: "
                     "vehicle rebooted? starting again")
            self.interp.reset()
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
            self.conn.mav.heartbeat_send(MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, 0, 0, 0)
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
        self._count("stream_requests")
        for msgid, hz in ((LOCAL_POSITION_NED, self.position_rate_hz),
                          (ATTITUDE_QUATERNION, self.attitude_rate_hz),
                          (ATTITUDE, self.attitude_rate_hz)):
            self.conn.mav.command_long_send(sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msgid, 1e6 / hz, 0, 0, 0, 0, 0)
        if self._ardupilot:
            for stream_id, hz in ((6, self.position_rate_hz), (10, self.attitude_rate_hz)):
                self.conn.mav.request_data_stream_send(sysid, compid, stream_id, int(hz), 1)

    def _render_due(self) -> None:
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


def run_follow(url: str, cfg, *, seed: int = 0, duration_s: float | None = None) -> int:
    """`ibvs sim --follow URL`: follow until Ctrl-C (or `duration_s` wall seconds)."""
    import sys

    try:
        follower = Follower(url, cfg, seed=seed, log=lambda s: print(s, flush=True))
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
