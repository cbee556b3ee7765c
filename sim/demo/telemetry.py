"""What the stand-in's ground-station link shows of the vehicle, on simulated time: position
history, flight mode (and when each HEARTBEAT showed it), armed and landed state, the
autopilot's STATUSTEXTs. The flight plan decides from these alone.

Against a real SITL (sim/sitl/peer.py) the positions are the simulator's true ones
(`add_position`), not LOCAL_POSITION_NED, whose arrival only says that the autopilot has a
position estimate (`estimate_ready`); the stand-in always has one."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sim.demo.analysis import GOAL_NED_M

AUTOPILOT_IDS = (1, 1)  # the stand-in's system and component


class Telemetry:
    def __init__(self, say: Callable[[str], None],
                 autopilot_ids: tuple[int, int] = AUTOPILOT_IDS,
                 estimate_positions: bool = True) -> None:
        self.say = say
        self.autopilot_ids = autopilot_ids
        self.estimate_positions = estimate_positions  # LOCAL_POSITION_NED is the position
        self.estimate_ready = estimate_positions
        self.t = 0.0  # the latest simulated time seen (tick markers, position reports)
        self.position: np.ndarray | None = None
        self.history: list[tuple[float, np.ndarray]] = []
        self.mode = ""
        self.mode_log: list[tuple[float, str]] = []
        self.mode_seen_t = -1.0  # simulated time of the last autopilot HEARTBEAT we got
        self.armed = False
        self.landed = True
        self.statustexts: list[tuple[float, str]] = []

    def speed(self) -> float:
        if len(self.history) < 2:
            return float("inf")
        t1, p1 = self.history[-1]
        for t0, p0 in reversed(self.history):
            if t1 - t0 >= 1.0:
                return float(np.linalg.norm(p1 - p0) / (t1 - t0))
        return float("inf")

    def airborne(self) -> bool:
        return self.position is not None and self.position[2] < -0.5

    def goal_error(self) -> float:
        return float(np.linalg.norm(self.position - np.array(GOAL_NED_M)))

    def goal_error_at(self, t: float) -> float:
        """|position - goal| from the last position report at or before `t`."""
        earlier = [p for tp, p in self.history if tp <= t + 1e-9]
        p = earlier[-1] if earlier else self.position
        return float(np.linalg.norm(p - np.array(GOAL_NED_M)))

    def first_mode_since(self, t: float, exclude: tuple[str, ...] = ()
                         ) -> tuple[float, str] | None:
        """The first (time, mode) a HEARTBEAT showed after `t` that is not in `exclude`."""
        if self.mode_seen_t > t and self.mode not in exclude and not any(
                tm > t for tm, _ in self.mode_log):
            return self.mode_seen_t, self.mode  # unchanged since before t, seen again
        return next(((tm, m) for tm, m in self.mode_log if tm > t and m not in exclude), None)

    def add_position(self, t: float, position: np.ndarray) -> None:
        """A position (NED pattern frame, m) at time `t` (s, the autopilot's clock)."""
        self.t = max(self.t, t)
        self.position = position
        self.history.append((self.t, self.position))
        del self.history[:-100]

    def absorb(self, msg: Any) -> None:
        """One MAVLink message from the link (pymavlink); only the autopilot's count."""
        from companion.link import modes

        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.autopilot_ids:
            return
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            info = modes.from_heartbeat(msg.autopilot, msg.custom_mode)
            name = info.name if info is not None else f"custom {msg.custom_mode}"
            if name != self.mode:
                self.mode_log.append((self.t, name))
                if self.mode:
                    self.say(f"t = {self.t:6.2f} s  autopilot mode {name}")
            self.mode = name
            self.mode_seen_t = self.t
            self.armed = bool(msg.base_mode & 128)
        elif mtype == "LOCAL_POSITION_NED":
            self.estimate_ready = True
            if self.estimate_positions:
                self.add_position(msg.time_boot_ms / 1000.0, np.array([msg.x, msg.y, msg.z]))
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed = msg.landed_state == 1
        elif mtype == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            self.statustexts.append((self.t, text))
            self.say(f"t = {self.t:6.2f} s  autopilot: {text}")
