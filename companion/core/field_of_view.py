"""The camera's field in pixels and angles (pure): the image rectangle, the field cone.

Outline samples outside the cone are clipped before projection (see disc_projection.py).
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.camera_model import CameraModel
from companion.core.errors import CameraModelError

# Fisheye lenses are limited to the front hemisphere here (project_cam needs z > 0).
_MAX_FIELD_DEG = 89.5


def image_rect(camera: CameraModel) -> tuple[float, float, float, float]:
    """The image's area in pixel coordinates (pixel centres at integers)."""
    return -0.5, -0.5, camera.width - 0.5, camera.height - 0.5


def _fisheye_theta_from_distorted(theta_d: float, dist: np.ndarray) -> float:
    """Invert theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8) by bisection on [0, pi]."""
    k1, k2, k3, k4 = dist[:4]

    def forward(t: float) -> float:
        t2 = t * t
        return t * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    lo, hi = 0.0, math.pi
    if forward(hi) < theta_d:  # the model never reaches this radius: use the whole hemisphere
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if forward(mid) < theta_d:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def field_limit_cos(camera: CameraModel) -> float:
    """cos of the half-angle of a cone a little wider than the image's field of view.

    Outline samples outside this cone are clipped before projection: they are off the image,
    and a lens model extrapolated far beyond its calibrated field folds back into it.
    """
    w, h = camera.width, camera.height
    border = np.array(
        [[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5],
         [w / 2, -0.5], [w / 2, h - 0.5], [-0.5, h / 2], [w - 0.5, h / 2]]
    )
    if camera.kind == "fisheye":
        K = camera.K
        xn = (border[:, 0] - K[0, 2]) / K[0, 0]
        yn = (border[:, 1] - K[1, 2]) / K[1, 1]
        theta = max(_fisheye_theta_from_distorted(float(r), camera.dist) for r in np.hypot(xn, yn))
    elif camera.kind == "pinhole":
        rays = camera.pixels_to_rays_cam(border)
        theta = float(np.max(np.arccos(np.clip(rays[:, 2], -1.0, 1.0))))
    else:
        raise CameraModelError("the ideal spherical camera has no pixels")
    limit = min(theta * 1.05 + math.radians(2.0), math.radians(_MAX_FIELD_DEG))
    return math.cos(limit)
