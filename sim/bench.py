"""`ibvs bench` figure for the stand-in: real-time factor of the whole loop, alone.

Physics (400 Hz JSBSim + inner loops), autopilot, every default telemetry stream packed and
sent on both UDP links, the camera rendered at 25 Hz, and the ground-truth log, in lockstep
with no peer (as fast as it goes). Sockets are on free loopback ports; nothing listens.
"""

from __future__ import annotations

import socket
import tempfile


def _unused_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_standin(sim_seconds: float = 20.0, seed: int = 0) -> dict:
    """Real-time factors with and without the camera (target: >= 30x with it)."""
    from sim.config import load_sim_config, updated
    from sim.runner import Simulation

    cfg = load_sim_config()
    cfg = updated(
        cfg,
        # real sends (to ports nobody listens on), so the syscalls are in the figure
        links={"api": {"bind_port": 0, "remote_port": _unused_udp_port(), "profile": "onboard"},
               "gcs": {"bind_port": 0, "remote_port": _unused_udp_port(), "profile": "normal"},
               "tcp_port": 0},
        frames={"port": 0, "mjpeg_port": 0},
    )
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, camera in (("with_camera_25hz", True), ("without_camera", False)):
            sim = Simulation(cfg, seed=seed, lockstep=True, log_dir=f"{tmp}/{label}",
                             camera=camera)
            try:
                summary = sim.run(sim_seconds)
            finally:
                sim.close()
            out[f"realtime_factor_{label}"] = round(summary.speedup, 1)
            out[f"wall_s_{label}"] = round(summary.wall_time_s, 3)
            if camera:
                out["frames"] = summary.frames
    out["sim_seconds"] = sim_seconds
    out["target"] = ">= 30x with the camera"
    return out


if __name__ == "__main__":  # pragma: no cover
    print(bench_standin())
