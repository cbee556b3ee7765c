"""The project's one quaternion implementation against scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.core.errors import NonFiniteInput
from companion.core.quaternion import (
    matrix_to_quat,
    quat_from_euler,
    quat_mul,
    quat_to_euler,
    quat_to_matrix,
    slerp,
)

angles = st.tuples(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))


def scipy_wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


@settings(max_examples=200, deadline=None)
@given(angles)
def test_euler_and_matrix_match_scipy(rpy):
    roll, pitch, yaw = rpy
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    q = np.array(quat_from_euler(roll, pitch, yaw))
    assert abs(abs(q @ scipy_wxyz(ref)) - 1.0) < 1e-12
    np.testing.assert_allclose(quat_to_matrix(q), ref.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_to_euler(q), rpy, atol=1e-9)
    back = matrix_to_quat(ref.as_matrix())
    assert back[0] >= 0 and abs(abs(back @ q) - 1.0) < 1e-12


def test_product_composes_rotations():
    a, b = Rotation.random(random_state=1), Rotation.random(random_state=2)
    q = np.array(quat_mul(tuple(scipy_wxyz(a)), tuple(scipy_wxyz(b))))
    np.testing.assert_allclose(quat_to_matrix(q), (a * b).as_matrix(), atol=1e-12)


def test_slerp_halfway_and_shorter_arc():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = np.array(quat_from_euler(0.0, 0.0, 1.0))
    mid = slerp(q0, -q1, 0.5)  # -q1 is the same rotation: must take the short way
    np.testing.assert_allclose(quat_to_euler(mid), [0, 0, 0.5], atol=1e-12)


def test_zero_quaternion_is_a_typed_error():
    with pytest.raises(NonFiniteInput):
        quat_to_matrix([0.0, 0.0, 0.0, 0.0])
