"""Flight scores as docs/SCORING.md defines them."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scoring import (
    Envelope,
    final_error,
    height_excursion,
    overshoot_along_start_percent,
    overshoot_percent,
    path_length,
    path_ratio,
    path_scores,
    peak_speeds,
    score,
    settling_time,
    tilt_deg,
)


def test_settling_time_is_the_last_exit_from_the_band():
    t = np.arange(0, 10, 0.1)
    err = np.where(t < 3, 1.0 - t / 3, 0.0)
    err[50] = 0.2  # one excursion at t = 5.0
    assert settling_time(t, err, 0.05) == pytest.approx(5.1)
    assert settling_time(t, np.ones_like(t), 0.05) is None


def test_overshoot_counts_only_the_far_side():
    assert overshoot_percent(np.array([2.0, 1.0, -0.5, 0.1])) == pytest.approx(25.0)
    assert overshoot_percent(np.array([-2.0, -1.0, 0.4])) == pytest.approx(20.0)
    assert overshoot_percent(np.array([1.0, 0.5, 0.0])) == 0.0


def test_xy_overshoot_is_along_the_start_offset_whatever_its_direction():
    # a start almost on the y axis that wanders 8 cm in x: no overshoot along the approach
    path = np.array([[0.09, 2.0], [0.05, 1.0], [-0.08, 0.2], [0.0, 0.0]])
    assert overshoot_percent(path[:, 0]) == pytest.approx(88.9, abs=0.1)  # per axis: misleading
    assert overshoot_along_start_percent(path) == 0.0
    # 10 cm past the goal on the way in from (3, 4): 2 % of 5 m, in any rotation of the floor
    e0 = np.array([3.0, 4.0])
    for angle in (0.0, 1.0, 2.5):
        c, s_ = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s_], [s_, c]])
        pts = np.array([e0, 0.5 * e0, -0.02 * e0, np.zeros(2)]) @ rot.T
        assert overshoot_along_start_percent(pts) == pytest.approx(2.0)
    assert overshoot_along_start_percent(np.zeros((3, 2))) == 0.0


def test_final_error_averages_the_end_of_a_ten_second_hold():
    t = np.arange(0, 30, 0.1)
    norm = np.where(t < 12, 0.1, 0.01)
    assert final_error(t, norm, settled_at=1.0) == pytest.approx(0.1)  # window 9-11 s
    assert final_error(t, norm, settled_at=5.0) == pytest.approx(0.01)  # window 13-15 s
    assert final_error(t, norm, settled_at=None) == pytest.approx(0.01)


def test_converged_needs_every_condition():
    t = np.arange(0, 30, 0.1)
    pos = np.column_stack([2 * np.exp(-t), 0 * t, -1 - np.exp(-t)])
    s = score(t, pos, np.array([0, 0, -1.0]))
    assert s["converged"] and s["final_position_error_m"] < 1e-3
    assert not score(t, pos, np.array([0, 0, -1.0]), failsafes=["targets_lost"])["converged"]
    assert not score(t, pos, np.array([0, 0, -1.0]), ground_contact=True)["converged"]


# ------------------------------------------------------------------------------ the path


def _level(n: int) -> np.ndarray:
    return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))


def test_height_excursion_is_the_climb_above_the_engagement_height():
    # NED: height is -z. Engaged at 3 m, climbs to 3.4 m, then descends to 1 m.
    z = np.array([-3.0, -3.2, -3.4, -2.0, -1.0])
    pos = np.column_stack([0 * z, 0 * z, z])
    assert height_excursion(pos) == pytest.approx(0.4)
    # a pure descent never goes above the engagement height: 0, never negative
    assert height_excursion(pos[3:]) == 0.0


def test_path_length_and_ratio_by_hand():
    # (3, 0, -5) -> (3, 4, -5) -> (0, 0, -1): legs of 4 m and |(-3, -4, 4)| = sqrt(41) m;
    # the straight line to the goal (0, 0, -1) is |(-3, 0, 4)| = 5 m.
    pos = np.array([[3.0, 0.0, -5.0], [3.0, 4.0, -5.0], [0.0, 0.0, -1.0]])
    goal = np.array([0.0, 0.0, -1.0])
    assert path_length(pos) == pytest.approx(4.0 + np.sqrt(41.0))
    assert path_ratio(pos, goal) == pytest.approx((4.0 + np.sqrt(41.0)) / 5.0)
    # the straight path itself: ratio 1
    line = np.linspace([3.0, 0.0, -5.0], [0.0, 0.0, -1.0], 11)
    assert path_ratio(line, goal) == pytest.approx(1.0)
    # engaged on the goal: no straight line to compare with
    assert path_ratio(np.tile(goal, (3, 1)), goal) is None


def test_peak_speeds_take_the_largest_magnitude_either_way():
    v = np.array([[0.0, 0.0, 0.5], [3.0, 4.0, -2.0], [-1.0, 0.0, 1.0]])
    vertical, horizontal = peak_speeds(v)
    assert vertical == pytest.approx(2.0)  # a climb (vz < 0) counts as much as a descent
    assert horizontal == pytest.approx(5.0)  # hypot(3, 4)


def test_tilt_of_a_rotation_about_a_horizontal_axis_is_its_angle():
    angles = np.radians([0.0, 10.0, 35.0])
    # rotation of angle a about the axis (1, 1, 0) / sqrt(2): w = cos(a/2), x = y = sin(a/2)/sqrt2
    q = np.column_stack([np.cos(angles / 2), np.sin(angles / 2) / np.sqrt(2),
                         np.sin(angles / 2) / np.sqrt(2), 0 * angles])
    assert tilt_deg(q) == pytest.approx([0.0, 10.0, 35.0], abs=1e-9)
    yaw_only = np.array([[np.cos(0.5), 0.0, 0.0, np.sin(0.5)]])
    assert tilt_deg(yaw_only) == pytest.approx([0.0], abs=1e-6)


def test_path_scores_judge_each_limit_against_the_envelope():
    t = np.arange(0.0, 10.0, 0.5)
    goal = np.array([0.0, 0.0, -1.0])
    # straight from (4, 0, -1) to the goal at 0.5 m/s horizontally, level: inside everything
    pos = np.column_stack([4.0 - 0.4 * t, 0 * t, -1.0 + 0 * t])
    vel = np.column_stack([-0.4 + 0 * t, 0 * t, 0 * t])
    s = path_scores(pos, goal, _level(len(t)), vel)
    assert s["envelope_ok"] and s["envelope_violations"] == []
    assert s["path_ratio"] == pytest.approx(0.4 * 9.5 / 4.0)  # stops 0.2 m short
    assert s["envelope"] == {"height_excursion_m": 0.5, "path_ratio": 1.3,
                             "peak_vertical_speed_m_s": 1.5, "peak_horizontal_speed_m_s": 2.0,
                             "max_tilt_deg": 20.0}
    # a 1 m climb at 2 m/s on the way: height, vertical speed and path ratio out
    climb = pos.copy()
    climb[4:8, 2] -= 1.0
    vz = vel.copy()
    vz[4, 2] = -2.0
    s = path_scores(climb, goal, _level(len(t)), vz)
    assert s["height_excursion_m"] == pytest.approx(1.0)
    assert s["envelope_violations"] == ["height_excursion_m", "path_ratio",
                                        "peak_vertical_speed_m_s"]
    assert not s["envelope_ok"]
    # a custom envelope moves the limits; without velocities the speeds are not judged
    loose = Envelope(height_excursion_m=2.0, path_ratio=2.0, peak_vertical_speed_m_s=3.0)
    s = path_scores(climb, goal, _level(len(t)), None, loose)
    assert s["envelope_ok"] and s["peak_vertical_speed_m_s"] is None


def test_an_envelope_refuses_impossible_limits():
    with pytest.raises(ValueError, match="height_excursion_m"):
        Envelope(height_excursion_m=-1.0)
    with pytest.raises(ValueError, match="path_ratio must be >= 1"):
        Envelope(path_ratio=0.9)
    with pytest.raises(ValueError, match="max_tilt_deg"):
        Envelope(max_tilt_deg=float("nan"))
