"""Test helper: run the stand-in in-process (a thread) on free loopback ports.

Every test gets its own ports, so tests never collide with a stand-in a person is running
on the defaults (14580/18570 -> 14540/14550).
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sim.config import SimConfig, load_sim_config, updated  # noqa: E402
from sim.runner import Simulation  # noqa: E402


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_config(dialect: str = "px4", **sections) -> tuple[SimConfig, int, int]:
    """A config on free ports; returns (cfg, api client port, gcs client port)."""
    api, gcs = free_port(), free_port()
    cfg = load_sim_config()
    base = {
        "links": {"api": {"bind_port": 0, "remote_port": api, "profile": "onboard"},
                  "gcs": {"bind_port": 0, "remote_port": gcs, "profile": "normal"},
                  "tcp_port": 0},
        "frames": {"port": 0, "mjpeg_port": 0, "enabled": False},
        "autopilot": {"dialect": dialect},
    }
    for name, changes in sections.items():
        base[name] = {**base.get(name, {}), **changes}
    return updated(cfg, **base), api, gcs


class RunningSim:
    """The stand-in running in a background thread until `stop()` (or the time limit)."""

    def __init__(self, dialect: str = "px4", *, speed: float = 1.0, lockstep: bool = False,
                 seed: int = 0, log_dir: Path | None = None, max_sim_s: float = 120.0,
                 tables: dict | None = None, **sections) -> None:
        # `tables` is for config tables whose names clash with keyword args ("lockstep")
        sections = {**sections, **(tables or {})}
        self.cfg, self.api_port, self.gcs_port = sim_config(dialect, **sections)
        self.sim = Simulation(self.cfg, seed=seed, speed=speed, lockstep=lockstep,
                              log_dir=log_dir)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(max_sim_s,), daemon=True)

    def _run(self, max_sim_s: float) -> None:
        try:
            self.summary = self.sim.run(max_sim_s)
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            self.error = exc

    def start(self) -> RunningSim:
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self) -> None:
        self.sim.stop()
        self._thread.join(timeout=20)
        self.sim.close()
        if self.error is not None:
            raise self.error

    def __enter__(self) -> RunningSim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def connect(port: int, source_system: int = 255, source_component: int = 190):
    """A pymavlink client listening where the stand-in sends (like MAVProxy/MAVSDK)."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                      source_component=source_component)
    return conn


def wait_for(conn, mtype: str | list[str], timeout: float = 5.0, condition=None):
    """The next message of a type (and matching `condition`) within `timeout` wall seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=0.2)
        if msg is not None and (condition is None or condition(msg)):
            return msg
    return None


def command(conn, cmd: int, *params: float, target=(1, 1), timeout: float = 3.0):
    """Send COMMAND_LONG and return the matching COMMAND_ACK (or None)."""
    p = list(params) + [0.0] * (7 - len(params))
    # Empty the socket first: a client that has not read for a while has a full receive
    # buffer (hundreds of telemetry datagrams), and the kernel would drop the ACK.
    drain(conn)
    conn.mav.command_long_send(target[0], target[1], cmd, 0, *p)
    return wait_for(conn, "COMMAND_ACK", timeout, lambda m: m.command == cmd)


def drain(conn) -> None:
    with contextlib.suppress(Exception):
        while conn.recv_msg() is not None:
            pass
