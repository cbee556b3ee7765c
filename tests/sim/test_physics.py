"""The stand-in's physics: JSBSim rigid body, motors, drag, trim, mass fault, IMU, determinism.

Tolerances come from the physics: e.g. a vehicle at exactly its hover thrust has no vertical
acceleration, so 0.1 m in 10 s allows a thrust error of 2e-4 g; rotor drag decays airspeed
as exp(-k t).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import ConfigError, VehicleConfig, validate
from sim.flight.attitude import quat_from_euler
from sim.physics import Multicopter, PhysicsConfig
from sim.physics.motor_curve import command_for_relative_thrust, relative_thrust
from sim.physics.quad import SimulatedQuad

QUIET = {"gust_std_m_s": 0.0, "trim_bias_m_s2": [0.0, 0.0]}


def make_body(seed: int = 1, spawn=(2.0, 1.5, 0.0), **physics) -> Multicopter:
    return Multicopter(VehicleConfig(), PhysicsConfig(**physics), np.random.default_rng(seed),
                       spawn_ned=spawn)


def test_rests_on_the_floor_disarmed_and_accelerometer_reads_minus_g():
    body = make_body()
    for _ in range(800):  # 2 s with the motors off
        body.step(np.zeros(4))
    truth = body.truth()
    assert truth.on_ground
    assert abs(truth.position_ned[2]) < 0.005  # the floor is z = 0
    np.testing.assert_allclose(truth.position_ned[:2], [2.0, 1.5], atol=1e-3)
    np.testing.assert_allclose(truth.velocity_ned, 0.0, atol=1e-4)
    # docs/WIRE.md §2.8 regression: level on the ground -> (0, 0, -9.81 +- 0.05), FRD.
    np.testing.assert_allclose(truth.specific_force_body, [0.0, 0.0, -9.81], atol=0.05)
    # The effective gravity model matches what JSBSim applies (kinematic accel ~ 0 at rest).
    np.testing.assert_allclose(truth.accel_ned, 0.0, atol=2e-3)
    np.testing.assert_allclose(truth.quat_wxyz, [1.0, 0.0, 0.0, 0.0], atol=1e-6)


def test_true_hover_thrust_is_close_to_but_not_the_configured_one():
    body = make_body(max_thrust_run_std=0.0)
    nominal = VehicleConfig().hover_thrust
    assert body.true_hover_thrust() != pytest.approx(nominal, rel=1e-3)
    assert body.true_hover_thrust() == pytest.approx(nominal, rel=0.02)


def test_at_true_hover_thrust_it_neither_climbs_nor_sinks():
    quad = SimulatedQuad(physics=PhysicsConfig(**QUIET), rng=np.random.default_rng(3),
                         spawn_ned=(0.0, 0.0, -3.0))
    hover = quad.true_hover_thrust()
    quad.fc.attitude_setpoint(quat_from_euler(0.0, 0.0, 0.0), hover)
    z0 = quad.truth().position_ned[2]
    zs = []
    for _ in range(10):
        zs.append(quad.run_for(1.0).position_ned[2])
    assert max(abs(z - z0) for z in zs) <= 0.1


def test_motor_lag_is_first_order_with_the_configured_time_constant():
    body = make_body(spawn=(0.0, 0.0, -5.0))
    tau = VehicleConfig().motor_time_constant_ms * 1e-3
    n = int(round(tau / body.dt_s))
    for _ in range(n):
        body.step(np.full(4, 0.5))
    target = body.max_thrust_per_motor_n * 0.5
    # After one time constant: 1 - 1/e of the step.
    assert body.truth().motor_thrust_n[0] / target == pytest.approx(1 - math.exp(-1), abs=0.02)


def test_rotor_drag_decelerates_at_the_drag_rate():
    quad = SimulatedQuad(physics=PhysicsConfig(**QUIET), rng=np.random.default_rng(4),
                         spawn_ned=(0.0, 0.0, -5.0))
    quad.fc.velocity_setpoint((2.0, 0.0, 0.0), 0.0)
    quad.run_for(4.0)
    # Level attitude at hover thrust: only drag acts horizontally.
    quad.fc.attitude_setpoint((1.0, 0.0, 0.0, 0.0), quad.true_hover_thrust())
    quad.run_for(0.5)  # let the attitude settle level
    v0 = quad.truth().velocity_ned[0]
    v1 = quad.run_for(2.0).velocity_ned[0]
    assert v0 > 1.0
    rate = math.log(v0 / v1) / 2.0
    assert rate == pytest.approx(VehicleConfig().rotor_drag_per_s, rel=0.1)


def test_mass_scale_changes_the_needed_thrust_by_the_mass_ratio():
    light = make_body(max_thrust_run_std=0.0)
    heavy = make_body(max_thrust_run_std=0.0, mass_scale=1.3)
    assert heavy.mass_kg == pytest.approx(1.3 * light.mass_kg)
    # Linear motor curve: thrust ratio = mass ratio.
    assert heavy.true_hover_thrust() / light.true_hover_thrust() == pytest.approx(1.3, rel=1e-9)
    # In flight: the autopilot's integrator finds the heavier vehicle's hover thrust.
    thrusts = []
    for scale in (1.0, 1.3):
        quad = SimulatedQuad(physics=PhysicsConfig(mass_scale=scale, **QUIET),
                             rng=np.random.default_rng(5), spawn_ned=(0.0, 0.0, -2.0))
        quad.run_for(8.0)
        thrusts.append(quad.fc.thrust_target)
        assert abs(quad.truth().position_ned[2] + 2.0) < 0.05
    assert thrusts[1] / thrusts[0] == pytest.approx(1.3, rel=0.01)


def test_trim_bias_pushes_a_level_vehicle_sideways():
    quad = SimulatedQuad(physics=PhysicsConfig(trim_bias_m_s2=[0.02, -0.01], rotor_drag_per_s=0.0),
                         rng=np.random.default_rng(6), spawn_ned=(0.0, 0.0, -3.0))
    quad.fc.attitude_setpoint((1.0, 0.0, 0.0, 0.0), quad.true_hover_thrust())
    v = quad.run_for(2.0).velocity_ned
    np.testing.assert_allclose(v[:2], [0.04, -0.02], atol=0.01)


def test_imu_noise_at_rest_matches_config():
    cfg = {"accel_noise_std_m_s2": 0.08, "gyro_noise_std_rad_s": 0.004}
    body = make_body(seed=7, **cfg)
    for _ in range(400):
        body.step(np.zeros(4))
    samples = []
    for _ in range(3000):
        body.step(np.zeros(4))
        samples.append(body.imu())
    acc = np.array([s.accel_body for s in samples])
    gyr = np.array([s.gyro_body for s in samples])
    np.testing.assert_allclose(acc.std(axis=0), cfg["accel_noise_std_m_s2"], rtol=0.2)
    np.testing.assert_allclose(gyr.std(axis=0), cfg["gyro_noise_std_rad_s"], rtol=0.2)
    # The mean is the true specific force plus a bias of the configured turn-on size.
    bias_std = PhysicsConfig().accel_turn_on_bias_std_m_s2
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, -9.807], atol=5 * bias_std + 0.01)


def test_imu_bias_is_applied():
    body = make_body(seed=8, accel_noise_std_m_s2=0.0, gyro_noise_std_rad_s=0.0,
                     accel_turn_on_bias_std_m_s2=0.0, gyro_turn_on_bias_std_rad_s=0.0,
                     accel_bias_m_s2=[0.1, -0.2, 0.3], gyro_bias_rad_s=[0.01, 0.02, -0.03])
    for _ in range(400):
        body.step(np.zeros(4))
    s = body.imu()
    np.testing.assert_allclose(s.accel_body - body.truth().specific_force_body,
                               [0.1, -0.2, 0.3], atol=1e-9)
    np.testing.assert_allclose(s.gyro_body - body.truth().rates_body, [0.01, 0.02, -0.03],
                               atol=1e-9)
    assert s.abs_pressure_hpa < 1013.25  # home is 488 m above sea level


def test_wind_gusts_push_the_vehicle_and_are_seeded():
    def flight(seed: int) -> np.ndarray:
        quad = SimulatedQuad(physics=PhysicsConfig(gust_std_m_s=1.0, wind_ned_m_s=[2.0, 0, 0]),
                             rng=np.random.default_rng(seed), spawn_ned=(0.0, 0.0, -3.0))
        quad.fc.attitude_setpoint((1.0, 0.0, 0.0, 0.0), quad.true_hover_thrust())
        return quad.run_for(3.0).velocity_ned

    a, b, c = flight(1), flight(1), flight(2)
    assert a[0] > 0.5  # steady 2 m/s wind through 0.25 1/s drag for 3 s drifts it north
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_seeded_runs_are_bit_identical():
    def run(seed: int):
        quad = SimulatedQuad(physics=PhysicsConfig(gust_std_m_s=0.5),
                             rng=np.random.default_rng(seed))
        quad.fc.position_setpoint((2.0, 1.5, -2.0), 0.3)
        rows, imus = [], []
        for _ in range(60):
            t = quad.run(10)
            rows.append(np.concatenate([t.position_ned, t.quat_wxyz, t.motor_thrust_n]))
            imus.append(np.concatenate([quad.imu().accel_body, quad.imu().gyro_body]))
        return np.array(rows), np.array(imus)

    a, b = run(11), run(11)
    assert a[0].tobytes() == b[0].tobytes()
    assert a[1].tobytes() == b[1].tobytes()
    assert run(12)[1].tobytes() != a[1].tobytes()


def test_thrust_curve_inverse_roundtrip():
    for f in (0.0, 0.3, 1.0):
        for u in np.linspace(0, 1, 11):
            assert command_for_relative_thrust(relative_thrust(u, f), f) == pytest.approx(u, abs=1e-12)


def test_bad_inputs_are_clear_errors():
    body = make_body()
    with pytest.raises(ValueError, match="4 entries"):
        body.step(np.zeros(3))
    body.step(np.array([np.nan, 2.0, -1.0, 0.5]))  # clipped, NaN -> 0: never a crash
    assert body.truth().motor_command.tolist() == [0.0, 1.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="spawn_ned"):
        make_body(spawn=(0.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match="physics_hz"):
        validate(PhysicsConfig, {"physics_hz": 100}, "test.toml")
    with pytest.raises(ValueError, match="too stiff"):
        make_body(gear_spring_n_m=50000.0)
    with pytest.raises(ConfigError, match="unknown key"):
        validate(PhysicsConfig, {"mass_scal": 1.2}, "test.toml")


def test_bench_reports_timing(capsys):
    from sim.physics.bench import bench_physics

    result = bench_physics(seconds_simulated=0.5)
    assert result["physics_step_us"] > 0
    assert "us/step" in capsys.readouterr().out


def test_payload_added_in_flight_makes_the_vehicle_sink_until_the_autopilot_compensates():
    quad = SimulatedQuad(physics=PhysicsConfig(**QUIET), rng=np.random.default_rng(9),
                         spawn_ned=(0.0, 0.0, -3.0))
    quad.run_for(4.0)
    before = quad.fc.thrust_target
    quad.body.set_payload_kg(0.25)
    assert quad.body.mass_kg == pytest.approx(1.25)
    quad.run_for(10.0)
    assert quad.truth().position_ned[2] == pytest.approx(-3.0, abs=0.05)
    assert quad.fc.thrust_target / before == pytest.approx(1.25, rel=0.01)
    # The accelerometer reads thrust over the new mass: still ~ -g in steady hover.
    assert quad.truth().specific_force_body[2] == pytest.approx(-9.807, abs=0.02)
    with pytest.raises(ValueError, match="payload"):
        quad.body.set_payload_kg(-1.0)


def test_battery_sag_raises_the_true_hover_thrust_over_time():
    body = make_body(spawn=(0.0, 0.0, -50.0), max_thrust_sag_per_min=0.02, max_thrust_run_std=0.0)
    start = body.true_hover_thrust()
    for _ in range(int(60 / body.dt_s)):
        body.step(np.zeros(4))
    assert body.true_hover_thrust() / start == pytest.approx(1 / 0.98, rel=1e-6)


def test_set_wind_at_run_time():
    quad = SimulatedQuad(physics=PhysicsConfig(**QUIET), rng=np.random.default_rng(10),
                         spawn_ned=(0.0, 0.0, -3.0))
    quad.fc.attitude_setpoint((1.0, 0.0, 0.0, 0.0), quad.true_hover_thrust())
    quad.body.set_wind([0.0, 3.0, 0.0])
    v = quad.run_for(2.0).velocity_ned
    # Drag toward the wind speed: v = 3 (1 - exp(-0.25 t)).
    assert v[1] == pytest.approx(3.0 * (1 - math.exp(-0.5)), rel=0.1)
    with pytest.raises(ValueError, match="wind"):
        quad.body.set_wind([1.0, 2.0])


def test_truth_row_matches_columns():
    from sim.physics import TRUTH_COLUMNS, truth_row

    body = make_body()
    body.step(np.zeros(4))
    row = truth_row(body.truth())
    assert len(row) == len(TRUTH_COLUMNS)
    values = dict(zip(TRUTH_COLUMNS, row, strict=True))
    assert values["on_ground"] == 1.0
    assert values["depth_m"] == pytest.approx(-values["z_m"])


def test_geodetic_position_matches_ned_about_home():
    body = make_body(spawn=(10.0, -5.0, -3.0))
    lat, lon, alt = body.geodetic()
    cfg = PhysicsConfig()
    north = math.radians(lat - cfg.home_lat_deg) * 6_367_000
    east = math.radians(lon - cfg.home_lon_deg) * 6_389_000 * math.cos(math.radians(lat))
    assert north == pytest.approx(10.0, abs=0.05)
    assert east == pytest.approx(-5.0, abs=0.05)
    assert alt == pytest.approx(cfg.home_alt_m + 3.0, abs=0.01)


@pytest.mark.parametrize("inertia", [[0.011, 0.011, 0.021], [0.02, 0.03, 0.05]])
def test_jsbsim_uses_the_configured_inertia(inertia):
    vehicle = VehicleConfig(inertia_kg_m2=inertia)
    body = Multicopter(vehicle, PhysicsConfig(**QUIET), np.random.default_rng(0),
                       spawn_ned=(0.0, 0.0, -20.0))
    # Front-right and rear-right motors (1, 4) weaker by the same amount: pure roll torque
    # -sum(y F) = +2 d dF (left side stronger rolls right, positive).
    u = np.array([0.4, 0.5, 0.5, 0.4])
    body.settle_motors(u)
    body.step(u)
    d = vehicle.arm_length_m / math.sqrt(2)
    d_force = 0.1 * body.max_thrust_per_motor_n
    torque = 2 * d * d_force
    p_dot = body.truth().rates_body[0] / body.dt_s
    assert p_dot == pytest.approx(torque / inertia[0], rel=0.02)


def test_free_fall_with_motors_off():
    body = make_body(spawn=(0.0, 0.0, -20.0))
    n = int(round(1.0 / body.dt_s))
    for _ in range(n):
        body.step(np.zeros(4))
    truth = body.truth()
    assert truth.velocity_ned[2] == pytest.approx(9.807, rel=0.01)  # drag ~0 with rotors off
    np.testing.assert_allclose(truth.specific_force_body, 0.0, atol=1e-6)
    assert truth.accel_ned[2] == pytest.approx(body.gravity_m_s2, rel=1e-4)


def test_imu_noise_grows_with_rotor_vibration_in_flight():
    cfg = {"accel_noise_std_m_s2": 0.05, "accel_vibration_std_m_s2": 0.2, **QUIET}
    quad = SimulatedQuad(physics=PhysicsConfig(**cfg), rng=np.random.default_rng(12),
                         spawn_ned=(0.0, 0.0, -3.0))
    quad.run_for(2.0)
    acc = []
    for _ in range(2000):
        quad.step()
        acc.append(quad.imu().accel_body - quad.truth().specific_force_body)
    expected = math.hypot(0.05, 0.2)  # at hover thrust the vibration factor is 1
    np.testing.assert_allclose(np.std(acc, axis=0), expected, rtol=0.2)
