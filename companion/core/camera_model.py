"""Camera models: pixels <-> unit rays, and the camera's mount on the body.

The paper's eq. 6 maps a pixel centroid to a point on the unit sphere with "K"; in practice
that map is the inverse of the calibrated camera model, distortion included. OpenCV does the
(un)distortion: `cv2.undistortPoints` for a pinhole lens with the standard distortion
coefficients, `cv2.fisheye.undistortPoints` for the Kannala-Brandt fisheye model. Both give
normalized image coordinates (x/z, y/z), which become rays (x, y, 1)/norm.

Frames: the optical frame is OpenCV's (x right, y down, z along the optical axis). The
default mount looks straight down with the top of the image forward, so the optical axes in
body FRD are x_cam = +y_body, y_cam = -x_body, z_cam = +z_body.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from companion.core.errors import CameraModelError

# Columns are the optical axes expressed in the body frame.
R_BODY_FROM_CAM_DOWN = np.array(
    [[0.0, -1.0, 0.0],
     [1.0, 0.0, 0.0],
     [0.0, 0.0, 1.0]]
)


_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


def mount_rotation(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """Body-from-camera rotation: the default downward mount, rotated in the body frame."""
    tweak = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    return tweak @ R_BODY_FROM_CAM_DOWN


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: intrinsics, distortion, image size and mount.

    kind: "pinhole" (OpenCV standard distortion), "fisheye" (OpenCV fisheye, 4 coefficients)
    or "sphere" (the paper's ideal spherical camera: no pixels; rays are given directly).
    """

    kind: str
    width: int
    height: int
    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(repr=False)
    R_body_cam: np.ndarray = field(default_factory=lambda: R_BODY_FROM_CAM_DOWN.copy(), repr=False)
    t_body_cam: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)

    def __post_init__(self) -> None:
        if self.kind not in ("pinhole", "fisheye", "sphere"):
            raise CameraModelError(f"unknown camera model {self.kind!r}")
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if self.kind == "fisheye" and dist.size != 4:
            raise CameraModelError(f"fisheye model needs 4 distortion coefficients, got {dist.size}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
            raise CameraModelError("camera intrinsics or distortion are not finite")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraModelError("focal lengths must be positive")
        R = np.asarray(self.R_body_cam, dtype=np.float64).reshape(3, 3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CameraModelError("R_body_cam is not a proper rotation")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R_body_cam", R)
        object.__setattr__(self, "t_body_cam", np.asarray(self.t_body_cam, dtype=np.float64).ravel())

    # -------------------------------------------------------------------- construction

    @classmethod
    def from_config(cls, cam) -> CameraModel:  # cam: companion.config.CameraConfig
        K = np.array([[cam.fx_px, 0.0, cam.cx_px], [0.0, cam.fy_px, cam.cy_px], [0.0, 0.0, 1.0]])
        m = cam.mount
        return cls(
            kind=cam.model,
            width=cam.width_px,
            height=cam.height_px,
            K=K,
            dist=np.array(cam.distortion, dtype=float),
            R_body_cam=mount_rotation(m.roll_deg, m.pitch_deg, m.yaw_deg),
            t_body_cam=np.array(m.offset_m, dtype=float),
        )

    # -------------------------------------------------------------------- pixels -> rays

    def pixels_to_rays_cam(self, pixels: np.ndarray) -> np.ndarray:
        """Unit rays in the optical frame for pixel coordinates of shape (n, 2)."""
        if self.kind == "sphere":
            raise CameraModelError("the ideal spherical camera has no pixels")
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if px.shape[0] == 0:
            return np.zeros((0, 3))
        if not np.all(np.isfinite(px)):
            raise CameraModelError("pixel coordinates are not finite")
        if self.kind == "fisheye":
            norm = cv2.fisheye.undistortPoints(
                px, self.K, self.dist, None, None, None, _UNDISTORT_CRITERIA
            )
        else:
            # OpenCV's default of 5 fixed-point iterations leaves ~1e-4 rad at wide angles,
            # a fifth of the centroid noise budget; iterate to convergence instead.
            norm = cv2.undistortPoints(px, self.K, self.dist, None, None, None, _UNDISTORT_CRITERIA)
        norm = norm.reshape(-1, 2)
        rays = np.column_stack([norm, np.ones(len(norm))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixels_to_rays_body(self, pixels: np.ndarray) -> np.ndarray:
        """Unit rays in the body frame (the paper's p_i, eq. 6) for pixels of shape (n, 2)."""
        return self.pixels_to_rays_cam(pixels) @ self.R_body_cam.T

    # -------------------------------------------------------------------- points -> pixels

    def project_cam(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels of points in the optical frame, shape (n, 3) -> (n, 2).

        Points must be in front of the camera (z > 0); for a fisheye lens, anything with a
        positive z projects. Callers decide visibility against the image bounds.
        """
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        if np.any(pts[:, 2] <= 0):
            raise CameraModelError("cannot project points behind the camera")
        zero = np.zeros(3)
        if self.kind == "fisheye":
            out, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), zero, zero, self.K, self.dist)
        elif self.kind == "pinhole":
            out, _ = cv2.projectPoints(pts, zero, zero, self.K, self.dist)
        else:
            raise CameraModelError("the ideal spherical camera has no pixels")
        return out.reshape(-1, 2)

    def body_to_cam(self, points_body: np.ndarray) -> np.ndarray:
        """Points in the body frame to the optical frame (mount offset included)."""
        pts = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
        return (pts - self.t_body_cam) @ self.R_body_cam

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        return (
            (px[:, 0] >= margin_px)
            & (px[:, 0] <= self.width - 1 - margin_px)
            & (px[:, 1] >= margin_px)
            & (px[:, 1] <= self.height - 1 - margin_px)
        )


def world_to_body(points_ned: np.ndarray, position_ned: np.ndarray, R_ned_body: np.ndarray) -> np.ndarray:
    """Inertial points to the body frame: ^B P = R^T (P - xi)."""
    return (np.asarray(points_ned, dtype=float) - np.asarray(position_ned, dtype=float)) @ np.asarray(
        R_ned_body, dtype=float
    )
