"""The frame-to-setpoint speed work changes no result: the widened HSV conversion gives the
same values, the tick after a frame sends what re-deriving the held thrust vector gives, the
latest attitude follows new samples; and `bench_frame_to_setpoint` runs the service's path
(figures printed by `ibvs bench`, never asserted here)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from companion.config import CONFIG_DIR
from companion.core.actuation import rate_limit, thrust_vector_to_attitude
from companion.core.features import true_rays_body
from companion.service.config import load_companion_config
from companion.service.control_loop import AttitudeBuffer, ControlLoop, LoopSettings
from companion.service.state_machine import SetpointKind
from companion.vision.detector import hsv_of_window

CFG = load_companion_config(CONFIG_DIR / "companion_default.toml")


@pytest.mark.parametrize("rect", [(0, 0, 25, 25), (300, 200, 341, 241), (620, 455, 640, 480),
                                  (10, 10, 80, 40), (0, 100, 63, 130), (600, 0, 640, 7)])
def test_widened_hsv_window_has_the_values_of_a_plain_conversion(rect):
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    x0, y0, x1, y1 = rect
    got = hsv_of_window(frame, x0, y0, x1, y1)
    want = cv2.cvtColor(np.ascontiguousarray(frame[y0:y1, x0:x1]), cv2.COLOR_BGR2HSV_FULL)
    assert got.shape == want.shape and np.array_equal(got, want)


def test_narrow_image_is_converted_as_it_is():
    frame = np.full((40, 30, 3), 128, np.uint8)
    assert hsv_of_window(frame, 2, 3, 20, 30).shape == (27, 18, 3)


def _engaged_loop(hover_estimator: bool) -> ControlLoop:
    cfg = CFG
    if not hover_estimator:
        svc = cfg.service.model_copy(update={
            "hover_estimator": cfg.service.hover_estimator.model_copy(update={"enabled": False})})
        cfg = cfg.model_copy(update={"service": svc})
    loop = ControlLoop(LoopSettings.from_config(cfg))
    for k in range(30):
        loop.on_attitude(k * 0.01, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    loop.engage(0.0)
    return loop


@pytest.mark.parametrize("offset", [(0.02, -0.01, -1.2), (0.6, 0.4, -2.5), (3.0, -2.0, -1.0)])
def test_tick_after_a_frame_sends_the_re_derived_command(offset):
    """Near the goal (unsaturated: reused) and far off (saturated: re-derived) alike."""
    loop = _engaged_loop(hover_estimator=False)
    pts = CFG.targets.points_inertial()
    last_tick = None
    for k, t in enumerate((0.10, 0.14, 0.18)):
        pos = np.array(offset) + np.array([0.01 * k, 0.0, 0.0])
        rec = loop.on_frame(t, true_rays_body(pts, pos, np.eye(3)), True, engaged=True)
        assert rec is not None and rec.command is not None
        before, t_tick = loop.last_command, t + 0.001
        cmd = loop.tick(t_tick, SetpointKind.CONTROL, landed=False)
        derived = thrust_vector_to_attitude(rec.command.thrust_ned, loop.yaw_ref,
                                            loop.s.mass_kg, loop.hover_thrust, loop.s.limits)
        dt = 0.0 if last_tick is None else t_tick - last_tick
        last_tick = t_tick
        expected = rate_limit(before, derived, dt, loop.s.mass_kg, loop.hover_thrust,
                              loop.s.limits)
        np.testing.assert_array_equal(cmd.q_wxyz, expected.q_wxyz)
        assert cmd.thrust == expected.thrust and cmd.saturated == expected.saturated
        assert cmd.rate_limited == expected.rate_limited


def test_latest_attitude_follows_new_samples():
    buf = AttitudeBuffer()
    assert buf.latest() is None
    buf.add(0.0, [1.0, 0.0, 0.0, 0.0], [0, 0, 0])
    R0, _ = buf.latest()
    yaw = 0.3
    buf.add(0.01, [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)], [0, 0, 0])
    R1, _ = buf.latest()
    assert np.allclose(R0, np.eye(3))
    assert math.atan2(R1[1, 0], R1[0, 0]) == pytest.approx(yaw, abs=1e-12)
    buf.clear()
    assert buf.latest() is None


def test_bench_frame_to_setpoint_drives_the_service_path():
    from companion.service.bench import bench_frame_to_setpoint

    figures = bench_frame_to_setpoint(n_frames=20, repeats=1)
    assert set(figures) == {"640x480", "1280x720"}
    for size in figures.values():
        assert size["frames"] == 20 and size["setpoints_sent"] == 20
        assert size["all_targets_found"] == 20  # realistic frames: every target is seen
        assert size["wire_bytes"] > 0  # SET_ATTITUDE_TARGET packed by the real link
        assert size["median_ms"] > 0 and size["p99_ms"] >= size["median_ms"]
