"""Gaussian noise on the detected centroids, for controlled experiments only
(`[vision] centroid_noise_px`, default 0: off; `ibvs sweep --centroid-noise`).

Each frame's noise is drawn from a generator seeded by the companion's seed and the frame's
exposure time, so a lockstep flight gets the same noise on every run, whatever order or
thread the frames are processed in.
"""

from __future__ import annotations

import numpy as np

# Domain separation from every other consumer of the companion's seed.
CENTROID_NOISE_STREAM = 0xCE17_0015


def perturbed_centroids(centroids_px: np.ndarray, std_px: float, seed: int,
                        exposure_us: int) -> np.ndarray:
    """`centroids_px` (n, 2) plus independent N(0, std_px^2) noise on each coordinate; the
    same (seed, exposure_us) always gives the same noise. std_px = 0 returns the input."""
    centroids = np.asarray(centroids_px, float)
    if std_px == 0.0:
        return centroids
    rng = np.random.default_rng([CENTROID_NOISE_STREAM, seed, exposure_us])
    return centroids + rng.normal(0.0, std_px, centroids.shape)
