"""The stand-in's IMU model: turn-on and random-walk biases, white noise plus vibration that
grows with rotor thrust, magnetometer and barometer, all drawn from the IMU's own generator."""

from __future__ import annotations

import math

import numpy as np

from sim.physics.config import PhysicsConfig
from sim.physics.state import ImuSample

# Earth magnetic field at the default home (NED, gauss), for the magnetometer.
EARTH_FIELD_NED_GAUSS = (0.2160, 0.0076, 0.4238)


class ImuModel:
    """Samples of accelerometer, gyro, magnetometer and barometer from the true state."""

    def __init__(self, p: PhysicsConfig, rng: np.random.Generator) -> None:
        self.physics = p
        self._imu_rng = rng
        accel = np.asarray(p.accel_bias_m_s2, dtype=float) + \
            p.accel_turn_on_bias_std_m_s2 * rng.standard_normal(3)
        gyro = np.asarray(p.gyro_bias_rad_s, dtype=float) + \
            p.gyro_turn_on_bias_std_rad_s * rng.standard_normal(3)
        # Plain floats from here on: sample() runs at the HIGHRES_IMU rate.
        self._accel_bias = tuple(accel.tolist())
        self._gyro_bias = tuple(gyro.tolist())
        self._imu_last_t = 0.0
        self._earth_field = EARTH_FIELD_NED_GAUSS
        # Standard normals drawn ahead in blocks and handed out in order: a Generator's
        # stream does not depend on how the draws are split, so every sample gets the very
        # numbers one standard_normal call per sample gave, at a fraction of the calls.
        self._normals: list[float] = []
        self._normals_i = 0

    def _imu_normals(self, k: int) -> list[float]:
        """The next k standard normals of the IMU's generator."""
        i = self._normals_i
        buf = self._normals
        if i + k > len(buf):
            buf = self._normals = buf[i:] + self._imu_rng.standard_normal(1024).tolist()
            i = 0
        self._normals_i = i + k
        return buf[i:i + k]

    def sample(self, t_s: float, z_ned: float, sf, rates, rot, vib: float) -> ImuSample:
        """A sample at `t_s` of the state: height z (NED), specific force and rates (body),
        row-major body->NED rotation `rot`, rotor thrust relative to hover `vib`."""
        p = self.physics
        dt = t_s - self._imu_last_t
        self._imu_last_t = t_s
        ab, gb = self._accel_bias, self._gyro_bias
        if dt > 0 and (p.accel_bias_walk_m_s2_sqrt_s > 0 or p.gyro_bias_walk_rad_s_sqrt_s > 0):
            root_dt = math.sqrt(dt)
            walk = [w * root_dt for w in self._imu_normals(6)]
            ka, kg = p.accel_bias_walk_m_s2_sqrt_s, p.gyro_bias_walk_rad_s_sqrt_s
            ab = self._accel_bias = (ab[0] + ka * walk[0], ab[1] + ka * walk[1],
                                     ab[2] + ka * walk[2])
            gb = self._gyro_bias = (gb[0] + kg * walk[3], gb[1] + kg * walk[4],
                                    gb[2] + kg * walk[5])
        n = self._imu_normals(10)
        # Vibration grows with rotor thrust (relative to hover); white noise adds in quadrature.
        a_std = math.hypot(p.accel_noise_std_m_s2, p.accel_vibration_std_m_s2 * vib)
        g_std = math.hypot(p.gyro_noise_std_rad_s, p.gyro_vibration_std_rad_s * vib)
        w = rates
        r, e = rot, self._earth_field
        m_std = p.mag_noise_std_gauss
        alt_msl = p.home_alt_m - z_ned + p.baro_noise_std_m * n[9]
        pressure = 1013.25 * (1.0 - 2.25577e-5 * alt_msl) ** 5.25588
        return ImuSample(
            t_s=t_s,
            accel_body=np.array((sf[0] + ab[0] + a_std * n[0], sf[1] + ab[1] + a_std * n[1],
                                 sf[2] + ab[2] + a_std * n[2])),
            gyro_body=np.array((w[0] + gb[0] + g_std * n[3], w[1] + gb[1] + g_std * n[4],
                                w[2] + gb[2] + g_std * n[5])),
            # R^T (NED -> body) applied to the Earth field (r is row-major body -> NED)
            mag_body=np.array((
                r[0] * e[0] + r[3] * e[1] + r[6] * e[2] + m_std * n[6],
                r[1] * e[0] + r[4] * e[1] + r[7] * e[2] + m_std * n[7],
                r[2] * e[0] + r[5] * e[1] + r[8] * e[2] + m_std * n[8])),
            abs_pressure_hpa=pressure,
            pressure_alt_m=alt_msl,
            temperature_c=p.imu_temperature_c,
        )
