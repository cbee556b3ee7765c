"""Config sections of the stand-in's physics and of its autopilot's own flight controller.

`PhysicsConfig` ([physics] table) describes the *true* world and vehicle: what the autopilot
does not know exactly (true mass, true motor strength, trim bias, wind, IMU errors).
`FlightControlConfig` ([flight_control] table) holds the autopilot's controller gains and its
own limits, like PX4's MC_* / MPC_* parameters. Units live in key names; degrees only here.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config import FiniteFloat, NonNegFloat, PositiveFloat, Section, Vec3

Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class PhysicsConfig(Section):
    # Fixed physics step; JSBSim integrates at this rate (>= 400 Hz keeps the 30 ms motor
    # lag and the ground contact well resolved).
    physics_hz: Annotated[float, Field(ge=400, le=4000, allow_inf_nan=False)] = 400.0
    # Home (where NED is anchored). PX4 SITL's default home; gravity follows from JSBSim's
    # WGS84 model there (about 9.807 m/s^2 effective).
    home_lat_deg: Annotated[float, Field(ge=-85, le=85, allow_inf_nan=False)] = 47.397742
    home_lon_deg: Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)] = 8.545594
    home_alt_m: FiniteFloat = 488.0
    # "Heavier vehicle" fault: scales only the true mass (the extra mass at the CG); the
    # autopilot's hover parameter keeps the nominal value.
    mass_scale: Annotated[float, Field(gt=0.2, lt=5, allow_inf_nan=False)] = 1.0
    # True motor maximum thrust relative to what VehicleConfig's hover_thrust implies.
    # 1.012 makes the nominal-mass true hover thrust about 1.2 % below the configured one,
    # as real vehicles differ from their MPC_THR_HOVER.
    max_thrust_scale: Annotated[float, Field(gt=0.5, lt=2, allow_inf_nan=False)] = 1.012
    # Run-to-run spread of the motor strength (battery, props): a relative std drawn once per
    # run from the seeded RNG (docs/GAINS.md §6.1: hover drifted 0.360-0.365 between runs).
    max_thrust_run_std: Annotated[float, Field(ge=0, le=0.1, allow_inf_nan=False)] = 0.004
    # Battery sag: the true maximum thrust falls by this fraction per minute of flight time,
    # so the true hover thrust creeps up during a run (0 = a perfect battery).
    max_thrust_sag_per_min: Annotated[float, Field(ge=0, le=0.1, allow_inf_nan=False)] = 0.0
    # The true hover thrust at the nominal mass, when it is not the [vehicle] table's
    # (ArduCopter SITL's quad: 0.363); None: VehicleConfig.hover_thrust over max_thrust_scale.
    # None with `airframe = "sitl"`: the dialect's SITL airframe (sim/config.py SITL_AIRFRAME).
    hover_thrust: Annotated[float, Field(gt=0.05, lt=0.95, allow_inf_nan=False)] | None = None
    # Motor curve factor f of the true motors: relative thrust = f u^2 + (1 - f) u.
    thrust_curve_factor: Fraction = 0.0
    # Rotor reaction torque per newton of thrust (m), sets yaw authority.
    yaw_moment_per_thrust_m: PositiveFloat = 0.016
    # Rotor (momentum) drag of the in-plane airspeed and axial inflow damping, per second at
    # hover thrust (scales with thrust). None takes VehicleConfig.rotor_drag_per_s.
    # None: with `airframe = "sitl"` the dialect's SITL airframe (sim/config.py SITL_AIRFRAME),
    # else VehicleConfig.rotor_drag_per_s / 0.05 / VehicleConfig.motor_time_constant_ms.
    rotor_drag_per_s: NonNegFloat | None = None
    vertical_drag_per_s: NonNegFloat | None = None
    # The true motors' first-order lag (the vehicle table holds the companion's belief).
    motor_time_constant_ms: PositiveFloat | None = None
    # A first-order lag of the collective thrust alone, on top of the motors' (PX4 SIH's
    # thrust answers slower than its attitude); None or 0: none. None with `airframe =
    # "sitl"`: the dialect's SITL airframe (sim/config.py SITL_AIRFRAME).
    collective_time_constant_ms: NonNegFloat | None = None
    # "standin": the vehicle of the [vehicle] table; "sitl": the airframe the dialect's SITL
    # simulates (PX4 SIH's quad, ArduCopter SITL's), for flight-for-flight comparisons.
    airframe: Literal["standin", "sitl"] = "standin"
    # Attitude trim bias: a small tilt of the thrust axis against the body z axis (motor
    # mounting, CG offset), given as the horizontal acceleration it causes in level hover,
    # body x/y (docs/GAINS.md §6.2: 0.01-0.03 m/s^2).
    trim_bias_m_s2: Vec2 = Field(default_factory=lambda: [0.015, -0.012])
    # Wind: steady NED wind plus first-order Gauss-Markov gusts per axis (seeded).
    wind_ned_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    gust_std_m_s: NonNegFloat = 0.0
    gust_time_constant_s: PositiveFloat = 2.0
    # Landing gear: contact springs at the motor positions, at the CG height, so the
    # vehicle resting on the floor has z ~ 0.
    gear_spring_n_m: PositiveFloat = 2500.0
    gear_damping_n_s_m: PositiveFloat = 60.0
    # IMU (HIGHRES_IMU): white noise std per sample, fixed bias plus a turn-on bias drawn per
    # run, bias random walk per sqrt(s).
    accel_noise_std_m_s2: NonNegFloat = 0.05
    gyro_noise_std_rad_s: NonNegFloat = 0.003
    # Extra in-flight noise from rotor vibration, at hover thrust (scales with thrust, so
    # zero on the floor with the motors off).
    accel_vibration_std_m_s2: NonNegFloat = 0.08
    gyro_vibration_std_rad_s: NonNegFloat = 0.004
    accel_bias_m_s2: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    gyro_bias_rad_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    accel_turn_on_bias_std_m_s2: NonNegFloat = 0.02
    gyro_turn_on_bias_std_rad_s: NonNegFloat = 0.001
    accel_bias_walk_m_s2_sqrt_s: NonNegFloat = 0.0
    gyro_bias_walk_rad_s_sqrt_s: NonNegFloat = 0.0
    mag_noise_std_gauss: NonNegFloat = 0.002
    baro_noise_std_m: NonNegFloat = 0.05
    imu_temperature_c: FiniteFloat = 35.0

    @model_validator(mode="after")
    def _gust_needs_time(self) -> PhysicsConfig:
        if self.gust_std_m_s > 0 and self.gust_time_constant_s * self.physics_hz < 2:
            raise ValueError("physics.gust_time_constant_s must span at least two physics steps")
        return self


class FlightControlConfig(Section):
    """Gains and limits of the stand-in autopilot's own controllers (PX4-like cascade)."""

    # Attitude: quaternion error -> body rate setpoint (1/s), as PX4's MC_ROLL_P etc.
    attitude_p_roll_pitch: PositiveFloat = 7.0
    attitude_p_yaw: PositiveFloat = 2.8
    max_rate_roll_pitch_deg_s: PositiveFloat = 220.0
    max_rate_yaw_deg_s: PositiveFloat = 200.0
    # Offboard attitude targets reach the attitude loop through a first-order shaping of
    # this time constant, its rate fed forward (ArduPilot's ATC_INPUT_TC); 0: no shaping.
    # None: the dialect's calibrated value (sim/config.py AUTOPILOT_CALIBRATION), else 0.
    attitude_input_tc_s: NonNegFloat | None = None
    # Offboard attitude targets (not their thrust) take effect this long after they arrive
    # (the autopilot's own pipeline); None: the dialect's calibrated value, else 0.
    setpoint_delay_ms: NonNegFloat | None = None
    # Attitude targets' collective thrust above this gives no more thrust (ArduCopter SITL:
    # flat above 0.925 commanded); None: the dialect's calibrated value, else 1 (none).
    collective_limit: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] | None = None
    # Hard clamp on any attitude setpoint's tilt (PX4 MPC_TILTMAX_AIR).
    max_tilt_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)] = 45.0
    # Rate PID in angular acceleration per rate error (1/s, 1/s^2, -), times nominal inertia.
    rate_p_roll_pitch: PositiveFloat = 22.0
    rate_i_roll_pitch: NonNegFloat = 8.0
    rate_d_roll_pitch: NonNegFloat = 0.25
    rate_p_yaw: PositiveFloat = 8.0
    rate_i_yaw: NonNegFloat = 2.0
    rate_integrator_limit_rad_s2: PositiveFloat = 30.0
    # The autopilot's model of its motors (PX4 THR_MDL_FAC; rotor torque per thrust). The
    # true values are PhysicsConfig's; a mismatch is a realistic modelling error.
    thrust_curve_factor: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    yaw_moment_per_thrust_m: PositiveFloat = 0.016
    # Motor command while armed with nothing to fly (PX4's idle spin).
    idle_motor_command: Annotated[float, Field(ge=0, le=0.2, allow_inf_nan=False)] = 0.05
    # Outer loops (position/velocity hold, takeoff, land), from ground truth. Position P in
    # 1/s (-> velocity setpoint), velocity P/I/D in 1/s, 1/s^2, - (-> acceleration setpoint).
    outer_loop_hz: PositiveFloat = 100.0
    position_p: PositiveFloat = 0.95
    position_p_z: PositiveFloat = 1.0
    velocity_p: PositiveFloat = 1.8
    velocity_i: NonNegFloat = 1.0
    velocity_d: NonNegFloat = 0.2
    velocity_p_z: PositiveFloat = 4.0
    velocity_i_z: NonNegFloat = 2.0
    velocity_d_z: NonNegFloat = 0.0
    max_speed_xy_m_s: PositiveFloat = 3.0
    max_speed_up_m_s: PositiveFloat = 1.5
    max_speed_down_m_s: PositiveFloat = 1.0
    max_accel_xy_m_s2: PositiveFloat = 4.0
    # Land detector: on the floor, slow and asking for little thrust for this long.
    land_detect_time_s: PositiveFloat = 0.35
    land_detect_speed_m_s: PositiveFloat = 0.3
