"""The parts of tests/e2e/test_wire_attacks.py: stranger processes
(tests/companion/hostile_peer.py) started ahead and attacking on cue, looks at the running
companion through its control socket (companion/client.py) before and after each attack, a
campaign of attacks beside a flight, and the setpoints as the stand-in received them."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.client import CompanionClient, CompanionError, CompanionStatus
from companion.config import ConfigError
from companion.service.config import load_companion_config

HOSTILE = Path(__file__).resolve().parents[1] / "companion" / "hostile_peer.py"
LOOK_TIMEOUT_S = 5.0


class Stranger:
    """hostile_peer.py started now (its imports done) and attacking on `attack()`."""

    def __init__(self, port: int, mode: str, *args: str, target: int | None = None) -> None:
        """`port`: the companion's; `target`: the port attacked, if another."""
        self.port = port
        self.proc = subprocess.Popen([sys.executable, str(HOSTILE), str(target or port), mode,
                                      "--wait-go", *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def attack(self, timeout_s: float = 60.0) -> dict:
        out, err = self.proc.communicate(b"go\n", timeout=timeout_s)
        assert self.proc.returncode == 0, err.decode(errors="replace")
        return json.loads(out.decode().strip().splitlines()[-1])

    def stop(self) -> None:
        """By our own PID, if it still runs."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def look(socket_path: Path) -> CompanionStatus:
    """`ibvs status` of the running companion, through its control socket."""
    async def ask() -> CompanionStatus:
        async with CompanionClient(socket_path) as client:
            return await client.status(timeout_s=LOOK_TIMEOUT_S)
    return asyncio.run(ask())


def wait_look(socket_path: Path, done, timeout_s: float, what: str,
              ended=lambda: False) -> CompanionStatus:
    """Look until `done(status)`; AssertionError naming `what` after `timeout_s` of wall time
    or once `ended()`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not ended():
        try:
            status = look(socket_path)
            if done(status):
                return status
        except CompanionError:
            pass  # not listening yet
        time.sleep(0.1)
    raise AssertionError(f"the companion was not {what} within {timeout_s:g} s")


@dataclass(frozen=True)
class Outcome:
    """One attack: the stranger's report and the companion's status before and after it."""

    report: dict
    before: CompanionStatus
    after: CompanionStatus
    companion_port: int

    def answers(self) -> int:
        """Datagrams the stranger's sockets got from the companion's port (the companion
        sends from no other; another program may send to a port a stranger holds)."""
        return self.report["received_from"].get(str(self.companion_port), 0)

    def counted(self, name: str) -> int:
        return self.after.link["counters"][name] - self.before.link["counters"][name]

    @property
    def window(self) -> tuple[float, float]:
        """Autopilot time (s) of the companion's last step before and after the attack."""
        return (float(self.before.companion["last_step_t"]),
                float(self.after.companion["last_step_t"]))


def run_attacks(socket_path: Path, strangers: dict[str, Stranger]) -> dict[str, Outcome]:
    outcomes = {}
    for name, stranger in strangers.items():
        before = look(socket_path)
        report = stranger.attack()
        outcomes[name] = Outcome(report, before, look(socket_path), stranger.port)
    return outcomes


@dataclass
class Campaign:
    """In a thread beside a flight: once its companion is engaged, each attack in turn."""

    out_dir: Path
    strangers: dict[str, Stranger]
    engage_limit_s: float  # wall time the flight may take to engage
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    error: str | None = None
    ended: threading.Event = field(default_factory=threading.Event)  # the flight is over

    def socket_path(self, timeout_s: float = 60.0) -> Path:
        """The control socket named in the flight's config (written when the flight starts)."""
        cfg = self.out_dir / "flight.toml"
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return Path(load_companion_config(cfg).service.control_socket)
            except ConfigError:  # not there yet, or half written
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.1)

    def run(self) -> None:
        try:
            path = self.socket_path()
            wait_look(path, lambda s: s.state == "engaged", self.engage_limit_s, "engaged",
                      self.ended.is_set)
            self.outcomes = run_attacks(path, self.strangers)
        except (AssertionError, CompanionError, ConfigError, OSError, ValueError,
                subprocess.TimeoutExpired) as exc:
            self.error = f"{type(exc).__name__}: {exc} (did the servo end before the attacks?)"



# ------------------------------------------------------------------ what the autopilot got


@dataclass(frozen=True)
class Received:
    """The setpoints as the stand-in saw them (its truth log, one row per 10 ms)."""

    t: np.ndarray  # s, autopilot clock
    age: np.ndarray  # s since the last SET_ATTITUDE_TARGET (nan: none yet)
    q: np.ndarray  # (N, 4) its attitude
    thrust: np.ndarray

    def window(self, t0: float, t1: float) -> np.ndarray:
        return (self.t >= t0) & (self.t <= t1)

    def tilt_deg(self) -> np.ndarray:
        qx, qy = self.q[:, 1], self.q[:, 2]
        return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (qx * qx + qy * qy), -1.0, 1.0)))

    def arrivals(self, t0: float, t1: float) -> np.ndarray:
        """Arrival times of the setpoints received in [t0, t1] (at the log's 10 ms grain)."""
        w = self.window(t0, t1) & np.isfinite(self.age)
        return np.unique(np.round(self.t[w] - self.age[w], 4))

    def per_second(self, t0: float, t1: float) -> list[int]:
        """Setpoints received in each whole second from t0 on."""
        return [len(self.arrivals(a, a + 1.0 - 1e-6)) for a in np.arange(t0, t1 - 1.0 + 1e-9)]

    def sustained_rate_hz(self, t0: float, t1: float, span_s: int) -> float:
        """The best rate held over `span_s` seconds running within [t0, t1] (the median of
        those whole seconds): what the companion delivers when the shared test machine lets
        it, so that a few busy seconds do not decide it."""
        counts = self.per_second(t0, t1)
        return float(max(np.median(counts[k:k + span_s])
                         for k in range(len(counts) - span_s + 1)))


def received(truth_csv: Path) -> Received:
    def num(text: str) -> float:
        return float(text) if text else math.nan

    with open(truth_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return Received(t=np.array([num(r["t_s"]) for r in rows]),
                    age=np.array([num(r["sp_age_s"]) for r in rows]),
                    q=np.array([[num(r[k]) for k in ("sp_qw", "sp_qx", "sp_qy", "sp_qz")]
                                for r in rows]),
                    thrust=np.array([num(r["sp_thrust"]) for r in rows]))


def tlog_setpoint_times(tlog: Path) -> np.ndarray:
    """time_boot_ms / 1000 of every SET_ATTITUDE_TARGET the companion's .tlog holds."""
    conn = mavutil.mavlink_connection(str(tlog))
    times = []
    while (msg := conn.recv_match(type="SET_ATTITUDE_TARGET")) is not None:
        times.append(msg.time_boot_ms / 1000.0)
    conn.close()
    return np.array(times)


