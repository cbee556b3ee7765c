"""`ibvs bench` figure for the stand-in: real-time factor of the whole loop, alone.

Physics (400 Hz JSBSim + inner loops), autopilot, every default telemetry stream packed and
sent on both UDP links (batched into one or two datagrams per 20 ms tick, as in any lockstep
run), the camera rendered at 25 Hz (640x480; the realistic camera of docs/CAMERA.md, or the
ideal one) and offered to the frame server and the MJPEG view (nobody connected), and the
ground-truth log, in lockstep with no peer (as fast as it goes). Sockets are on free loopback
ports.

The machine is shared (2 cores, other jobs running), so one run's wall time mostly measures
the neighbours. Each case runs `repeats` times, interleaved; the figure is the best run
(as `timeit` reports: interference only ever slows a run down), with the median beside it
and the factor by the process's CPU time (what the loop itself costs, whatever the load).
"""

from __future__ import annotations

import math
import os
import socket
import statistics
import tempfile
import time
from collections import Counter


def _unused_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _unused_udp_port() -> int:
    return _unused_port(socket.SOCK_DGRAM)


def _take_off(sim, height_m: float) -> None:
    """Arm, take off and settle at `height_m` (PX4 commands, as a ground station sends)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sim.inject(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    sim.inject(mavlink.MAVLink_command_long_message(1, 1, 22, 0, *[math.nan] * 6, height_m))
    sim.run(8.0)


# (label, camera: "realistic" / "ideal" / None, hovering): on the floor as it starts (no disc
# in view), and hovering at 3 m (flight controller working, the four discs in view: the
# renderer's full cost)
_CASES = (("with_camera_25hz", "realistic", False), ("without_camera", None, False),
          ("hovering_with_camera_25hz", "realistic", True),
          ("hovering_ideal_camera_25hz", "ideal", True), ("hovering_without_camera", None, True))
_TARGET_CPU_MS_HOVERING = 45.0


def bench_standin(sim_seconds: float = 10.0, seed: int = 0, repeats: int = 3) -> dict:
    """Real-time factors with and without the camera (target: >= 30x with it), and the CPU
    per simulated second hovering (target: <= 45 ms with the realistic camera), with the
    loop's parts (physics + autopilot, links, camera, log, lockstep) of the best run.

    Frames are rendered and offered to the frame server, but nobody is connected, so none is
    JPEG-encoded (the MJPEG transport's cost is the frame transport's figure)."""
    import cv2

    from sim.config import load_sim_config, updated
    from sim.runner import Simulation

    cfg = load_sim_config()
    cfg = updated(
        cfg,
        # real sends (to ports nobody listens on), so the syscalls are in the figure
        links={"api": {"bind_port": 0, "remote_port": _unused_udp_port(), "profile": "onboard"},
               "gcs": {"bind_port": 0, "remote_port": _unused_udp_port(), "profile": "normal"},
               "tcp_port": 0},
        frames={"port": _unused_port(socket.SOCK_STREAM),
                "mjpeg_port": _unused_port(socket.SOCK_STREAM)},
    )
    ideal_cfg = updated(cfg, camera_realism={"enabled": False})
    walls: dict[str, list[float]] = {label: [] for label, _, _ in _CASES}
    cpus: dict[str, list[float]] = {label: [] for label, _, _ in _CASES}
    parts: dict[str, dict[str, float]] = {}
    frames = 0
    wire: dict[str, float] = {}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as `ibvs sim` runs it
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(max(1, int(repeats))):
                for label, camera, hovering in _CASES:
                    sim = Simulation(ideal_cfg if camera == "ideal" else cfg, seed=seed,
                                     lockstep=True, log_dir=f"{tmp}/{label}-{i}",
                                     camera=camera is not None)
                    try:
                        if hovering:
                            _take_off(sim, 3.0)
                        frames0 = sim.frames_published
                        if hovering:  # the parts' clocks cost a little: the first run only
                            sim.part_cpu_s = Counter() if i == 0 else None
                        cpu0 = time.process_time()
                        summary = sim.run(sim_seconds)
                        cpus[label].append(time.process_time() - cpu0)
                        if sim.part_cpu_s is not None:
                            parts[label] = {k: round(1000.0 * v / sim_seconds, 1)
                                            for k, v in sim.part_cpu_s.items()}
                    finally:
                        sim.close()
                    walls[label].append(summary.wall_time_s)
                    if camera and not hovering:
                        frames = summary.frames - frames0
                    if hovering and camera == "realistic" and not wire:
                        # whole run, take-off included: per sim second
                        c, t = summary.counters, summary.sim_time_s
                        wire = {"mavlink_messages_per_s": round(
                                    (c.get("api_tx_messages", 0) + c.get("gcs_tx_messages", 0)) / t),
                                "udp_datagrams_per_s": round(
                                    (c.get("api_tx_datagrams", 0) + c.get("gcs_tx_datagrams", 0)) / t)}
    finally:
        cv2.setNumThreads(threads)
    out: dict = {}
    for label in walls:
        best, median = min(walls[label]), statistics.median(walls[label])
        out[f"realtime_factor_{label}"] = round(sim_seconds / best, 1)
        out[f"realtime_factor_{label}_median"] = round(sim_seconds / median, 1)
        out[f"realtime_factor_{label}_cpu"] = round(sim_seconds / min(cpus[label]), 1)
        out[f"cpu_ms_per_sim_s_{label}"] = round(1000.0 * min(cpus[label]) / sim_seconds, 1)
        out[f"wall_s_{label}"] = round(best, 3)
    for label, by_part in parts.items():  # thread CPU of the loop's parts, first run
        out[f"cpu_ms_per_sim_s_{label}_parts"] = by_part
    out["frames"] = frames
    out.update(wire)
    out["sim_seconds"] = sim_seconds
    out["repeats"] = repeats
    out["load_average_1min"] = round(os.getloadavg()[0], 2)  # the machine's other work
    out["target"] = (f">= 30x with the camera; <= {_TARGET_CPU_MS_HOVERING:g} ms of CPU per "
                     "simulated second hovering with the realistic camera")
    return out


if __name__ == "__main__":  # pragma: no cover
    print(bench_standin())
