"""truth/truth.csv of a real SITL flight, in the stand-in's columns (sim/truth_log.py), so
that a flight against either is scored by the same code (sim/demo/analysis.py).

The state columns come from the simulator's true state (sim/sitl/true_state.py); mode and
armed from the autopilot's HEARTBEAT, on_ground and landed_state from its
EXTENDED_SYS_STATE, failsafe from its HEARTBEAT system status (CRITICAL or EMERGENCY). The
motor and setpoint columns, which only the stand-in sees, stay empty.
"""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

from sim.sitl.true_state import TrueState
from sim.truth_log import COLUMNS

_STATE_FORMAT = "%.4f," + "%.6f," * 14 + ",,,,%s,%s,%s,%s,%s" + "," * 10 + "\n"
MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 5, 6
MAV_LANDED_STATE_ON_GROUND = 1


class TruthCsv:
    """Appends one row per true-state sample; flushed every row (a flight may be killed)."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: TextIO = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._fh.write(",".join(COLUMNS) + "\n")
        self.mode = ""
        self.armed = False
        self.landed_state = 0
        self.system_status = 0

    def status(self, mode: str, armed: bool, system_status: int) -> None:
        """From the autopilot's HEARTBEAT."""
        self.mode, self.armed, self.system_status = mode, armed, system_status

    def write(self, s: TrueState) -> None:
        p, q, v, w = s.position_ned, s.quat_wxyz, s.velocity_ned, s.rates_frd
        failsafe = self.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY)
        self._fh.write(_STATE_FORMAT % (
            s.t_s, p[0], p[1], p[2], q[0], q[1], q[2], q[3], v[0], v[1], v[2], w[0], w[1],
            w[2], -p[2], self.mode or "unknown", "1" if self.armed else "0",
            "1" if self.landed_state == MAV_LANDED_STATE_ON_GROUND else "0",
            self.landed_state, "1" if failsafe else "0"))
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()
