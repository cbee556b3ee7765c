"""`ibvs bench` figure for the stand-in: real-time factor of the whole loop, alone.

Physics (400 Hz JSBSim + inner loops), autopilot, every default telemetry stream packed and
sent on both UDP links, the camera rendered at 25 Hz (640x480, noise and distortion) and
offered to the frame server and the MJPEG view (nobody connected), and the ground-truth log,
in lockstep with no peer (as fast as it goes). Sockets are on free loopback ports.

The machine is shared (2 cores, other jobs running), so one run's wall time mostly measures
the neighbours. Each case runs `repeats` times, interleaved; the figure is the best run
(as `timeit` reports: interference only ever slows a run down), with the median beside it
and the factor by the process's CPU time (what the loop itself costs, whatever the load).
"""

from __future__ import annotations

import socket
import statistics
import tempfile
import time


def _unused_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _unused_udp_port() -> int:
    return _unused_port(socket.SOCK_DGRAM)


def bench_standin(sim_seconds: float = 10.0, seed: int = 0, repeats: int = 3) -> dict:
    """Real-time factors with and without the camera (target: >= 30x with it)."""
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
    walls: dict[str, list[float]] = {"with_camera_25hz": [], "without_camera": []}
    cpus: dict[str, list[float]] = {"with_camera_25hz": [], "without_camera": []}
    frames = 0
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as `ibvs sim` runs it
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(max(1, int(repeats))):
                for label, camera in (("with_camera_25hz", True), ("without_camera", False)):
                    sim = Simulation(cfg, seed=seed, lockstep=True,
                                     log_dir=f"{tmp}/{label}-{i}", camera=camera)
                    try:
                        cpu0 = time.process_time()
                        summary = sim.run(sim_seconds)
                        cpus[label].append(time.process_time() - cpu0)
                    finally:
                        sim.close()
                    walls[label].append(summary.wall_time_s)
                    if camera:
                        frames = summary.frames
    finally:
        cv2.setNumThreads(threads)
    out: dict = {}
    for label in walls:
        best, median = min(walls[label]), statistics.median(walls[label])
        out[f"realtime_factor_{label}"] = round(sim_seconds / best, 1)
        out[f"realtime_factor_{label}_median"] = round(sim_seconds / median, 1)
        out[f"realtime_factor_{label}_cpu"] = round(sim_seconds / min(cpus[label]), 1)
        out[f"wall_s_{label}"] = round(best, 3)
    out["frames"] = frames
    out["sim_seconds"] = sim_seconds
    out["repeats"] = repeats
    out["target"] = ">= 30x with the camera"
    return out


if __name__ == "__main__":  # pragma: no cover
    print(bench_standin())
