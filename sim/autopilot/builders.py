"""The telemetry messages the autopilot streams or sends on request, built from what it
observed (ground truth, IMU), its commander state and its setpoints.

The local frame is the ground truth's NED frame (origin on the floor at home altitude), or
with `local_origin_ned` that frame moved to a point of it (the spawn point, where the real
SITLs' estimators put it); the GPS-like messages are flat-earth geodetic positions around the
configured home.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import modes
from sim.autopilot import telemetry as tel
from sim.autopilot.commander import Commander, landed_state, system_status
from sim.autopilot.mavconst import (
    AP_CAPABILITIES,
    AP_SW_VERSION,
    ATTITUDE_IGNORE,
    CUSTOM_VERSION,
    PX4_CAPABILITIES,
    PX4_SW_VERSION,
)
from sim.autopilot.observation import Kinematics, Observation
from sim.autopilot.setpoints import OffboardInput

# SYS_STATUS sensor bits (docs/WIRE.md §2.4)
_SENSORS_BASE = (0x1 | 0x2 | 0x4 | 0x8 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x8000 | 0x100000
                 | 0x200000 | 0x2000000)
_SENSOR_GPS = 0x20 | 0x4000
_SENSOR_PREARM = 0x10000000

_EARTH_RADIUS_M = 6378137.0


class TelemetryBuilders:
    """One builder per message id; a builder returns None when it has nothing to say."""

    def __init__(self, obs: Observation, commander: Commander, offboard: OffboardInput,
                 battery: tel.BatteryModel, *, mav_type: int, home_lat_deg: float,
                 home_lon_deg: float, home_alt_m: float,
                 local_origin_ned: np.ndarray | None = None) -> None:
        self.obs = obs
        self.commander = commander
        self.offboard = offboard
        self.battery = battery
        self.px4 = commander.px4
        self.position_available = commander.rules.position_available
        self.home_ned = commander.rules.home_ned
        # the local frame's origin in the truth's frame (fixed, as an estimator's origin)
        self.local_origin = (np.zeros(3) if local_origin_ned is None
                             else np.asarray(local_origin_ned, dtype=float).copy())
        self.mav_type = mav_type
        self.home = (home_lat_deg, home_lon_deg, home_alt_m)
        lat0 = math.radians(home_lat_deg)
        # flat-earth degrees per metre north and east of home (GPS-like messages)
        self._deg_per_m = (math.degrees(1.0 / _EARTH_RADIUS_M),
                           math.degrees(1.0 / (_EARTH_RADIUS_M * math.cos(lat0))))
        self._boot_wall = time.time()
        self.lockstep_clock = False  # True: SYSTEM_TIME reports no wall clock
        self.imu_source: Callable | None = None  # -> ImuSample, sampled for HIGHRES_IMU
        self.by_id = self._builders()

    def _builders(self) -> dict[int, Callable]:
        b = {
            tel.SYS_STATUS: self._sys_status, tel.SYSTEM_TIME: self._system_time,
            tel.ATTITUDE: self._attitude, tel.ATTITUDE_QUATERNION: self._attitude_quaternion,
            tel.HIGHRES_IMU: self._highres_imu, tel.EXTENDED_SYS_STATE: self._extended_sys_state,
            tel.BATTERY_STATUS: self._battery_status, tel.VFR_HUD: self._vfr_hud,
            tel.ATTITUDE_TARGET: self._attitude_target, tel.SERVO_OUTPUT_RAW: self._servo_output,
            tel.AUTOPILOT_VERSION: self._autopilot_version, tel.RAW_IMU: self._raw_imu,
            tel.SCALED_PRESSURE: self._scaled_pressure,
        }
        b[tel.HIL_STATE_QUATERNION if self.px4 else tel.SIM_STATE] = (
            self._hil_state_quaternion if self.px4 else self._sim_state)
        if self.position_available:
            b.update({
                tel.LOCAL_POSITION_NED: self._local_position, tel.GLOBAL_POSITION_INT:
                self._global_position, tel.GPS_RAW_INT: self._gps_raw, tel.HOME_POSITION:
                self._home_position, tel.GPS_GLOBAL_ORIGIN: self._gps_origin,
            })
        return b

    def build(self, msgid: int) -> mavlink.MAVLink_message | None:
        builder = self.by_id.get(msgid)
        return builder() if builder is not None else None

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        st = self.commander.state
        base = st.mode.base_mode(st.armed)
        sp = self.offboard.setpoint
        if self.px4 and st.mode.name == "offboard" and sp is not None and (
                sp.type_mask & ATTITUDE_IGNORE):
            base = 1 | (128 if st.armed else 0)  # body-rate offboard (docs/WIRE.md §2.1)
        autopilot = modes.MAV_AUTOPILOT_PX4 if self.px4 else modes.MAV_AUTOPILOT_ARDUPILOTMEGA
        return mavlink.MAVLink_heartbeat_message(
            self.mav_type, autopilot, base, st.mode.custom_mode, system_status(st), 3)

    # ------------------------------------------------------------------- geodesy

    def _geodetic(self, ned) -> tuple[int, int, int]:
        """Flat-earth lat/lon (degE7) and AMSL altitude (mm) of a local NED point."""
        per_m_n, per_m_e = self._deg_per_m
        home_lat, home_lon, home_alt = self.home
        lat = home_lat + float(ned[0]) * per_m_n
        lon = home_lon + float(ned[1]) * per_m_e
        alt = home_alt - float(ned[2])  # the NED origin is on the floor at home alt
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _vehicle_geodetic(self, kin: Kinematics) -> tuple[int, int, int]:
        if kin.geodetic is None:
            kin.geodetic = self._geodetic(kin.pos)
        return kin.geodetic

    # ------------------------------------------------------------ state messages

    def _sys_status(self):
        present = _SENSORS_BASE | _SENSOR_PREARM | (_SENSOR_GPS if self.position_available
                                                    else 0)
        health = present
        armed = self.commander.state.armed
        if self.commander.arming_refusal(self.obs.now) is not None and not armed:
            health &= ~_SENSOR_PREARM
        thrust = self.obs.motor_mean()
        current_ca = int(self.battery.current_a(thrust if armed else 0.0) * 100)
        return mavlink.MAVLink_sys_status_message(
            present, present, health, 250, int(self.battery.voltage_v(thrust) * 1000),
            current_ca, self.battery.remaining_pct(), 0, 0, 0, 0, 0, 0)

    def _system_time(self):
        unix_us = 0 if self.lockstep_clock else int((self._boot_wall + self.obs.t_s) * 1e6)
        return mavlink.MAVLink_system_time_message(unix_us, self.obs.time_boot_ms)

    def _extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(0, landed_state(self.commander.state))

    def _battery_status(self):
        thrust = self.obs.motor_mean()
        cell_mv = int(self.battery.voltage_v(thrust) * 1000 / self.battery.cells)
        voltages = [cell_mv] * self.battery.cells + [65535] * (10 - self.battery.cells)
        return mavlink.MAVLink_battery_status_message(
            0, 1, 3, 32767, voltages, int(self.battery.current_a(thrust) * 100),
            int(self.battery.consumed_mah), -1, self.battery.remaining_pct())

    def _autopilot_version(self):
        caps = PX4_CAPABILITIES if self.px4 else AP_CAPABILITIES
        version = PX4_SW_VERSION if self.px4 else AP_SW_VERSION
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, CUSTOM_VERSION, [0] * 8, [0] * 8, 0, 0, 0)

    # --------------------------------------------------------- attitude and IMU

    def _rates(self) -> tuple[float, float, float]:
        kin = self.obs.kinematics()
        return (0.0, 0.0, 0.0) if kin is None else kin.rates

    def _quat(self) -> tuple[float, float, float, float]:
        kin = self.obs.kinematics()
        return (1.0, 0.0, 0.0, 0.0) if kin is None else kin.quat

    def _euler(self) -> tuple[float, float, float]:
        kin = self.obs.kinematics()
        return (0.0, 0.0, 0.0) if kin is None else kin.euler()

    def _attitude(self):
        roll, pitch, yaw = self._euler()
        return mavlink.MAVLink_attitude_message(self.obs.time_boot_ms, roll, pitch, yaw,
                                                *self._rates())

    def _attitude_quaternion(self):
        q = self._quat()
        return mavlink.MAVLink_attitude_quaternion_message(
            self.obs.time_boot_ms, q[0], q[1], q[2], q[3], *self._rates(),
            [0.0, 0.0, 0.0, 0.0])

    def _attitude_target(self):
        sp = self.offboard.setpoint
        if sp is None:
            return mavlink.MAVLink_attitude_target_message(
                self.obs.time_boot_ms, 0, [float(v) for v in self._quat()], 0.0, 0.0, 0.0, 0.0)
        return mavlink.MAVLink_attitude_target_message(
            self.obs.time_boot_ms, sp.type_mask, [float(v) for v in sp.q], float(sp.rates[0]),
            float(sp.rates[1]), float(sp.rates[2]), float(sp.thrust))

    def _sample_imu(self):
        """A fresh IMU sample (kept for the baro/temperature messages that follow)."""
        if self.imu_source is not None:
            self.obs.imu = self.imu_source()
        return self.obs.imu

    def _highres_imu(self):
        imu = self._sample_imu()
        if imu is None:
            return None
        a, g, m = imu.accel_body.tolist(), imu.gyro_body.tolist(), imu.mag_body.tolist()
        return mavlink.MAVLink_highres_imu_message(
            int(round(imu.t_s * 1e6)), a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            float(imu.abs_pressure_hpa), 0.0, float(imu.pressure_alt_m),
            float(imu.temperature_c), 0x1BFF, 0)

    def _raw_imu(self):
        """RAW_IMU as ArduPilot fills it: mg, mrad/s, mgauss (int16), temperature cdegC."""
        imu = self._sample_imu()
        if imu is None:
            return None

        def i16(v: float) -> int:
            return int(max(-32768, min(32767, round(v))))

        a = [i16(v / 9.80665 * 1000.0) for v in imu.accel_body]
        g = [i16(v * 1000.0) for v in imu.gyro_body]
        m = [i16(v * 1000.0) for v in imu.mag_body]
        return mavlink.MAVLink_raw_imu_message(self.obs.time_usec, *a, *g, *m, 0,
                                               i16(imu.temperature_c * 100))

    def _scaled_pressure(self):
        imu = self.obs.imu
        pressure = imu.abs_pressure_hpa if imu is not None else 1013.25
        temp = imu.temperature_c if imu is not None else 25.0
        return mavlink.MAVLink_scaled_pressure_message(
            self.obs.time_boot_ms, float(pressure), 0.0, int(round(temp * 100)))

    # ----------------------------------------------------------- motion messages

    def _vfr_hud(self):
        kin = self.obs.kinematics()
        if kin is None:
            return None
        v = kin.vel
        heading = int(math.degrees(kin.euler()[2])) % 360
        throttle = int(100 * self.obs.motor_mean())
        alt = self.home[2] - kin.pos[2]
        speed = math.hypot(v[0], v[1])
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, heading, max(0, min(100, throttle)), alt, -v[2])

    def _servo_output(self):
        kin = self.obs.kinematics()
        cmd = (0.0,) * 4 if kin is None or not kin.motor else kin.motor
        armed = self.commander.state.armed
        pwm = [int(1000 + 1000 * min(max(c, 0.0), 1.0)) if armed else 900
               for c in cmd[:4]]
        return mavlink.MAVLink_servo_output_raw_message(
            self.obs.time_usec & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)

    def _local_position(self):
        kin = self.obs.kinematics()
        if kin is None:
            return None
        p, v, o = kin.pos, kin.vel, self.local_origin
        return mavlink.MAVLink_local_position_ned_message(
            self.obs.time_boot_ms, p[0] - o[0], p[1] - o[1], p[2] - o[2], v[0], v[1], v[2])

    def _global_position(self):
        kin = self.obs.kinematics()
        if kin is None:
            return None
        lat, lon, alt = self._vehicle_geodetic(kin)
        v = kin.vel
        rel = int(round(-(kin.pos[2] - float(self.home_ned[2])) * 1000))
        hdg = int(round(math.degrees(kin.euler()[2]) * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.obs.time_boot_ms, lat, lon, alt, rel, int(v[0] * 100), int(v[1] * 100),
            int(v[2] * 100), hdg)

    def _gps_raw(self):
        kin = self.obs.kinematics()
        if kin is None:
            return None
        lat, lon, alt = self._vehicle_geodetic(kin)
        v = kin.vel
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000
        return mavlink.MAVLink_gps_raw_int_message(
            self.obs.time_usec, 3, lat, lon, alt, 80, 120, int(math.hypot(v[0], v[1]) * 100),
            cog, 12)

    def _home_position(self):
        lat, lon, alt = self._geodetic(self.home_ned)
        x, y, z = (float(c) for c in self.home_ned - self.local_origin)
        return mavlink.MAVLink_home_position_message(
            lat, lon, alt, x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.obs.time_usec)

    def _sim_state(self):
        """ArduPilot SITL's SIM_STATE: the physics' attitude, position and NED speeds."""
        kin = self.obs.kinematics()
        if kin is None:
            return None
        q, (roll, pitch, yaw) = kin.quat, kin.euler()
        lat, lon, alt_mm = self._vehicle_geodetic(kin)
        imu = self.obs.imu
        a = imu.accel_body.tolist() if imu is not None else [0.0, 0.0, 0.0]
        p, r, y = kin.rates
        v = kin.vel
        return mavlink.MAVLink_sim_state_message(
            q[0], q[1], q[2], q[3], roll, pitch, yaw, a[0], a[1], a[2], p, r, y, float(lat),
            float(lon), alt_mm * 1e-3, 0.0, 0.0, v[0], v[1], v[2], lat, lon)

    def _hil_state_quaternion(self):
        """PX4's HIL_STATE_QUATERNION from the ground truth (SIH's groundtruth topics)."""
        kin = self.obs.kinematics()
        if kin is None:
            return None
        lat, lon, alt_mm = self._vehicle_geodetic(kin)
        v = kin.vel
        return mavlink.MAVLink_hil_state_quaternion_message(
            self.obs.time_usec, [float(c) for c in kin.quat], *kin.rates, lat, lon, alt_mm,
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), 0, 0, 0, 0, 0)

    def _gps_origin(self):
        lat, lon, alt = self._geodetic(self.local_origin)
        return mavlink.MAVLink_gps_global_origin_message(lat, lon, alt, self.obs.time_usec)
