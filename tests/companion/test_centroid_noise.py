"""`[vision] centroid_noise_px`: seeded Gaussian noise on the detected centroids."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from companion.vision.centroid_noise import perturbed_centroids
from companion.vision.config import VisionConfig

CENTROIDS = np.array([[100.0, 200.0], [300.5, 120.25], [50.0, 60.0], [400.0, 410.0]])


def test_off_by_default_and_at_zero():
    assert VisionConfig().centroid_noise_px == 0.0
    assert np.array_equal(perturbed_centroids(CENTROIDS, 0.0, seed=3, exposure_us=40_000),
                          CENTROIDS)


def test_the_same_seed_and_frame_give_the_same_noise():
    a = perturbed_centroids(CENTROIDS, 1.0, seed=3, exposure_us=40_000)
    assert np.array_equal(a, perturbed_centroids(CENTROIDS, 1.0, seed=3, exposure_us=40_000))
    assert not np.array_equal(a, CENTROIDS)
    assert not np.array_equal(a, perturbed_centroids(CENTROIDS, 1.0, seed=4, exposure_us=40_000))
    assert not np.array_equal(a, perturbed_centroids(CENTROIDS, 1.0, seed=3, exposure_us=80_000))


def test_the_noise_has_the_configured_sigma_and_no_bias():
    std = 1.5
    frames = range(0, 5000 * 40_000, 40_000)  # 5000 frames at 25 Hz: 40 000 coordinates
    noise = np.concatenate([perturbed_centroids(CENTROIDS, std, 7, t) - CENTROIDS
                            for t in frames]).ravel()
    n = noise.size
    # sample std: relative standard error 1/sqrt(2n) = 0.35 %; the mean's: std/sqrt(n).
    # 4 standard errors either way.
    assert np.std(noise) == pytest.approx(std, rel=4 / np.sqrt(2 * n))
    assert abs(np.mean(noise)) < 4 * std / np.sqrt(n)


def test_a_negative_sigma_is_a_config_error():
    with pytest.raises(ValidationError, match="centroid_noise_px"):
        VisionConfig(centroid_noise_px=-0.5)
