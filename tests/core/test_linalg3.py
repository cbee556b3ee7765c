"""The closed-form 3x3 solve agrees with LAPACK and refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.errors import CoreError, NonFiniteInput
from companion.core.linalg3 import solve3

entries = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(entries, min_size=9, max_size=9), st.lists(entries, min_size=3, max_size=3))
def test_matches_numpy_on_well_conditioned_systems(m, b):
    M, b = np.array(m).reshape(3, 3), np.array(b)
    if np.linalg.cond(M) > 1e6:
        return
    np.testing.assert_allclose(solve3(M, b), np.linalg.solve(M, b), rtol=1e-8, atol=1e-8)


def test_singular_and_non_finite_are_typed_errors():
    with pytest.raises(CoreError, match="singular"):
        solve3(np.ones((3, 3)), np.ones(3))
    M = np.eye(3)
    M[1, 2] = np.inf
    with pytest.raises(NonFiniteInput):
        solve3(M, np.ones(3))
    with pytest.raises(NonFiniteInput):
        solve3(np.eye(3), np.array([1.0, np.nan, 0.0]))
