"""The stand-in's speed work keeps its output: the renderer's one-pass noise, disc-box
repaint and floor cull give the very frames of the plain algorithm (floor copy, paint every
disc, two saturating noise adds over the whole frame), and the flight code's float paths give
the same numbers as the straightforward formulas."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.config import TargetsConfig, validate
from sim.camera.disc_outlines import DiscOutlines
from sim.camera.renderer import _NOISE_BANK_EXTRA, CameraRenderer
from sim.rotations import quat_to_matrix


def _fresh_projection(r: CameraRenderer, position, R):
    """Every disc projected by a newly built projection of the renderer's lens and discs."""
    p = r.projector
    return DiscOutlines(r.lens, p.centers_ned, p.radii_m, p.names, tol_px=p.tol_px).project(
        position, R)


def _reference_frame(r: CameraRenderer, rng: np.random.Generator, position, quat) -> np.ndarray:
    """The plain algorithm, every pass over the whole frame (what the renderer must equal)."""
    projections = _fresh_projection(r, position, quat_to_matrix(quat))
    frame = r.floor_image.copy()
    for i, proj in enumerate(projections):
        if proj.visible:
            box = r._disc_box(proj.visible_px)
            if box is not None:
                r._paint_disc(frame, proj.visible_px, r.disc_colour_image(i), box)
    if r._noise_pos is not None:
        offset = int(rng.integers(0, _NOISE_BANK_EXTRA))
        end = offset + frame.size
        cv2.add(frame, r._noise_pos[offset:end].reshape(frame.shape), dst=frame)
        cv2.subtract(frame, r._noise_neg[offset:end].reshape(frame.shape), dst=frame)
    return frame, projections


def _poses(n: int, seed: int = 7):
    g = np.random.default_rng(seed)
    yield np.array([2.0, 1.5, 0.001]), np.array([1.0, 0.0, 0.0, 0.0])  # on the floor
    yield np.array([2.0, 1.5, -3.0]), np.array([1.0, 0.0, 0.0, 0.0])  # hovering
    for _ in range(n):
        position = np.array([g.uniform(-2, 2), g.uniform(-2, 2), -g.uniform(0.02, 4.0)])
        x, y, z, w = Rotation.from_rotvec(g.normal(0.0, 0.4, 3)).as_quat()
        yield position, np.array([w, x, y, z])
        yield np.array([position[0], position[1], 0.001]), np.array([1.0, 0.0, 0.0, 0.0])


def _check_equal(renderer: CameraRenderer, seed: int, n: int = 30) -> int:
    ref_rng = np.random.default_rng(seed)
    renderer.rng = np.random.default_rng(seed)
    seen = 0
    for position, quat in _poses(n):
        frame = renderer.render(position, quat)
        want, projections = _reference_frame(renderer, ref_rng, position, quat)
        assert np.array_equal(frame, want), (position, quat)
        for got, ref in zip(renderer.last_projections, projections, strict=True):
            assert got.visible == ref.visible and np.array_equal(got.visible_px, ref.visible_px)
            assert np.array_equal(got.outline_px, ref.outline_px)
            # made on demand when the frame needed only the outlines: the same numbers
            assert (got.area_px, got.full_area_px) == (ref.area_px, ref.full_area_px)
            assert np.array_equal(got.centroid_px, ref.centroid_px)
        seen += sum(p.visible for p in projections)
    return seen


@pytest.mark.parametrize("noise_std", [2.0, 0.0, 6.0])
def test_frames_equal_the_plain_algorithm(camera_cfg, targets, noise_std):
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(1), noise_std)
    assert (renderer._floor_low is not None) == (noise_std > 0)  # the one-pass path is tested
    assert _check_equal(renderer, seed=3) > 40


def test_saturating_colours_and_overlapping_discs_equal_the_plain_algorithm(camera_cfg):
    """White and black discs saturate under noise; two discs overlapping share a box."""
    blobs = [
        {"name": "white", "x_m": 0.0, "y_m": 0.0, "radius_m": 0.08, "rgb": [255, 255, 255]},
        {"name": "black", "x_m": 0.1, "y_m": 0.0, "radius_m": 0.08, "rgb": [0, 0, 0]},
        {"name": "red", "x_m": 0.05, "y_m": 0.09, "radius_m": 0.06, "rgb": [255, 0, 0]},
    ]
    targets = validate(TargetsConfig, {"pattern_yaw_deg": 0.0, "blobs": blobs})
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(2), 4.0)
    assert _check_equal(renderer, seed=5) > 20


def test_bright_floor_takes_the_general_path_and_still_matches(camera_cfg, targets):
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(4), 3.0,
                              floor_bgr=(250, 250, 250))
    assert renderer._floor_low is None  # floor + noise would saturate: two full passes
    assert _check_equal(renderer, seed=6, n=10) > 10


def test_floor_cull_reports_what_the_projection_reports(camera_cfg, targets):
    renderer = CameraRenderer(camera_cfg, targets, np.random.default_rng(0), 0.0)
    culled = 0
    for position, quat in _poses(40, seed=11):
        R = quat_to_matrix(quat)
        if renderer._all_outside_field(position, R):
            culled += 1
            for proj in _fresh_projection(renderer, position, R):
                assert len(proj.outline_px) == 0 and not proj.visible
    assert culled >= 30  # every pose on the floor is culled
    assert not renderer._all_outside_field([math.nan, 0.0, -1.0], np.eye(3))


# ------------------------------------------------------------------ flight and physics floats


def test_attitude_error_rates_equal_the_quaternion_formula():
    from companion.core.quaternion import quat_conj, quat_mul
    from sim.flight.attitude import attitude_error_rates

    def reference(q, q_sp, k_rp, k_yaw, m_rp, m_yaw):
        e = quat_mul(quat_conj(q), q_sp)
        s = 2.0 if e[0] >= 0 else -2.0
        return (max(-m_rp, min(m_rp, k_rp * s * e[1])), max(-m_rp, min(m_rp, k_rp * s * e[2])),
                max(-m_yaw, min(m_yaw, k_yaw * s * e[3])))

    g = np.random.default_rng(0)
    for _ in range(2000):
        args = (tuple(g.normal(size=4).tolist()), tuple(g.normal(size=4).tolist()),
                float(g.uniform(0, 10)), float(g.uniform(0, 5)), float(g.uniform(0.1, 3)),
                float(g.uniform(0.1, 2)))
        assert attitude_error_rates(*args) == reference(*args)
    nan_q = (math.nan, 0.0, 0.0, 0.0)
    assert attitude_error_rates(nan_q, (1.0, 0, 0, 0), 1, 1, 1, 1) == reference(
        nan_q, (1.0, 0, 0, 0), 1, 1, 1, 1)


def test_rate_controller_equals_the_per_axis_loop():
    from sim.flight.attitude import RateController

    kp, ki, kd, lim, dt = (0.15, 0.15, 0.2), (0.2, 0.2, 0.1), (0.003, 0.003, 0.0), 0.3, 0.0025
    ctl = RateController(kp, ki, kd, lim, dt)
    integral, prev = [0.0, 0.0, 0.0], None
    g = np.random.default_rng(1)
    for step in range(500):
        sp, rate = tuple(g.normal(size=3).tolist()), tuple(g.normal(size=3).tolist())
        integrate = step % 7 != 0
        p = prev if prev is not None else rate
        prev = rate
        want = []
        for i in range(3):
            err = sp[i] - rate[i]
            if integrate:
                integral[i] = min(lim, max(-lim, integral[i] + ki[i] * err * dt))
            want.append(kp[i] * err + integral[i] - kd[i] * (rate[i] - p[i]) / dt)
        assert ctl.update(sp, rate, integrate) == tuple(want)


def test_mixer_inverse_curve_equals_the_motor_curve():
    from sim.flight.mixer import QuadXMixer
    from sim.physics.motor_curve import command_for_relative_thrust as inverse_thrust_curve
    from sim.physics.motor_curve import relative_thrust as thrust_curve

    curved = QuadXMixer(4.0, 0.17, 0.016, 0.4)
    linear = QuadXMixer(4.0, 0.17, 0.016, 0.0)
    g = np.random.default_rng(2)
    for _ in range(500):
        c = float(g.uniform(0, 1))
        torque = tuple(g.normal(0, 0.05, 3).tolist())
        rel = linear.mix(c, torque)
        assert curved.mix(c, torque) == [inverse_thrust_curve(r, 0.4) for r in rel]
        for u, r in zip(curved.mix(c, torque), rel, strict=True):
            assert thrust_curve(u, 0.4) == pytest.approx(r, abs=1e-12)


def test_truth_state_fast_and_plain_constructors_agree():
    from sim.physics.state import TRUTH_COLUMNS, TruthState, truth_row

    values = tuple(float(v) for v in range(1, 31))
    fast = TruthState.from_floats(1.5, values, True)
    plain = TruthState(1.5, values[0:3], values[3:6], values[6:10], values[10:13],
                       values[13:16], values[16:19], values[19:23], True,
                       motor_command=values[23:27], wind_ned=values[27:30])
    assert fast == plain and fast.floats == values
    assert fast.position_ned.tolist() == [1.0, 2.0, 3.0] and fast.depth_m == -3.0
    assert fast.quat_wxyz.tolist() == [7.0, 8.0, 9.0, 10.0]
    assert fast.wind_ned.tolist() == [28.0, 29.0, 30.0] and fast.on_ground is True
    row = truth_row(fast)
    assert len(row) == len(TRUTH_COLUMNS)
    assert dict(zip(TRUTH_COLUMNS, row, strict=True))["motor_cmd_1"] == 24.0
    assert dict(zip(TRUTH_COLUMNS, row, strict=True))["thrust_4_n"] == 23.0
    with pytest.raises(AttributeError):
        fast.t_s = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="numbers"):
        TruthState(0.0, (0, 0), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                   (0, 0, 0, 0), False)
