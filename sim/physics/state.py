"""Plain data the physics hands to the rest of the stand-in (ground truth and IMU samples)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Layout of TruthState.floats: one flat tuple per step (the flight controller reads it
# directly, with no array at all).
POS, VEL, QUAT, RATES, ACCEL, SF, THRUST, CMD, WIND = (
    slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16), slice(16, 19),
    slice(19, 23), slice(23, 27), slice(27, 30))
_N_FLOATS = 30


class TruthState:
    """Ground truth of one physics step. Frames: NED about home, body FRD, SI units.

    `position_ned` is the body origin (CG); the floor is z = 0, and the vehicle resting on it
    sits at z ~ 0 (its gear contacts are at CG height), so the depth is -z.
    Motor order is PX4 quad X: 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW),
    4 rear-right (CW).

    Read-only. The vector fields are numpy views of one array, built on first use: the physics
    makes one state per step (400 Hz) and most steps nobody asks for an array (the flight
    controller reads `floats`, the flat tuple in the POS, VEL, ... layout above).
    """

    __slots__ = ("_t", "_floats", "_ground", "_array")

    def __init__(self, t_s: float, position_ned, velocity_ned, quat_wxyz, rates_body,
                 accel_ned, specific_force_body, motor_thrust_n, on_ground: bool,
                 motor_command=None, wind_ned=None) -> None:
        parts = (position_ned, velocity_ned, quat_wxyz, rates_body, accel_ned,
                 specific_force_body, motor_thrust_n,
                 (0.0,) * 4 if motor_command is None else motor_command,
                 (0.0,) * 3 if wind_ned is None else wind_ned)
        values = tuple(float(v) for part in parts for v in np.asarray(part, float).ravel())
        if len(values) != _N_FLOATS:
            raise ValueError("TruthState needs 3+3+4+3+3+3+4+4+3 numbers (see its fields)")
        self._t = float(t_s)
        self._floats = values
        self._ground = bool(on_ground)
        self._array: np.ndarray | None = None

    @classmethod
    def from_floats(cls, t_s: float, values: tuple[float, ...], on_ground: bool) -> TruthState:
        """The fast constructor: `values` in the `floats` layout (30 Python floats, trusted)."""
        self = cls.__new__(cls)
        self._t = t_s
        self._floats = values
        self._ground = on_ground
        self._array = None
        return self

    def _view(self, part: slice) -> np.ndarray:
        a = self._array
        if a is None:
            a = self._array = np.array(self._floats)
        return a[part]

    @property
    def floats(self) -> tuple[float, ...]:
        """Every vector field as one flat tuple of floats (layout: POS, VEL, QUAT, ...)."""
        return self._floats

    @property
    def t_s(self) -> float:
        return self._t

    @property
    def on_ground(self) -> bool:
        return self._ground

    @property
    def position_ned(self) -> np.ndarray:
        return self._view(POS)

    @property
    def velocity_ned(self) -> np.ndarray:
        return self._view(VEL)

    @property
    def quat_wxyz(self) -> np.ndarray:
        return self._view(QUAT)

    @property
    def rates_body(self) -> np.ndarray:
        return self._view(RATES)

    @property
    def accel_ned(self) -> np.ndarray:
        return self._view(ACCEL)

    @property
    def specific_force_body(self) -> np.ndarray:
        return self._view(SF)

    @property
    def motor_thrust_n(self) -> np.ndarray:
        return self._view(THRUST)

    @property
    def motor_command(self) -> np.ndarray:
        return self._view(CMD)

    @property
    def wind_ned(self) -> np.ndarray:
        return self._view(WIND)

    @property
    def depth_m(self) -> float:
        """Height of the body origin above the floor (the law's d = -z)."""
        return -self._floats[2]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TruthState):
            return NotImplemented
        return (self._t, self._floats, self._ground) == (other._t, other._floats, other._ground)

    __hash__ = None  # type: ignore[assignment]  (as the dataclass it replaces)

    def __repr__(self) -> str:
        v = self._floats
        return (f"TruthState(t_s={self._t!r}, position_ned={v[POS]}, velocity_ned={v[VEL]}, "
                f"quat_wxyz={v[QUAT]}, on_ground={self._ground})")


@dataclass(frozen=True)
class ImuSample:
    """One HIGHRES_IMU-like sample: noisy, biased sensors at time `t_s` (boot clock).

    accel_body: specific force, body FRD, m/s^2 (level at rest: about (0, 0, -9.81)).
    gyro_body: body rates FRD, rad/s. mag_body: gauss. abs_pressure_hpa, pressure_alt_m
    (above mean sea level), temperature_c.
    """

    t_s: float
    accel_body: np.ndarray
    gyro_body: np.ndarray
    mag_body: np.ndarray = field(default_factory=lambda: np.zeros(3))
    abs_pressure_hpa: float = 1013.25
    pressure_alt_m: float = 0.0
    temperature_c: float = 35.0


# Ground-truth log columns (one row per physics or telemetry tick); the runner adds its own
# (mode, armed, received setpoint) beside these. Units in the names, frames NED / FRD.
TRUTH_COLUMNS: tuple[str, ...] = (
    "t_s",
    "x_m", "y_m", "z_m",
    "vx_m_s", "vy_m_s", "vz_m_s",
    "qw", "qx", "qy", "qz",
    "p_rad_s", "q_rad_s", "r_rad_s",
    "ax_m_s2", "ay_m_s2", "az_m_s2",
    "depth_m",
    "motor_cmd_1", "motor_cmd_2", "motor_cmd_3", "motor_cmd_4",
    "thrust_1_n", "thrust_2_n", "thrust_3_n", "thrust_4_n",
    "on_ground",
    "wind_n_m_s", "wind_e_m_s", "wind_d_m_s",
)


def truth_row(truth: TruthState) -> list[float]:
    """The values of TRUTH_COLUMNS for one state (on_ground as 0/1)."""
    v = truth.floats
    return [
        truth.t_s, *v[0:16], truth.depth_m, *v[CMD], *v[THRUST],
        1.0 if truth.on_ground else 0.0, *v[WIND],
    ]
