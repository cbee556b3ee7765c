"""Known rigid-body trajectories for the flow tests: pose, velocity and acceleration in closed
form, so W = V/d, the rays and the accelerometer's specific force are exact at any time.

NED with the floor at z = 0 (docs/CONVENTIONS.md); R body (FRD) -> NED; the specific force
f_sp = R^T (A - g e3), the accelerometer's reading of a true acceleration A.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core.features import E3, features_at, true_rays_body
from companion.core.input_gain import GRAVITY
from companion.core.quaternion import quat_from_euler, quat_to_matrix

# The default pattern (configs/targets_default.toml): four targets at 0.25 m about the origin.
POINTS = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]])
# The default camera's focal length (configs/camera_default.toml, fx = fy = 250 px): one pixel
# of centroid noise is 1/250 rad on the ray near the optical axis.
PIXEL_RAD = 1.0 / 250.0


@dataclass(frozen=True)
class Sinusoids:
    """x_k(t) = c_k + sum_j a_kj sin(w_kj t + p_kj) for position and roll/pitch; yaw = yaw_rate t."""

    centre: tuple[float, float, float] = (0.3, -0.2, -2.0)
    amp: tuple[tuple[float, ...], ...] = ((0.8, 0.2), (0.6, 0.15), (0.7, 0.2))
    freq: tuple[tuple[float, ...], ...] = ((0.7, 2.1), (0.9, 1.7), (0.6, 1.9))
    phase: tuple[tuple[float, ...], ...] = ((0.0, 1.0), (0.4, 2.0), (1.1, 0.3))
    tilt_amp: tuple[float, float] = (0.12, 0.10)  # rad, roll and pitch
    tilt_freq: tuple[float, float] = (1.3, 1.1)
    yaw_rate: float = 0.2  # rad/s
    yaw0: float = 0.0  # rad

    def _series(self, t: float, order: int) -> np.ndarray:
        out = np.array(self.centre, float) if order == 0 else np.zeros(3)
        for k in range(3):
            for a, w, p in zip(self.amp[k], self.freq[k], self.phase[k], strict=True):
                arg = w * t + p
                out[k] += a * w ** order * (np.sin, np.cos, lambda u: -np.sin(u))[order](arg)
        return out

    def position(self, t: float) -> np.ndarray:
        return self._series(t, 0)

    def velocity(self, t: float) -> np.ndarray:
        return self._series(t, 1)

    def acceleration(self, t: float) -> np.ndarray:
        return self._series(t, 2)

    def attitude(self, t: float) -> np.ndarray:
        roll = self.tilt_amp[0] * np.sin(self.tilt_freq[0] * t)
        pitch = self.tilt_amp[1] * np.sin(self.tilt_freq[1] * t + 0.5)
        return quat_to_matrix(quat_from_euler(roll, pitch, self.yaw0 + self.yaw_rate * t))

    def flow_ned(self, t: float) -> np.ndarray:
        """The exact W_A = V_A / d."""
        return self.velocity(t) / -self.position(t)[2]

    def specific_force_body(self, t: float) -> np.ndarray:
        return self.attitude(t).T @ (self.acceleration(t) - GRAVITY * E3)

    def rays(self, t: float) -> np.ndarray:
        return true_rays_body(POINTS, self.position(t), self.attitude(t))

    def features(self, t: float):
        return features_at(POINTS, self.position(t), self.attitude(t))


def hover(height_m: float = 2.0, yaw: float = 0.3) -> Sinusoids:
    """At rest at a height, level, at a fixed yaw."""
    return Sinusoids(centre=(0.1, 0.05, -height_m), amp=((0.0,),) * 3, freq=((1.0,),) * 3,
                     phase=((0.0,),) * 3, tilt_amp=(0.0, 0.0), yaw_rate=0.0, yaw0=yaw)


def noisy_rays(rays: np.ndarray, std_rad: float, rng: np.random.Generator) -> np.ndarray:
    """Each unit ray turned by independent noise of std_rad per axis across it."""
    noise = std_rad * rng.standard_normal(rays.shape)
    noise -= np.sum(noise * rays, axis=1, keepdims=True) * rays  # across the ray only
    out = rays + noise
    return out / np.linalg.norm(out, axis=1, keepdims=True)
