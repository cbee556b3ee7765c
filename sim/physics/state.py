"""Plain data the physics hands to the rest of the stand-in (ground truth and IMU samples)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TruthState:
    """Ground truth of one physics step. Frames: NED about home, body FRD, SI units.

    `position_ned` is the body origin (CG); the floor is z = 0, and the vehicle resting on it
    sits at z ~ 0 (its gear contacts are at CG height), so the depth is -z.
    Motor order is PX4 quad X: 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW),
    4 rear-right (CW).
    """

    t_s: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat_wxyz: np.ndarray
    rates_body: np.ndarray
    accel_ned: np.ndarray
    specific_force_body: np.ndarray
    motor_thrust_n: np.ndarray
    on_ground: bool
    motor_command: np.ndarray = field(default_factory=lambda: np.zeros(4))
    wind_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def depth_m(self) -> float:
        """Height of the body origin above the floor (the law's d = -z)."""
        return float(-self.position_ned[2])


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
    return [
        truth.t_s,
        *truth.position_ned.tolist(),
        *truth.velocity_ned.tolist(),
        *truth.quat_wxyz.tolist(),
        *truth.rates_body.tolist(),
        *truth.accel_ned.tolist(),
        truth.depth_m,
        *truth.motor_command.tolist(),
        *truth.motor_thrust_n.tolist(),
        1.0 if truth.on_ground else 0.0,
        *truth.wind_ned.tolist(),
    ]
