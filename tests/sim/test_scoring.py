"""Flight scores as docs/SCORING.md defines them."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scoring import final_error, overshoot_percent, score, settling_time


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
