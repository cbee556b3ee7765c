"""Timing of the companion's frame-to-setpoint path (docs/SCORING.md §8); prints nothing.

`bench_frame_to_setpoint()` drives the service's own code on realistic frames from the
stand-in's renderer (`sim.camera.renderer.CameraRenderer`: lit floor, discs, sensor noise)
for 640x480 and 1280x720: the frame-protocol bytes as they arrive on the socket ->
`FrameDecoder` -> `CompanionService._servo_frame` (tracker, pixel -> body rays, features,
flow, law, actuation) -> `_send_control_now` (tick, then SET_ATTITUDE_TARGET packed by the
real `MavlinkLink` into a null writer): that is the latency (median_ms, p99_ms). The frame's
flight-log record follows the setpoint, as in the service; with_log_* include it (the CPU
cost per frame). The service is
engaged, with a time-stamped attitude stream around each exposure, on one OpenCV thread.
The flight descends from 3 m to 1.2 m over the default pattern while drifting sideways.
`bench_closed_loop_cpu()` (`python -m companion.service.bench --closed-loop`) flies the
closed-loop bench and reports each process's CPU per simulated second.
Timing only: never pass/fail.
"""

from __future__ import annotations

import math
import tempfile
import time
from typing import Any

import cv2
import numpy as np

from companion.config import CONFIG_DIR
from companion.dialect import Dialect
from companion.io.frame_protocol import FrameDecoder, pack_frame

FRAME_PERIOD_US = 40_000  # 25 Hz camera
ATTITUDE_PERIOD_US = 10_000  # 100 Hz attitude stream


class _NullWriter:
    """Where the packed MAVLink bytes go: counted, then dropped."""

    def __init__(self) -> None:
        self.bytes = 0

    def write(self, data: bytes) -> None:
        self.bytes += len(data)


class _NullConnection:
    """The part of a pymavlink connection a link sends through: `write`."""

    def __init__(self) -> None:
        self.writer = _NullWriter()

    def write(self, data: bytes) -> None:
        self.writer.write(data)

    def close(self) -> None:
        pass


def _null_link(wire: _NullConnection) -> Any:
    """A real `MavlinkLink`, identified as a PX4 autopilot, writing into a null writer."""
    from companion.link.mavlink_link import AutopilotIdentity, MavlinkLink

    link = MavlinkLink("udpout:127.0.0.1:9")  # never opened: the connection is the null one
    link.attach_connection(wire)
    link.identity = AutopilotIdentity(1, 1, Dialect.PX4, 2, 12)
    return link


def _config(width: int, height: int, log_dir: str) -> Any:
    """The default companion config with the camera scaled to width x height (same field of
    view), the control socket and the telemetry log off."""
    from companion.service.config import load_companion_config

    cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
    scale = width / cfg.camera.width_px
    camera = cfg.camera.model_copy(update={
        "width_px": width, "height_px": height,
        "fx_px": cfg.camera.fx_px * scale, "fy_px": cfg.camera.fy_px * scale,
        "cx_px": (width - 1) / 2.0, "cy_px": (height - 1) / 2.0})
    service = cfg.service.model_copy(update={"tlog": False, "log_dir": log_dir})
    return cfg.model_copy(update={"camera": camera, "service": service})


def _poses(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position NED, quaternion wxyz) along a descending, drifting, gently rocking flight."""
    out = []
    for k in range(n):
        s = k / max(n - 1, 1)
        pos = np.array([0.3 * math.sin(3 * s), 0.2 * s, -(3.0 - 1.8 * s)])
        roll, pitch, yaw = 0.03 * math.sin(7 * s), 0.02 * math.cos(5 * s), 0.2 * s
        from companion.service.control_loop import euler_to_quaternion

        out.append((pos, euler_to_quaternion(roll, pitch, yaw)))
    return out


def _stats(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def time_frames_to_setpoints(width: int, height: int, n_frames: int = 150, repeats: int = 4,
                             seed: int = 1) -> dict[str, Any]:
    """Frame bytes -> setpoint sent, per frame, for one resolution (see the module doc)."""
    from companion.service import state_machine as sm
    from companion.service.flight_log import FlightLog
    from companion.service.service import CompanionService, settle_heap
    from sim.camera.renderer import CameraRenderer

    with tempfile.TemporaryDirectory(prefix="ibvs-bench-") as log_dir:
        cfg = _config(width, height, log_dir)
        renderer = CameraRenderer(cfg.camera, cfg.targets, np.random.default_rng(seed),
                                  noise_std=2.0)
        poses = _poses(n_frames)
        packets = [pack_frame(k, (k + 1) * FRAME_PERIOD_US, renderer.render(p, q))
                   for k, (p, q) in enumerate(poses)]
        wire = _NullConnection()
        link = _null_link(wire)
        service = CompanionService(cfg, link=link, open_camera=False, control_socket=False,
                                   log_dir=log_dir)
        service.flight_log = FlightLog(service.log_path, service.svc.log_flush_s)
        service.frames.tracker = service.frames.make_tracker()
        service.machine = sm.Machine(state=sm.State.ENGAGED, reason="bench")
        service.control.engage(0.0)
        settle_heap()  # as the service does once started
        samples: list[float] = []  # frame bytes -> setpoint packed (the latency)
        per_frame: list[float] = []  # the same plus the frame's log record (the CPU cost)
        all_found = 0
        try:
            for r in range(repeats):
                decoder = FrameDecoder()
                base_us = r * (n_frames + 2) * FRAME_PERIOD_US
                service.frames.tracker.reset()
                service.control.engage(base_us / 1e6)
                service.control.attitude.clear()
                for k, packet in enumerate(packets):
                    exposure_us = (k + 1) * FRAME_PERIOD_US
                    q = poses[k][1]
                    # The attitude stream around the exposure (the frame arrives ~latency later).
                    for dt in range(-FRAME_PERIOD_US + ATTITUDE_PERIOD_US, ATTITUDE_PERIOD_US + 1,
                                    ATTITUDE_PERIOD_US):
                        service.control.on_attitude((base_us + exposure_us + dt) / 1e6, q,
                                                    [0.0, 0.0, 0.0])
                    if r:  # stamps move on with the repetition
                        packet = pack_frame(k, base_us + exposure_us,
                                            np.frombuffer(packet, np.uint8, offset=44)
                                            .reshape(height, width, 3))
                    # The order of the service's frame task: servo, send, then log/debug view.
                    t0 = time.perf_counter()
                    (frame,) = decoder.feed(packet)
                    result = service.frames.servo_frame(frame)
                    service.frames.send_control_now(t0)
                    t1 = time.perf_counter()
                    service.frames.record_frame(frame, result)
                    samples.append(t1 - t0)
                    per_frame.append(time.perf_counter() - t0)
                    all_found += bool(service.control.targets_visible)
        finally:
            service.flight_log.close()
        stats, cpu = _stats(samples), _stats(per_frame)
        return {"median_ms": stats["median_ms"], "p99_ms": stats["p99_ms"],
                "with_log_median_ms": cpu["median_ms"], "with_log_p99_ms": cpu["p99_ms"],
                "frames": len(samples), "all_targets_found": all_found,
                "setpoints_sent": service.setpoints_sent, "wire_bytes": wire.writer.bytes}


def bench_frame_to_setpoint(n_frames: int = 150, repeats: int = 4) -> dict[str, Any]:
    """{"640x480": {...}, "1280x720": {...}}: median_ms, p99_ms (frame bytes received ->
    SET_ATTITUDE_TARGET packed), with_log_median_ms, with_log_p99_ms (plus the frame's log
    record), frames timed, how many showed all targets, setpoints sent."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the budget is for one core
    try:
        return {f"{w}x{h}": time_frames_to_setpoints(w, h, n_frames, repeats)
                for w, h in ((640, 480), (1280, 720))}
    finally:
        cv2.setNumThreads(threads)


def _stat_of(pid: int | str) -> tuple[int, float] | None:
    """(parent pid, user + system CPU seconds) of one process from Linux /proc/<pid>/stat;
    None once it is gone (or elsewhere)."""
    import os

    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return int(fields[1]), (int(fields[11]) + int(fields[12])) / tick
    except (OSError, IndexError, ValueError):
        return None


def _cpu_s_of(pid: int) -> float | None:
    """User + system CPU seconds of one process, None once it is gone."""
    stat = _stat_of(pid)
    return None if stat is None else stat[1]


def _children_cpu_s() -> dict[int, tuple[str, float]]:
    """{pid: (command line, user + system CPU seconds)} of this process's children (Linux
    /proc; empty elsewhere)."""
    import os

    me = os.getpid()
    try:
        entries = [e for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return {}
    out = {}
    # /proc/<pid>/stat's ppid, not /proc/self/task/*/children: that file needs a kernel
    # option some kernels (this project's VMs) are built without.
    for entry in entries:
        stat = _stat_of(entry)
        if stat is None or stat[0] != me:
            continue  # not ours, or it just ended
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # it just ended
        out[int(entry)] = (cmd, stat[1])
    return out


def bench_closed_loop_cpu(servo_s: float = 20.0) -> dict[str, Any]:
    """The closed-loop bench (`sim.demo.bench`) with each process's CPU time: on a shared
    host the real-time factor follows the load, while CPU per simulated second is what the
    lockstep's speed depends on (the processes take turns). Start-up is included.
    {"real_time_factor", "real_time_factor_servo", "sim_s", "companion_cpu_s", "standin_cpu_s",
    "*_ms_per_sim_s"}."""
    import threading

    from sim.demo.bench import bench_closed_loop

    last: dict[int, tuple[str, float]] = {}
    done = threading.Event()

    def sample() -> None:  # the newest reading of each child before it exits
        import time as _time

        next_scan = 0.0
        while not done.wait(0.05):
            # Scanning all of /proc for our children costs more than the reading itself:
            # once both programs are known, scan once a second and read their two files.
            now = _time.monotonic()
            if len(last) < 2 or now >= next_scan:
                readings = _children_cpu_s()
                next_scan = now + 1.0
            else:
                readings = {}
                for pid in last:
                    seconds = _cpu_s_of(pid)
                    if seconds is not None:
                        readings[pid] = ("", seconds)  # the command line is known already
            for pid, (cmd, seconds) in readings.items():
                # an exited, not yet reaped child has an empty command line: keep the old one
                last[pid] = (cmd or last.get(pid, ("", 0.0))[0], seconds)

    sampler = threading.Thread(target=sample, name="cpu-sampler", daemon=True)
    sampler.start()
    try:
        result = bench_closed_loop(servo_s=servo_s)
    finally:
        done.set()
        sampler.join(timeout=2.0)
    cpu = {"companion": 0.0, "standin": 0.0}
    for cmd, seconds in last.values():
        if " run " in f"{cmd} ":
            cpu["companion"] += seconds
        elif " sim " in f"{cmd} ":
            cpu["standin"] += seconds
    sim_s = float(result["sim_s"]) or math.nan
    return {
        "real_time_factor": result["real_time_factor"],
        "real_time_factor_servo": result.get("real_time_factor_servo"),
        "sim_s": result["sim_s"],
        "flight_ok": result["flight_ok"],
        "companion_cpu_s": round(cpu["companion"], 2),
        "standin_cpu_s": round(cpu["standin"], 2),
        "companion_ms_per_sim_s": round(1000.0 * cpu["companion"] / sim_s, 1),
        "standin_ms_per_sim_s": round(1000.0 * cpu["standin"] / sim_s, 1),
    }


if __name__ == "__main__":  # pragma: no cover - a manual run
    import sys

    if "--closed-loop" in sys.argv:
        print(bench_closed_loop_cpu())
    else:
        for size, figures in bench_frame_to_setpoint().items():
            print(size, figures)
