"""The hover-thrust estimate's fixed point: a sample that agrees with it changes nothing."""

from __future__ import annotations

import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.hover_estimator import (
    GRAVITY,
    HoverEstimatorParams,
    initial_estimate,
    update,
)
from companion.core.thrust_model import thrust_curve


@settings(max_examples=60, deadline=None)
@given(hover=st.floats(0.2, 0.8), curve=st.floats(0.0, 0.6), n=st.integers(1, 30))
def test_samples_that_agree_with_the_estimate_leave_it_where_it_is(hover, curve, n):
    """In steady hover at the estimated value, the specific force is exactly -g."""
    params = HoverEstimatorParams(motor_curve_factor=curve)
    est = update(initial_estimate(hover, params), params, 0.0, hover, -GRAVITY)
    theta = est.theta
    for k in range(1, n + 1):
        f_z = -GRAVITY * thrust_curve(hover, curve) * theta
        est = update(est, params, 0.01 * k, hover, f_z)
        assert est.last_innovation_m_s2 == 0.0
    assert est.theta == theta and est.updates == n
    # Inverting the (quadratic) thrust curve cancels digits when it is nearly linear: the
    # relative error of the inverse grows like eps / curve, so the tolerance does too.
    eps = sys.float_info.epsilon
    rel = 1e-12 + (64 * eps / curve if curve > 0 else 0.0)
    assert est.hover_thrust == pytest.approx(hover, rel=rel)
