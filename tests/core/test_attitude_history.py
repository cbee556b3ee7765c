"""The attitude history: slerp at an exposure time, short extrapolation, refused samples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.attitude_history import (
    MAX_EXTRAPOLATION_S,
    AttitudeHistory,
    add_sample,
    attitude_at,
    latest_attitude,
)
from companion.core.quaternion import quat_from_euler, quat_to_matrix

angles = st.floats(-1.0, 1.0)


def _history(*samples) -> AttitudeHistory:
    h = AttitudeHistory()
    for t, q, w in samples:
        h, added = add_sample(h, t, q, w)
        assert added
    return h


def _yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


@settings(max_examples=60, deadline=None)
@given(a=st.tuples(angles, angles, angles), b=st.tuples(angles, angles, angles),
       dt=st.floats(0.001, 0.05))
def test_slerp_endpoints_are_the_samples(a, b, dt):
    q0, q1 = np.array(quat_from_euler(*a)), np.array(quat_from_euler(*b))
    h = _history((1.0, q0, [0.1, 0.0, 0.0]), (1.0 + dt, q1, [0.0, 0.2, 0.0]))
    R0, w0 = attitude_at(h, 1.0)
    R1, w1 = attitude_at(h, 1.0 + dt)
    np.testing.assert_allclose(R0, quat_to_matrix(q0), atol=1e-12)
    np.testing.assert_array_equal(R1, quat_to_matrix(h.q_wxyz[-1]))  # the newest sample as it is
    np.testing.assert_allclose(w0, [0.1, 0.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(w1, [0.0, 0.2, 0.0])


@settings(max_examples=60, deadline=None)
@given(y0=st.floats(-1.5, 1.5), turn=st.floats(0.1, 1.0), left=st.booleans(),
       s=st.floats(0.0, 1.0))
def test_a_yaw_turn_is_interpolated_at_constant_rate(y0, turn, left, s):
    """Turns of 0.1 rad and more (below, slerp normalizes a linear interpolation instead,
    about 1e-6 rad off midway through a 0.03 rad turn)."""
    turn = -turn if left else turn
    h = _history((0.0, quat_from_euler(0, 0, y0), [0, 0, 0]),
                 (0.04, quat_from_euler(0, 0, y0 + turn), [0, 0, 0]))
    R, _ = attitude_at(h, 0.04 * s)
    assert _yaw(R) == pytest.approx(y0 + s * turn, abs=1e-9)


def test_extrapolates_with_the_body_rate_briefly_then_refuses():
    h = _history((0.0, quat_from_euler(0, 0, 0.0), [0, 0, 1.0]),
                 (0.01, quat_from_euler(0, 0, 0.01), [0, 0, 1.0]))
    R, _ = attitude_at(h, 0.03)  # 20 ms past the newest: integrated with the body rate
    assert _yaw(R) == pytest.approx(0.03, abs=1e-12)
    assert attitude_at(h, 0.01 + MAX_EXTRAPOLATION_S + 1e-6) is None
    assert attitude_at(h, -0.001) is None
    assert attitude_at(AttitudeHistory(), 0.0) is None


def test_refused_samples_leave_the_history_as_it_was():
    h = _history((0.0, [1, 0, 0, 0], [0, 0, 0]))
    for t, q, w in [(0.0, [1, 0, 0, 0], [0, 0, 0]),  # not newer
                    (0.01, [np.nan, 0, 0, 1], [0, 0, 0]),  # not finite
                    (0.01, [1, 0, 0, 0], [0, np.inf, 0]),
                    (0.01, [1.1, 0, 0, 0], [0, 0, 0])]:  # not a unit quaternion
        h2, added = add_sample(h, t, q, w)
        assert not added and h2 is h


def test_a_reboot_restarts_the_history_and_the_capacity_keeps_the_newest():
    h = _history(*[(10.0 + 0.01 * k, [1, 0, 0, 0], [0, 0, 0]) for k in range(5)])
    h, added = add_sample(h, 2.0, [1, 0, 0, 0], [0, 0, 0])  # far older: the autopilot rebooted
    assert added and h.t_s == (2.0,)
    small = AttitudeHistory(capacity=3)
    for k in range(5):
        small, _ = add_sample(small, float(k), [1, 0, 0, 0], [0, 0, k])
    assert small.t_s == (2.0, 3.0, 4.0) and small.latest_time == 4.0
    np.testing.assert_array_equal(latest_attitude(small)[1], [0, 0, 4])
    assert latest_attitude(AttitudeHistory()) is None


def test_adding_is_pure():
    h = _history((0.0, [1, 0, 0, 0], [0, 0, 0]))
    h2, _ = add_sample(h, 0.01, quat_from_euler(0, 0, 0.2), [0, 0, 0])
    assert h.t_s == (0.0,) and h2.t_s == (0.0, 0.01)
