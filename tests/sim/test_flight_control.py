"""The stand-in autopilot's flight controller, closed loop on the JSBSim physics.

Step-response bounds: 10 deg roll, 90 % in 0.1-0.4 s, <= 20 % overshoot; position tolerances from what a PX4-like hold delivers in still air.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import LimitsConfig, VehicleConfig
from sim.flight import FlightController, QuadXMixer, force_to_thrust_norm, thrust_norm_to_force
from sim.flight.attitude import (
    attitude_from_thrust_dir,
    limit_tilt,
    quat_from_euler,
    quat_to_euler,
    tilt_angle,
)
from sim.physics import FlightControlConfig, PhysicsConfig
from sim.physics.quad import SimulatedQuad

QUIET = PhysicsConfig(gust_std_m_s=0.0, trim_bias_m_s2=[0.0, 0.0])


def airborne(seed: int = 1, physics: PhysicsConfig = QUIET, z: float = -3.0) -> SimulatedQuad:
    return SimulatedQuad(physics=physics, rng=np.random.default_rng(seed), spawn_ned=(0, 0, z))


def euler_trace(quad: SimulatedQuad, seconds: float) -> np.ndarray:
    out = []
    for _ in range(int(round(seconds / quad.dt_s))):
        out.append(quat_to_euler(tuple(quad.step().quat_wxyz)))
    return np.degrees(np.array(out))


def step_metrics(trace: np.ndarray, target: float, dt: float) -> tuple[float, float]:
    t90 = float(np.argmax(trace >= 0.9 * target)) * dt
    overshoot = max(0.0, (trace.max() - target) / target)
    return t90, overshoot


@pytest.mark.parametrize("axis", [0, 1])
def test_ten_degree_roll_and_pitch_steps(axis):
    quad = airborne()
    level = quad.true_hover_thrust()
    quad.fc.attitude_setpoint((1.0, 0.0, 0.0, 0.0), level)
    quad.run_for(1.0)
    angles = [0.0, 0.0, 0.0]
    angles[axis] = math.radians(10.0)
    # Keep the vertical thrust roughly constant through the tilt.
    quad.fc.attitude_setpoint(quat_from_euler(*angles), level / math.cos(math.radians(10)))
    trace = euler_trace(quad, 1.0)[:, axis]
    t90, overshoot = step_metrics(trace, 10.0, quad.dt_s)
    assert 0.1 <= t90 <= 0.4
    assert overshoot <= 0.20
    assert trace[-1] == pytest.approx(10.0, abs=0.3)


def test_yaw_step_converges_without_tilting():
    quad = airborne()
    quad.fc.attitude_setpoint(quat_from_euler(0, 0, math.radians(30)), quad.true_hover_thrust())
    trace = euler_trace(quad, 3.0)
    assert trace[-1, 2] == pytest.approx(30.0, abs=1.0)
    assert np.abs(trace[:, :2]).max() < 2.0


def test_body_rate_setpoint_is_tracked():
    quad = airborne()
    quad.fc.attitude_setpoint(None, quad.true_hover_thrust(), body_rates=(0.0, 0.0, 0.5),
                              ignore_attitude=True, ignore_rates=False)
    quad.run_for(1.0)
    assert quad.truth().rates_body[2] == pytest.approx(0.5, abs=0.02)


def test_tilt_limit_clamps_attitude_setpoints():
    q = quat_from_euler(math.radians(70), 0.0, math.radians(40))
    limited = limit_tilt(q, math.radians(45))
    assert math.degrees(tilt_angle(limited)) == pytest.approx(45.0, abs=1e-6)
    assert quat_to_euler(limited)[2] == pytest.approx(math.radians(40), abs=1e-6)
    same = quat_from_euler(0.1, -0.1, 1.0)
    np.testing.assert_allclose(limit_tilt(same, math.radians(45)), same)
    quad = airborne()
    quad.fc.attitude_setpoint(q, quad.true_hover_thrust())
    trace = euler_trace(quad, 0.6)
    assert np.abs(trace[:, 0]).max() < 47.0


def test_attitude_from_thrust_direction():
    q = attitude_from_thrust_dir((0.0, 0.0, -9.81), 0.7)
    np.testing.assert_allclose(quat_to_euler(q), (0.0, 0.0, 0.7), atol=1e-12)
    q = attitude_from_thrust_dir((1.0, 0.0, -1.0), 0.0)  # accelerate north: pitch down 45
    np.testing.assert_allclose(quat_to_euler(q), (0.0, -math.pi / 4, 0.0), atol=1e-12)


def test_thrust_normalization_follows_hover_semantics():
    assert thrust_norm_to_force(0.5, 1.0, 0.5) == pytest.approx(9.80665)
    assert thrust_norm_to_force(1.0, 1.0, 0.5) == pytest.approx(2 * 9.80665)
    for f in (0.0, 0.4):
        force = thrust_norm_to_force(0.37, 1.2, 0.45, f)
        assert force_to_thrust_norm(force, 1.2, 0.45, f) == pytest.approx(0.37)


def test_mixer_keeps_outputs_in_range_and_priorities():
    mixer = QuadXMixer(5.0, 0.225, 0.016, 0.0)
    # Plain collective.
    assert mixer.mix(0.5, (0.0, 0.0, 0.0)) == pytest.approx([0.5] * 4)
    # Roll torque: right motors (1, 4) lose thrust for positive roll, as r x F demands.
    u = mixer.mix(0.5, (0.1, 0.0, 0.0))
    assert u[0] < 0.5 and u[3] < 0.5 and u[1] > 0.5 and u[2] > 0.5
    # Near full thrust the roll differential survives and the collective gives way.
    u = mixer.mix(0.98, (0.2, 0.0, 0.0))
    assert max(u) <= 1.0 and min(u) >= 0.0 and mixer.saturated
    assert (u[1] - u[0]) == pytest.approx(mixer.mix(0.5, (0.2, 0.0, 0.0))[1]
                                           - mixer.mix(0.5, (0.2, 0.0, 0.0))[0])
    # Huge yaw demand is cut to what fits, roll/pitch untouched.
    base = mixer.mix(0.5, (0.05, 0.0, 0.0))
    u = mixer.mix(0.5, (0.05, 0.0, 10.0))
    assert max(u) <= 1.0 and min(u) >= 0.0
    assert (u[1] + u[2]) - (u[0] + u[3]) == pytest.approx((base[1] + base[2]) - (base[0] + base[3]))


def test_takeoff_to_three_metres_and_hold():
    quad = SimulatedQuad(rng=np.random.default_rng(2))
    assert quad.fc.landed
    assert quad.run_for(1.0).on_ground  # idle: rests on the floor
    assert np.all(quad.last_motor_commands == 0.0)
    quad.fc.position_setpoint((2.0, 1.5, -3.0), 0.0)
    quad.run_for(1.0)
    assert not quad.fc.landed
    zs = [quad.run_for(0.5).position_ned[2] for _ in range(24)]
    assert zs[-1] == pytest.approx(-3.0, abs=0.1)
    assert min(zs) > -3.3  # no big overshoot
    np.testing.assert_allclose(quad.truth().position_ned[:2], [2.0, 1.5], atol=0.1)


def test_land_detects_landed_and_spools_down():
    quad = airborne(z=-2.0)
    quad.run_for(1.0)
    quad.fc.land(0.7)
    for _ in range(100):
        quad.run_for(0.1)
        if quad.fc.landed:
            break
    assert quad.fc.landed
    assert quad.truth().on_ground
    assert abs(quad.truth().position_ned[2]) < 0.01
    quad.run_for(0.2)
    assert np.all(quad.last_motor_commands == 0.0)
    np.testing.assert_allclose(quad.truth().position_ned[:2], [0.0, 0.0], atol=0.1)


def test_velocity_setpoint_and_tilt_limit_in_auto_modes():
    quad = airborne()
    quad.fc.velocity_setpoint((1.0, -0.5, 0.0), 0.0)
    quad.run_for(4.0)
    np.testing.assert_allclose(quad.truth().velocity_ned, [1.0, -0.5, 0.0], atol=0.05)
    quad.fc.position_setpoint((50.0, 0.0, -3.0), 0.0)
    limit = LimitsConfig().max_tilt_deg
    trace = euler_trace(quad, 3.0)
    assert np.abs(trace[:, :2]).max() <= limit + 1.0


def test_position_hold_rejects_trim_bias_and_wind():
    physics = PhysicsConfig(wind_ned_m_s=[1.5, -1.0, 0.0], gust_std_m_s=0.3)
    quad = airborne(physics=physics)
    quad.run_for(15.0)
    err = quad.truth().position_ned - np.array([0.0, 0.0, -3.0])
    assert np.linalg.norm(err) < 0.15


def test_heavier_vehicle_still_takes_off_and_holds():
    quad = SimulatedQuad(physics=PhysicsConfig(mass_scale=1.4), rng=np.random.default_rng(3))
    quad.fc.position_setpoint((2.0, 1.5, -3.0), 0.0)
    quad.run_for(12.0)
    assert quad.truth().position_ned[2] == pytest.approx(-3.0, abs=0.1)
    assert quad.fc.thrust_target > 1.3 * VehicleConfig().hover_thrust


def test_idle_after_flight_drops_motors():
    quad = airborne()
    quad.fc.idle()
    u = quad.fc.update(quad.truth())
    assert u.tolist() == [0.0, 0.0, 0.0, 0.0]


def test_bad_setpoints_are_clear_errors():
    fc = FlightController(VehicleConfig(), LimitsConfig(), FlightControlConfig(), 1 / 400)
    with pytest.raises(ValueError, match="quaternion"):
        fc.attitude_setpoint((np.nan, 0, 0, 0), 0.5)
    with pytest.raises(ValueError, match="quaternion"):
        fc.attitude_setpoint((0, 0, 0, 0), 0.5)
    with pytest.raises(ValueError, match="thrust"):
        fc.attitude_setpoint((1, 0, 0, 0), float("inf"))
    with pytest.raises(ValueError, match="position"):
        fc.position_setpoint((1, 2), 0.0)
    with pytest.raises(ValueError, match="descent"):
        fc.land(-1.0)
    with pytest.raises(ValueError, match="dt_s"):
        FlightController(VehicleConfig(), LimitsConfig(), FlightControlConfig(), 0.0)


def test_armed_idle_spins_motors_but_stays_on_the_floor():
    quad = SimulatedQuad(rng=np.random.default_rng(4))
    quad.fc.armed_idle()
    truth = quad.run_for(1.0)
    assert truth.on_ground and quad.fc.landed
    np.testing.assert_allclose(quad.last_motor_commands, FlightControlConfig().idle_motor_command)


def test_hover_parameter_change_is_absorbed_by_the_outer_loop():
    quad = airborne()
    quad.run_for(2.0)
    quad.fc.set_hover_thrust(0.6)  # a wrong MPC_THR_HOVER: hold still converges
    quad.run_for(10.0)
    assert quad.truth().position_ned[2] == pytest.approx(-3.0, abs=0.1)
    with pytest.raises(ValueError, match="hover thrust"):
        quad.fc.set_hover_thrust(1.5)


# ------------------------------------------------------------------ properties of the pure parts

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from sim.flight.attitude import body_z_in_ned, quat_normalize  # noqa: E402
from sim.physics.multicopter import MOTOR_DIRECTIONS  # noqa: E402

finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 1.0), finite, finite, finite)
def test_mixer_outputs_in_range_and_exact_when_unsaturated(collective, tx, ty, tz):
    f_max, arm, k = 5.0, 0.225, 0.016
    mixer = QuadXMixer(f_max, arm, k, 0.0)
    torque = (0.5 * tx, 0.5 * ty, 0.05 * tz)
    u = mixer.mix(collective, torque)
    assert all(0.0 <= v <= 1.0 for v in u)
    if not mixer.saturated:
        d = arm / math.sqrt(2)
        forces = [f_max * v for v in u]
        roll = sum(-sy * d * f for (sx, sy, s), f in zip(MOTOR_DIRECTIONS, forces, strict=True))
        pitch = sum(sx * d * f for (sx, sy, s), f in zip(MOTOR_DIRECTIONS, forces, strict=True))
        yaw = sum(s * k * f for (sx, sy, s), f in zip(MOTOR_DIRECTIONS, forces, strict=True))
        np.testing.assert_allclose((roll, pitch, yaw), torque, atol=1e-9)
        assert sum(u) / 4 == pytest.approx(collective, abs=1e-9)


quats = st.tuples(finite, finite, finite, finite).filter(
    lambda q: sum(v * v for v in q) > 0.01).map(quat_normalize)


@settings(max_examples=200, deadline=None)
@given(quats, st.floats(0.05, 1.5))
def test_limit_tilt_bounds_tilt_and_keeps_heading(q, max_tilt):
    limited = limit_tilt(q, max_tilt)
    assert tilt_angle(limited) <= max_tilt + 1e-9
    if tilt_angle(q) <= max_tilt:
        np.testing.assert_allclose(limited, q, atol=1e-12)
    else:
        # Heading = direction of the body x axis seen from above; kept unless x is vertical.
        def heading(qq):
            w, x, y, z = qq
            return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))

        w, x, y, z = q
        x_horizontal = math.hypot(1 - 2 * (y * y + z * z), 2 * (x * y + w * z))
        diff = (heading(limited) - heading(q) + math.pi) % (2 * math.pi) - math.pi
        assert abs(diff) < 1e-6 or x_horizontal < 0.05
        # The tilt keeps its direction (body z seen from above).
        zq, zl = body_z_in_ned(q), body_z_in_ned(limited)
        if math.hypot(zq[0], zq[1]) > 0.05:
            cross = zq[0] * zl[1] - zq[1] * zl[0]
            assert abs(cross) < 1e-6 and zq[0] * zl[0] + zq[1] * zl[1] > 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-20, -0.5), st.floats(-3.1, 3.1))
def test_attitude_from_thrust_dir_points_body_z_against_thrust(fx, fy, fz, yaw):
    q = attitude_from_thrust_dir((fx, fy, fz), yaw)
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    np.testing.assert_allclose(body_z_in_ned(q), (-fx / n, -fy / n, -fz / n), atol=1e-9)


def test_other_airframe_from_config_flies():
    vehicle = VehicleConfig(mass_kg=2.0, inertia_kg_m2=[0.03, 0.03, 0.05], hover_thrust=0.4,
                            arm_length_m=0.3, motor_time_constant_ms=45.0)
    quad = SimulatedQuad(vehicle=vehicle, physics=QUIET, rng=np.random.default_rng(5))
    assert quad.body.mass_kg == pytest.approx(2.0)
    assert quad.true_hover_thrust() == pytest.approx(0.4, rel=0.02)
    quad.fc.position_setpoint((2.0, 1.5, -2.0), 0.5)
    truth = quad.run_for(10.0)
    np.testing.assert_allclose(truth.position_ned, [2.0, 1.5, -2.0], atol=0.1)
    assert quat_to_euler(tuple(truth.quat_wxyz))[2] == pytest.approx(0.5, abs=0.02)


def test_attitude_has_priority_over_thrust_at_full_throttle():
    quad = airborne()
    quad.fc.attitude_setpoint(quat_from_euler(math.radians(20), 0, 0), 1.0)
    trace = euler_trace(quad, 0.6)
    assert trace[-1, 0] == pytest.approx(20.0, abs=1.0)  # roll tracked although saturated


def test_repeated_attitude_setpoint_reapplies_after_an_auto_mode():
    quad = airborne()
    q1 = quat_from_euler(math.radians(5), 0.0, 0.0)
    quad.fc.attitude_setpoint(q1, 0.5)
    np.testing.assert_allclose(quad.fc.q_target, q1)
    quad.fc.position_setpoint((0.0, 0.0, -3.0), 1.0)
    quad.run(4)  # the outer loop writes its own attitude target
    assert not np.allclose(quad.fc.q_target, q1)
    quad.fc.attitude_setpoint(q1, 0.5)
    np.testing.assert_allclose(quad.fc.q_target, q1)
