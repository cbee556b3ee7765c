"""Ground-truth CSV log of a stand-in run (one row per logged physics step).

Columns (NED pattern frame, body FRD, SI units):

| column | meaning |
| --- | --- |
| t_s | simulated time since boot, s (the autopilot clock: time_boot_ms / 1000) |
| x_m, y_m, z_m | true position of the body origin, NED, m (floor z = 0, pattern at origin) |
| qw, qx, qy, qz | true attitude, Hamilton quaternion body -> NED |
| vx_m_s, vy_m_s, vz_m_s | true velocity, NED, m/s |
| p_rad_s, q_rad_s, r_rad_s | true body rates, FRD, rad/s |
| depth_m | height above the floor, -z, m |
| m1..m4 | motor commands 0..1 (PX4 quad-X order) |
| mode | autopilot mode (canonical name, e.g. offboard, hold, guided_nogps) |
| armed | 1 armed, 0 disarmed |
| on_ground | 1 resting on the floor (contact), 0 airborne |
| landed_state | MAV_LANDED_STATE (1 ground, 2 air, 3 takeoff, 4 landing) |
| failsafe | 1 while a failsafe is active |
| sp_age_s | age of the last received SET_ATTITUDE_TARGET, s (empty: none yet) |
| sp_type_mask | its type_mask |
| sp_qw..sp_qz | its attitude quaternion |
| sp_thrust | its thrust field (as received, clamped) |
| sp_p, sp_q, sp_r | its body rates, rad/s |

Numbers are written with fixed formats so that identical runs give identical bytes.

Beside it, `centroids.csv` (`CentroidLog`): for every published camera frame, one row per
disc of `[targets]`, what a perfect centroid detector measures (docs/CAMERA.md "Centroid
truth"), from the stand-in's own disc outlines:

| column | meaning |
| --- | --- |
| seq | the frame's sequence number (the frame header's) |
| exposure_us | its exposure time, us on the autopilot clock (the exposure's middle) |
| target | the disc's name |
| u_px, v_px | its exposure-averaged area centroid, px (empty: not seen) |
| radius_px | sqrt(its projected area / pi), px |
| visible_fraction | the part of its projected area inside the image, 0..1 |
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from sim.physics.state import TruthState

if TYPE_CHECKING:
    from sim.autopilot.core import Autopilot
    from sim.camera.disc_exposure import DiscTruth

COLUMNS = [
    "t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "vx_m_s", "vy_m_s", "vz_m_s",
    "p_rad_s", "q_rad_s", "r_rad_s", "depth_m", "m1", "m2", "m3", "m4", "mode", "armed",
    "on_ground", "landed_state", "failsafe", "sp_age_s", "sp_type_mask", "sp_qw", "sp_qx",
    "sp_qy", "sp_qz", "sp_thrust", "sp_p", "sp_q", "sp_r",
]


# One %-format per row (the same digits as formatting each field alone, several times
# faster: the log writes 100 rows per simulated second).
_STATE_FORMAT = "%.4f," + "%.6f," * 18 + "%s,%s,%s,%s,%s"
_SETPOINT_FORMAT = ",%.4f,%s" + ",%.6f" * 8 + "\n"
_NO_SETPOINT = "," * 10 + "\n"


def format_row(t_s: float, truth: TruthState, autopilot: Autopilot) -> str:
    """One CSV line (with newline) for the state after a physics step."""
    f = truth.floats  # plain floats in TruthState's layout (POS, VEL, QUAT, RATES, ..., CMD)
    state = (t_s, f[0], f[1], f[2], f[6], f[7], f[8], f[9], f[3], f[4], f[5], f[10], f[11],
             f[12], -f[2], f[23], f[24], f[25], f[26])
    line = _STATE_FORMAT % (
        *state, autopilot.mode.name, "1" if autopilot.armed else "0",
        "1" if truth.on_ground else "0", autopilot.landed_state,
        "1" if autopilot.failsafe else "0")
    sp = autopilot.setpoint
    if sp is None:
        return line + _NO_SETPOINT
    return line + _SETPOINT_FORMAT % (
        t_s - sp.t_s, sp.type_mask, sp.q[0], sp.q[1], sp.q[2], sp.q[3], sp.thrust,
        sp.rates[0], sp.rates[1], sp.rates[2])


class _CsvLog:
    """A CSV file written as the run goes: the header at once, rows appended."""

    def __init__(self, path: str | Path, columns: list[str]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", encoding="ascii", newline="")  # noqa: SIM115
        self._fh.write(",".join(columns) + "\n")

    def flush(self) -> None:
        if not self._fh.closed:
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


class TruthLog(_CsvLog):
    """Appends rows to `<dir>/truth.csv`; flushed about once per simulated second."""

    def __init__(self, path: str | Path, flush_every_rows: int = 100):
        super().__init__(path, COLUMNS)
        self._rows = 0
        self._flush_every = flush_every_rows

    def write(self, t_s: float, truth: TruthState, autopilot: Autopilot) -> None:
        self._fh.write(format_row(t_s, truth, autopilot))
        self._rows += 1
        if self._rows % self._flush_every == 0:
            self._fh.flush()

    @property
    def rows(self) -> int:
        return self._rows


CENTROID_COLUMNS = ["seq", "exposure_us", "target", "u_px", "v_px", "radius_px",
                    "visible_fraction"]


class CentroidLog(_CsvLog):
    """Appends each published frame's disc centroid truth to `<dir>/centroids.csv`."""

    def __init__(self, path: str | Path, flush_every_frames: int = 25):
        super().__init__(path, CENTROID_COLUMNS)
        self._frames = 0
        self._flush_every = flush_every_frames

    def write(self, seq: int, exposure_us: int, truths: list[DiscTruth]) -> None:
        lines = []
        for t in truths:
            if t.centroid_px is None:
                lines.append(f"{seq},{exposure_us},{t.name},,,{t.radius_px:.4f},0.0000\n")
            else:
                lines.append(f"{seq},{exposure_us},{t.name},{t.centroid_px[0]:.4f},"
                             f"{t.centroid_px[1]:.4f},{t.radius_px:.4f},"
                             f"{t.visible_fraction:.4f}\n")
        self._fh.write("".join(lines))
        self._frames += 1
        if self._frames % self._flush_every == 0:
            self._fh.flush()
