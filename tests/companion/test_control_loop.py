"""The control loop alone: attitude interpolation, frames, held thrust vector, faults, and a
closed loop on a point mass with attitude lag, motor lag and rotor drag (simulated time)."""

from __future__ import annotations

import math
import pickle
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR
from companion.core.actuation import (
    GRAVITY,
    quaternion_to_rotation,
    rotation_to_quaternion,
    thrust_to_newtons,
    yaw_of,
)
from companion.core.attitude_history import (
    AttitudeHistory,
    add_sample,
    attitude_at,
    latest_attitude,
)
from companion.core.faults import FaultKind
from companion.core.features import true_rays_body
from companion.core.input_gain import InputGainParams
from companion.core.quaternion import quat_from_euler
from companion.core.servo import Engage, FrameInput, SetpointMode, SetpointTick
from companion.service.config import load_companion_config
from companion.service.control_loop import AttitudeBuffer, ControlLoop, LoopSettings, servo_task
from companion.service.state_machine import SetpointKind

CFG = load_companion_config(CONFIG_DIR / "companion_default.toml")
PTS = CFG.targets.points_inertial()


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def test_attitude_buffer_interpolates_and_extrapolates_briefly():
    buf = AttitudeBuffer()
    assert buf.add(0.00, yaw_quat(0.0), [0, 0, 1.0])
    assert buf.add(0.01, yaw_quat(0.01), [0, 0, 1.0])
    assert not buf.add(0.01, yaw_quat(0.5), [0, 0, 0])  # not increasing: refused
    assert not buf.add(0.02, [np.nan, 0, 0, 1], [0, 0, 0])  # not finite: refused
    R, om = buf.at(0.005)
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(0.005, abs=1e-9)
    R, _ = buf.at(0.03)  # 20 ms past the newest: integrated with the body rate
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(0.03, abs=1e-9)
    assert buf.at(0.2) is None and buf.at(-1.0) is None


def _loop(**changes) -> ControlLoop:
    # These tests exercise the paper's law and its estimators on the fixed goal q*, without
    # integral action; the approach reference and the integral (on in the default profile)
    # have their own tests (tests/core/test_reference.py,
    # tests/core/test_servo.py).
    changes = {"approach": None, "rhohat_from_plan": False, "integral": None, **changes}
    settings = replace(LoopSettings.from_config(CFG), **changes)
    loop = ControlLoop(settings)
    for i in range(50):
        loop.on_attitude(i * 0.01, [1, 0, 0, 0], [0, 0, 0])
    return loop


def test_neutral_setpoints_on_ground_and_in_air():
    loop = _loop()
    cmd = loop.tick(0.1, SetpointKind.NEUTRAL, landed=True)
    assert cmd.thrust == 0.0
    loop = _loop()
    cmd = loop.tick(0.1, SetpointKind.NEUTRAL, landed=False)
    assert cmd.thrust == pytest.approx(loop.hover_thrust)
    assert loop.tick(0.12, SetpointKind.NONE, landed=False) is None


def test_between_frames_the_thrust_vector_is_held_and_dhat_integrates():
    loop = _loop()
    loop.engage(0.4)
    p0 = np.array([0.5, 0.2, -2.0])
    loop.on_frame(0.40, true_rays_body(PTS, p0, np.eye(3)), True, engaged=True)
    # Second frame 40 ms later, moving down at 0.5 m/s: W has a depth component.
    p1 = p0 + np.array([0, 0, 0.02])
    loop.on_frame(0.44, true_rays_body(PTS, p1, np.eye(3)), True, engaged=True)
    held = loop.state.held_thrust_ned.copy()
    dhat0 = loop.adaptive.dhat
    cmds = [loop.tick(0.44 + 0.02 * k, SetpointKind.CONTROL, landed=False) for k in range(1, 30)]
    np.testing.assert_allclose(loop.state.held_thrust_ned, held)
    np.testing.assert_allclose(cmds[-1].q_wxyz, cmds[-2].q_wxyz, atol=1e-12)  # settled on it
    assert loop.adaptive.dhat != pytest.approx(dhat0, rel=1e-6)
    # Moving down (towards the floor) shrinks the depth: dhat' = -dhat <eta, W> < 0.
    assert loop.adaptive.dhat < dhat0


def test_faults_become_servo_faults_not_nans():
    loop = _loop()
    loop.engage(0.4)
    loop.on_frame(0.40, np.array([[np.nan, 0, 1]] * 4), True, engaged=True)
    fault = loop.take_fault()
    assert fault.kind == FaultKind.NON_FINITE_RAYS and "non-finite" in fault.text
    collinear = true_rays_body(np.array([[0, -0.25, 0], [0, 0, 0], [0, 0.25, 0], [0, 0.1, 0]]),
                               np.array([0, 0, -2.0]), np.eye(3))
    loop.on_frame(0.44, collinear, True, engaged=True)
    fault = loop.take_fault()
    assert fault.kind == FaultKind.Q_SINGULAR and "singular" in fault.text
    far = _loop(q_min_eigenvalue=1e-2)
    far.engage(0.4)
    far.on_frame(0.40, true_rays_body(PTS, np.array([0, 0, -12.0]), np.eye(3)), True, engaged=True)
    fault = far.take_fault()
    assert fault.kind == FaultKind.Q_SINGULAR and "singular" in fault.text
    ok = _loop()  # the default threshold admits the paper's ~12 m
    ok.engage(0.4)
    ok.on_frame(0.40, true_rays_body(PTS, np.array([0, 0, -12.0]), np.eye(3)), True, engaged=True)
    assert ok.take_fault() is None
    missing = _loop()
    missing.on_frame(0.40, None, False, engaged=True)
    assert not missing.targets_visible


def fly(heavier: float, estimator: bool, seconds: float = 30.0, accel_bias: float = 0.0,
        ground_s: float = 0.0, trim=(0.0, 0.0), trim_compensation: bool = False,
        dhat0_m: float | None = None, input_gain: bool = False):
    """Point mass from the paper's start (2, 1.5, -3); the motors hover 1 kg at 0.5, the
    vehicle weighs `heavier` kg; attitude tracks with a 50 ms lag, motors 30 ms, drag 0.25/s;
    ideal 25 Hz camera, 100 Hz attitude/IMU, 50 Hz setpoints. The fixed goal q* (the
    paper's), as in `_loop`."""
    # the paper's law with the hover estimate alone: no approach, integral or observer
    settings = replace(LoopSettings.from_config(CFG), approach=None, rhohat_from_plan=False,
                       integral=None, disturbance=None)
    if not estimator:
        settings = replace(settings, hover_estimator=None)
    settings = replace(settings, trim_compensation=trim_compensation)
    if dhat0_m is not None:
        settings = replace(settings, dhat0_m=dhat0_m)
    settings = replace(settings, input_gain=InputGainParams() if input_gain else None)
    loop = ControlLoop(settings)
    trim_body = np.array([trim[0], trim[1], 0.0])
    p, v, q = np.array([2.0, 1.5, -3.0]), np.zeros(3), np.array([1.0, 0, 0, 0])
    applied, dt = 0.5, 0.0025
    loop.on_attitude(0.0, q, np.zeros(3))
    for k in range(int(ground_s * 100)):  # resting on the floor, disarmed: -g along body z
        loop.on_imu(-ground_s + 0.01 * k, -GRAVITY + accel_bias, airborne=False, engaged=False,
                    on_ground_idle=True)
    loop.engage(0.0)
    cmd = None
    for i in range(int(seconds / dt)):
        t = i * dt
        R = quaternion_to_rotation(q)
        if i % 4 == 0:
            loop.on_attitude(t, q, np.zeros(3))
        if i % 16 == 0:
            loop.on_frame(t, true_rays_body(PTS, p, R), True, engaged=True)
        if i % 8 == 0:
            cmd = loop.tick(t, SetpointKind.CONTROL, landed=False)
            assert loop.fault is None
        qd = cmd.q_wxyz if cmd.q_wxyz @ q >= 0 else -cmd.q_wxyz
        q = q + (qd - q) * (1 - math.exp(-dt / 0.05))  # first-order attitude response
        q /= np.linalg.norm(q)
        applied += (cmd.thrust - applied) * (1 - math.exp(-dt / 0.03))
        thrust_acc = thrust_to_newtons(applied, 1.0, 0.5) / heavier
        # the thrust axis tilted against body z by the trim (scales with thrust)
        specific = -thrust_acc * R[:, 2] + R @ trim_body * (thrust_acc / GRAVITY) - 0.25 * v
        v = v + (specific + GRAVITY * np.array([0, 0, 1.0])) * dt
        p = p + v * dt
        if i % 4 == 0:
            f_body = R.T @ specific
            loop.on_imu(t, float(f_body[2]) + accel_bias, airborne=True, engaged=True,
                        specific_force_xy=(float(f_body[0]), float(f_body[1])),
                        vertical_speed_m_s=float(v[2]))
    return p, loop


def test_heavier_vehicle_converges_with_the_hover_estimate():
    p, loop = fly(1.15, estimator=True)
    assert np.linalg.norm(p - np.array([0, 0, -1.0])) < 0.05  # the "converged" criterion
    assert loop.hover_thrust == pytest.approx(0.575, rel=0.01)


def test_heavier_vehicle_sinks_without_the_hover_estimate():
    # The paper's law has no integral action: a 15 % hover error is a constant force error.
    p, _ = fly(1.15, estimator=False)
    assert np.linalg.norm(p - np.array([0, 0, -1.0])) > 0.2


def test_rotation_helpers_agree():
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        q2 = rotation_to_quaternion(quaternion_to_rotation(q))
        assert abs(abs(q2 @ q) - 1.0) < 1e-12


def test_accelerometer_bias_is_calibrated_on_the_ground():
    # A 0.05 m/s^2 z bias would shift the hover estimate by 0.5 % (bias / g).
    _, biased = fly(1.0, estimator=True, seconds=30.0, accel_bias=0.05)
    p, loop = fly(1.0, estimator=True, seconds=30.0, accel_bias=0.05, ground_s=1.0)
    assert loop.accel_bias_z == pytest.approx(0.05, abs=1e-9)
    print(f"hover estimate with a 0.05 m/s^2 bias: {biased.hover_thrust:.5f} uncalibrated, "
          f"{loop.hover_thrust:.5f} calibrated (true 0.5)")
    assert biased.hover_thrust > 0.5 * (1 + 0.02 / GRAVITY)  # visibly biased without it
    assert loop.hover_thrust == pytest.approx(0.5, rel=5e-4)


def test_trim_compensation_removes_the_trim_offset():
    # The stand-in's default trim: 0.015 / -0.012 m/s^2 of sideways thrust in level hover.
    trim = (0.015, -0.012)
    p_off, _ = fly(1.0, estimator=True, seconds=40.0, trim=trim)
    p_on, loop = fly(1.0, estimator=True, seconds=40.0, trim=trim, trim_compensation=True)
    # The trim's own effect, measured against the same flight without trim (what is left at
    # 40 s without any trim is not the compensation's business).
    goal, _ = fly(1.0, estimator=True, seconds=40.0, trim_compensation=True)
    off, on = np.linalg.norm(p_off - goal), np.linalg.norm(p_on - goal)
    print(f"final error with a trim bias: {off * 100:.2f} cm without, {on * 100:.2f} cm with "
          f"compensation (trim estimate {np.round(loop.trim_xy, 4).tolist()})")
    np.testing.assert_allclose(loop.trim_xy, trim, atol=2e-3)
    assert on < 0.3 * off


def _saturating_flight(freeze: bool) -> ControlLoop:
    """Far off-axis and close: the law demands a climb beyond the thrust limit, held for
    many ticks (the ticks between frames re-derive the command from the clipped vector)."""
    loop = _loop(freeze_adaptation_when_saturated=freeze)
    loop.engage(0.4)
    p0 = np.array([2.0, 1.5, -3.0])
    loop.on_frame(0.40, true_rays_body(PTS, p0, np.eye(3)), True, engaged=True)
    loop.on_frame(0.44, true_rays_body(PTS, p0 + [0.0, 0.0, 0.02], np.eye(3)), True,
                  engaged=True)
    assert loop.latest.command.saturated  # the premise: the demand is beyond the limits
    for k in range(1, 40):
        cmd = loop.tick(0.44 + 0.02 * k, SetpointKind.CONTROL, landed=False)
    assert not cmd.rate_limited  # settled on the held vector: only the frame says saturated
    return loop


def test_rhohat_is_frozen_while_the_frame_command_is_saturated():
    """docs/GAINS.md §6.3 extension: no rhohat wind-up while the demand sits on a limit,
    even on ticks whose re-derived command is no longer rate limited; dhat still adapts."""
    frozen = _saturating_flight(freeze=True)
    assert frozen.adaptive.rhohat == frozen.s.rhohat0
    assert frozen.adaptive.dhat != pytest.approx(frozen.s.dhat0_m, rel=1e-6)
    free = _saturating_flight(freeze=False)
    assert free.adaptive.rhohat != pytest.approx(free.s.rhohat0, rel=1e-6)


@pytest.mark.parametrize("dhat0_m", [0.75, 12.0])  # a = dhat/d = 1/4 and 4 at d = 3 m
def test_input_gain_identified_and_rhohat_set_to_its_inverse(dhat0_m):
    """Extension (docs/GAINS.md 4a): the IMU and the flow give a = dhat/d during the first
    climb; rhohat = 1/a restores the loop gain, and the flight converges."""
    p, loop = fly(1.0, estimator=True, dhat0_m=dhat0_m, input_gain=True)
    a = dhat0_m / 3.0
    assert loop.input_gain_applied == pytest.approx(a, rel=0.1)
    assert loop.adaptive.rhohat * a == pytest.approx(1.0, rel=0.15)  # g = a rhohat ~ 1
    assert np.linalg.norm(p - np.array([0, 0, -1.0])) < 0.05


def test_without_the_identification_rhohat_keeps_the_guess_error():
    _, loop = fly(1.0, estimator=True, dhat0_m=12.0, seconds=5.0)
    assert loop.input_gain_applied is None
    assert loop.adaptive.rhohat > 0.9  # g stays ~4: the paper's update does not find 1/a


def test_imu_samples_are_paired_with_the_thrust_in_effect_when_measured():
    """The hover estimator compares each IMU sample with the thrust the vehicle flew then.
    Behind a pipelined lockstep stand-in a setpoint is flown one tick after its stamp
    (actuation_delay_s): pairing the sample with the last command sent instead biased the
    hover estimate by ~3 % in the full-thrust climb (measured in the demo flight)."""
    loop = _loop()
    loop.attitude.add(0.0, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    loop.tick(1.00, SetpointKind.NEUTRAL, landed=False)
    first = loop.last_command.thrust
    assert loop.thrust_in_effect(1.00) is None  # nothing flown before the first setpoint
    assert loop.thrust_in_effect(1.01) == pytest.approx(first)
    loop.actuation_delay_s = 0.02
    loop.tick(1.02, SetpointKind.NONE, landed=False)  # no setpoint: nothing to pair with
    assert loop.thrust_in_effect(1.03) == pytest.approx(first)  # still flying the first
    assert loop.thrust_in_effect(1.05) is None


def test_hover_thrust_is_learnt_while_the_autopilot_flies_our_neutral_setpoint():
    """In the control mode before engaging, the neutral setpoint holds the hover value: a
    vehicle lighter than it assumes climbs until engaged (a second, until the HEARTBEAT
    shows OFFBOARD). The estimate is refined there too, never while the autopilot flies its
    own thrust (another mode)."""
    def hover_after(flying_our_setpoints: bool) -> float:
        loop = _loop()
        loop.attitude.add(0.0, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        start = loop.hover_thrust
        t = 0.0
        for _ in range(100):  # 1 s at 100 Hz, accelerating upward at 1.7 m/s^2
            t += 0.01
            loop.tick(t, SetpointKind.NEUTRAL, landed=False)
            loop.on_imu(t, -(9.80665 + 1.7), airborne=True, engaged=False,
                        flying_our_setpoints=flying_our_setpoints)
        return loop.hover_thrust - start

    assert hover_after(False) == 0.0
    # more thrust than hover makes the vehicle climb: the hover value comes down
    assert hover_after(True) < -0.02


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-2.0, 2.0), y=st.floats(-2.0, 2.0), z=st.floats(-4.0, -0.8),
       v=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       yaw_rate=st.floats(-0.5, 0.5))
def test_the_loop_is_the_servo_task_s_pure_steps(x, y, z, v, yaw_rate):
    """The stateful loop adds nothing to the servo's numbers: the same frames, attitudes and
    ticks through `ServoTask.step` give bit-identical commands."""
    settings_ = replace(LoopSettings.from_config(CFG), hover_estimator=None)
    loop, task = ControlLoop(settings_), servo_task(settings_)
    hist, hover_u = AttitudeHistory(), settings_.hover_thrust
    loop.engage(0.0)
    state, _ = task.step(task.initial_state(), Engage(0.0, 0.0))
    for i in range(60):  # 0.6 s: attitude at 100 Hz, frames at 25 Hz, ticks at 50 Hz
        t = 0.01 * i
        q = quat_from_euler(0.02, -0.01, yaw_rate * t)
        loop.on_attitude(t, q, [0.0, 0.0, yaw_rate])
        hist, _ = add_sample(hist, t, q, [0.0, 0.0, yaw_rate])
        if i % 4 == 0:
            pos = np.array([x, y, z]) + np.array(v) * t
            R, omega = attitude_at(hist, t)
            rays = true_rays_body(PTS, pos, R)
            rec = loop.on_frame(t, rays, True, engaged=True)
            state, out = task.step(state, FrameInput(t, rays, R, omega, True, hover_u))
            assert pickle.dumps(rec) == pickle.dumps(out.record)  # bit for bit
        if i % 2 == 0:
            cmd = loop.tick(t, SetpointKind.CONTROL, landed=False)
            yaw = yaw_of(latest_attitude(hist)[0])
            state, out = task.step(state, SetpointTick(t, SetpointMode.CONTROL, False, hover_u, yaw))
            np.testing.assert_array_equal(cmd.q_wxyz, out.command.q_wxyz)
            assert cmd.thrust == out.command.thrust
    assert loop.adaptive == state.adaptive


def test_the_field_border_of_the_default_camera_is_where_its_image_ends():
    """A pixel on the inset border has no room left; the long side has more room than the
    inscribed cone (the approach plan's visibility bound, docs/SHAPING.md 2)."""
    import math

    from companion.config import CONFIG_DIR, load_control
    from companion.core.camera_model import CameraModel
    from companion.service.control_loop import (
        FIELD_BORDER_INSET_PX,
        _field_border,
        _inscribed_field,
    )

    cfg = load_control(CONFIG_DIR / "companion_default.toml")
    border = _field_border(cfg.camera)
    camera = CameraModel.from_config(cfg.camera)
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    inset = FIELD_BORDER_INSET_PX
    edge_pixels = np.array([[camera.width - 1 - inset, cy], [cx, inset], [cx + 100.0, inset],
                            [inset, camera.height - 1 - inset]])
    for ray in camera.pixels_to_rays_body(edge_pixels):
        # interpolated between azimuths: at most a little short of the border (conservative)
        room = border.room_rad(ray[None, :])
        assert -math.radians(0.5) <= room <= math.radians(0.05)
    half, _ = _inscribed_field(cfg.camera)
    assert max(border.angles_rad) > half + math.radians(15)  # the corners and the long side
    assert min(border.angles_rad) > half - math.radians(5)  # the short side, less the inset
