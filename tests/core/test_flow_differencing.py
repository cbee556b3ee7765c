"""Which frames W is differenced from, in which form, and the pure low-pass on W."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.errors import CoreError, NonFiniteInput
from companion.core.features import features_at
from companion.core.flow import LowPassFilter, LowPassState, flow_body, flow_inertial, low_pass
from companion.core.flow_differencing import MAX_FRAME_GAP_S, check_flow_form, flow_between
from companion.core.quaternion import quat_from_euler, quat_to_matrix

POINTS = np.array([[0.25, 0.25, 0.0], [-0.25, 0.25, 0.0], [-0.25, -0.25, 0.0], [0.25, -0.25, 0.0]])


@dataclass(frozen=True)
class Frame:
    t_s: float
    q: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    omega: np.ndarray


def _frame(t: float, pos, yaw: float = 0.0) -> Frame:
    R = quat_to_matrix(quat_from_euler(0.02, -0.01, yaw))
    f = features_at(POINTS, np.asarray(pos, float), R)
    return Frame(t, f.q, f.Q, R, np.array([0.0, 0.0, 0.3]))


def test_no_estimate_without_a_recent_previous_frame():
    curr = _frame(1.0, [0.1, 0.2, -2.0])
    assert flow_between("inertial", None, curr) is None
    assert flow_between("inertial", _frame(1.0 - MAX_FRAME_GAP_S - 0.01, [0, 0, -2.0]), curr) is None
    assert flow_between("inertial", _frame(1.0, [0, 0, -2.0]), curr) is None  # same time
    assert flow_between("inertial", _frame(1.1, [0, 0, -2.0]), curr) is None  # older "current"


def test_each_form_is_the_flow_module_s():
    prev, curr = _frame(1.0, [0.1, 0.2, -2.0], 0.1), _frame(1.04, [0.12, 0.19, -1.98], 0.11)
    dt = curr.t_s - prev.t_s
    got = flow_between("inertial", prev, curr)
    want = flow_inertial(prev.q, prev.R, prev.Q, curr.q, curr.R, curr.Q, dt, t_curr=1.04)
    np.testing.assert_array_equal(got.W_A, want.W_A)
    assert got.t_s == pytest.approx(1.02)
    for form, literal in (("body", False), ("literal", True)):
        got = flow_between(form, prev, curr)
        want = flow_body(prev.q, prev.Q, curr.q, curr.Q, curr.omega, dt, literal=literal,
                         R_ned_body=curr.R, t_curr=1.04)
        np.testing.assert_array_equal(got.W_A, want.W_A)
    with pytest.raises(CoreError, match="flow form"):
        check_flow_form("sideways")


vec = st.lists(st.floats(-5, 5), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(v=vec, cutoff=st.floats(0.1, 20.0), dts=st.lists(st.floats(0.001, 0.2), max_size=20))
def test_a_constant_input_is_the_low_pass_s_fixed_point(v, cutoff, dts):
    state, t = LowPassState(), 0.0
    state, out = low_pass(state, cutoff, v, t)
    for dt in dts:
        t += dt
        state, out = low_pass(state, cutoff, v, t)
        np.testing.assert_allclose(out, v, rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(xs=st.lists(vec, min_size=1, max_size=15))
def test_cutoff_zero_passes_through_and_the_class_is_the_pure_step(xs):
    state, lp = LowPassState(), LowPassFilter(2.0)
    pure = LowPassState()
    for k, x in enumerate(xs):
        state, out = low_pass(state, 0.0, x, 0.04 * k)
        np.testing.assert_array_equal(out, x)
        pure, want = low_pass(pure, 2.0, x, 0.04 * k)
        np.testing.assert_array_equal(lp.update(x, 0.04 * k), want)


def test_the_low_pass_restarts_on_a_step_back_in_time_and_refuses_nan():
    state, _ = low_pass(LowPassState(), 2.0, np.ones(3), 1.0)
    state2, out = low_pass(state, 2.0, np.zeros(3), 0.5)
    np.testing.assert_array_equal(out, np.zeros(3))
    np.testing.assert_array_equal(state.value, np.ones(3))  # the given state is untouched
    with pytest.raises(NonFiniteInput):
        low_pass(state2, 2.0, np.array([np.nan, 0, 0]), 2.0)
    with pytest.raises(CoreError, match="cutoff"):
        LowPassFilter(-1.0)
