"""The input-gain identifier (an extension, docs/GAINS.md 4a): a = dhat/d from IMU + flow."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.input_gain import (
    GRAVITY,
    InputGainIdentifier,
    InputGainParams,
    acceleration_ned,
)


def _fly(a: float, accel, seconds: float = 2.0, w_noise: float = 0.0, seed: int = 0,
         imu_hz: float = 50.0, frame_hz: float = 25.0) -> InputGainIdentifier:
    """A point mass from (2, 1.5, -3) at rest under acceleration accel(t) (NED); the image
    gives W = V/d at each frame, the IMU the acceleration; dhat = a d throughout (eq. 20)."""
    rng = np.random.default_rng(seed)
    ident = InputGainIdentifier(InputGainParams())
    h = 0.001
    p, v = np.array([2.0, 1.5, -3.0]), np.zeros(3)
    n = int(round(seconds / h))
    imu_every, frame_every = int(round(1 / (imu_hz * h))), int(round(1 / (frame_hz * h)))
    for i in range(n + 1):
        t = i * h
        d = -p[2]
        A = np.asarray(accel(t), float)
        if i % imu_every == 0:
            ident.on_imu(t, A, a * d)
        if i % frame_every == 0:
            ident.on_flow(t, v / d + rng.normal(0.0, w_noise, 3))
        v = v + A * h
        p = p + v * h
    return ident


def climb(t: float) -> np.ndarray:
    return np.array([-1.0, -0.8, -7.0]) if t < 1.0 else np.array([0.5, 0.4, 3.0])


@pytest.mark.parametrize("a", [0.25, 2 / 3, 1.0, 2.0, 4.0])
def test_the_ratio_is_found_from_a_climb(a):
    est = _fly(a, climb).estimate()
    assert est == pytest.approx(a, rel=0.02)


def test_noisy_flow_still_gives_the_ratio_within_ten_percent():
    """W noise of 0.02 1/s (the stand-in's, several metres up) over 2 s of a climb."""
    ests = [_fly(2.0, climb, w_noise=0.02, seed=s).estimate() for s in range(10)]
    assert all(e == pytest.approx(2.0, rel=0.1) for e in ests), ests


def test_no_estimate_without_excitation():
    hover = _fly(2.0, lambda t: np.zeros(3))
    assert hover.estimate() is None
    assert hover.sxx == pytest.approx(0.0)
    gentle = _fly(2.0, lambda t: np.array([0.0, 0.0, -0.2]), seconds=1.0)  # 0.2 m/s^2, 1 s
    assert gentle.windows >= 2 and gentle.estimate() is None  # explains too little flow


@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.2, 5.0), ax=st.floats(-3, 3), az=st.floats(-7, 3))
def test_any_ratio_any_constant_push(a, ax, az):
    push = np.array([ax, 0.3, az])
    ident = _fly(a, lambda t: push, seconds=1.2)
    est = ident.estimate()
    if ident.sxy ** 2 / max(ident.sxx, 1e-300) >= ident.p.min_excitation and ident.windows >= 2:
        assert est == pytest.approx(a, rel=0.03)
    else:
        assert est is None


def test_acceleration_from_the_accelerometer_at_rest_and_tilted():
    assert np.allclose(acceleration_ned(np.eye(3), [0, 0, -GRAVITY]), 0.0)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # pitched: thrust tilts forward
    f = np.array([0.0, 0.0, -GRAVITY / c])  # thrust holding the height
    assert np.allclose(acceleration_ned(R, f), [-GRAVITY * s / c, 0.0, 0.0])


def test_bad_samples_are_ignored_and_bad_params_refused():
    ident = InputGainIdentifier(InputGainParams())
    ident.on_imu(0.0, [np.nan, 0, 0], 2.0)
    ident.on_imu(0.0, [0, 0, 0], -1.0)
    ident.on_flow(0.0, [np.inf, 0, 0])
    assert ident.estimate() is None and not ident.state.imu
    with pytest.raises(ValueError, match="window"):
        InputGainParams(window_s=0.0)
    with pytest.raises(ValueError, match="bounds"):
        InputGainParams(a_bounds=(2.0, 1.0))
