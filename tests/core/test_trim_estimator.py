"""Accelerometer bias on the ground and the thrust axis's trim in flight: fixed points,
convergence, and the samples each one skips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.hover_estimator import GRAVITY
from companion.core.trim_estimator import (
    AccelBias,
    TrimEstimate,
    TrimParams,
    calibrate_on_ground,
    update_trim,
)

LEVEL_DOWN = np.array([0.0, 0.0, 1.0])  # R^T e3 with the body level
small = st.floats(-0.5, 0.5)


@settings(max_examples=60, deadline=None)
@given(bz=small, bx=small, by=small, n=st.integers(1, 50))
def test_a_constant_bias_is_measured_exactly_and_is_a_fixed_point(bz, bx, by, n):
    bias = AccelBias()
    for _ in range(n):
        bias = calibrate_on_ground(bias, -GRAVITY + bz, np.array([bx, by]), LEVEL_DOWN)
    assert bias.samples == n
    assert bias.z == pytest.approx(bz, abs=1e-12)
    np.testing.assert_allclose(bias.xy, [bx, by], atol=1e-12)


def test_bumps_and_bad_samples_are_no_bias():
    bias = AccelBias()
    assert calibrate_on_ground(bias, -GRAVITY + 1.5, None, LEVEL_DOWN) is bias  # a bump
    assert calibrate_on_ground(bias, float("nan"), None, LEVEL_DOWN) is bias
    b = calibrate_on_ground(bias, -GRAVITY + 0.1, np.array([np.nan, 0.0]), LEVEL_DOWN)
    assert b.z == pytest.approx(0.1) and np.all(b.xy == 0.0)  # the z part still counts


STILL = np.zeros(3)  # W of a vehicle at rest


def _trim_after(f_xy, n: int, W: np.ndarray | None = STILL) -> TrimEstimate:
    est = TrimEstimate()
    for k in range(n):
        est = update_trim(est, TrimParams(), 0.01 * k, np.asarray(f_xy, float), W)
    return est


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-0.2, 0.2), y=st.floats(-0.2, 0.2), dt=st.floats(0.001, 0.4))
def test_the_trim_is_a_fixed_point_of_its_own_sample(x, y, dt):
    est = TrimEstimate(xy=np.array([x, y]), t_s=1.0)
    nxt = update_trim(est, TrimParams(), 1.0 + dt, np.array([x, y]), np.zeros(3))
    np.testing.assert_array_equal(nxt.xy, [x, y])
    assert nxt.t_s == 1.0 + dt


def test_the_trim_converges_is_bounded_and_skips_motion():
    est = _trim_after([0.015, -0.012], 3000)  # 30 s at 100 Hz, time constant 5 s
    np.testing.assert_allclose(est.xy, [0.015, -0.012], atol=1e-4)
    big = _trim_after([3.0, 4.0], 3000)
    assert np.linalg.norm(big.xy) == pytest.approx(TrimParams().max_m_s2)
    moving = _trim_after([0.1, 0.1], 100, W=np.array([0.1, 0.0, 0.0]))
    assert np.all(moving.xy == 0.0) and moving.t_s == pytest.approx(0.99)
    no_frame = _trim_after([0.1, 0.1], 100, W=None)
    assert np.all(no_frame.xy == 0.0)


def test_a_gap_or_a_first_sample_only_sets_the_time():
    est = update_trim(TrimEstimate(), TrimParams(), 1.0, np.array([0.1, 0.1]), np.zeros(3))
    assert np.all(est.xy == 0.0) and est.t_s == 1.0
    est = update_trim(est, TrimParams(), 2.0, np.array([0.1, 0.1]), np.zeros(3))  # 1 s gap
    assert np.all(est.xy == 0.0) and est.t_s == 2.0
