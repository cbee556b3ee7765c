"""The stand-in's camera: where a floor point lands in the image, from the calibration alone.

The stand-in plays the real camera, so it projects with its own code straight from the
calibration (`[camera]`, docs/CAMERA.md) through OpenCV, never through the companion's camera
model: an error in the companion's conventions then shows up in a closed-loop flight instead
of cancelling out (tests/sim/test_standin_models_agree.py holds the two to the same pixels).

Conventions, as docs/CONVENTIONS.md §1-2 state them:

- NED inertial frame; body frame FRD; the attitude R rotates body vectors into NED.
- The optical frame is OpenCV's: x to the image's right, y down the image, z along the
  optical axis. The default mount looks straight down with the top of the image forward:
  optical z = body +z (down), optical x (image right) = body +y (right), optical y (image
  down) = body -x (backwards). `[camera.mount]` roll/pitch/yaw (degrees, intrinsic Z-Y-X in
  the body frame) rotate that mount; `offset_m` is the optical centre in the body frame.
- Pixel centres at integer coordinates (OpenCV's), so the image covers
  [-0.5, W - 0.5] x [-0.5, H - 0.5].

A point P (NED) is seen at p_cam = M^T R^T (P - xi - R o): xi the body origin, o the mount
offset, M the mount (columns: the optical axes in the body frame); then
`cv2.fisheye.projectPoints` (Kannala-Brandt) or `cv2.projectPoints` (OpenCV's pinhole
distortion) with the calibration's K and coefficients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

# The straight-down mount: columns are the optical x, y, z axes written in body FRD.
_OPTICAL_AXES_IN_BODY_DOWN = np.column_stack([
    (0.0, 1.0, 0.0),   # image right: body right
    (-1.0, 0.0, 0.0),  # image down: body backwards
    (0.0, 0.0, 1.0),   # optical axis: body down
])
# The widest field a lens is projected over: points must stay in front of the camera.
_MAX_HALF_FIELD_DEG = 89.5
# The field cone is this much wider than the image's corners (relative, then absolute), so a
# disc cut by the cone is always cut by the image border first.
_FIELD_MARGIN_REL = 1.05
_FIELD_MARGIN_DEG = 2.0


class LensError(ValueError):
    """The calibration cannot be rendered (the ideal spherical camera, bad numbers)."""


@dataclass(frozen=True)
class Pose:
    """The optical frame seen from NED for one vehicle pose: p_cam = (p_ned - centre) @ A."""

    A: np.ndarray  # (3, 3) = R M: columns are the optical axes in NED
    centre_ned: np.ndarray  # (3,) the optical centre in NED

    def to_cam(self, points_ned: np.ndarray) -> np.ndarray:
        """Points (..., 3) NED -> the optical frame."""
        return (points_ned - self.centre_ned) @ self.A


class Lens:
    """The stand-in's calibrated camera: intrinsics, distortion, image size, mount.

    Built from a `CameraConfig` (the calibration schema the real camera and the companion
    share); the projection is the stand-in's own.
    """

    def __init__(self, camera) -> None:  # camera: companion.config.CameraConfig
        if camera.model not in ("fisheye", "pinhole"):
            raise LensError("the ideal spherical camera has no pixels: nothing to render")
        self.model: str = camera.model
        self.width: int = int(camera.width_px)
        self.height: int = int(camera.height_px)
        self.K = np.array([[camera.fx_px, 0.0, camera.cx_px],
                           [0.0, camera.fy_px, camera.cy_px],
                           [0.0, 0.0, 1.0]])
        self.dist = np.array(camera.distortion, dtype=np.float64)
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.dist))):
            raise LensError("camera intrinsics or distortion are not finite")
        if camera.fx_px <= 0 or camera.fy_px <= 0:
            raise LensError("camera focal lengths must be positive")
        m = camera.mount
        tweak = Rotation.from_euler("ZYX", [m.yaw_deg, m.pitch_deg, m.roll_deg], degrees=True)
        self.mount = tweak.as_matrix() @ _OPTICAL_AXES_IN_BODY_DOWN  # body <- optical
        self.offset_body = np.array(m.offset_m, dtype=np.float64)
        self.focal_px = float(max(camera.fx_px, camera.fy_px))
        self.cos_field = math.cos(self._field_half_angle())
        self._zero = np.zeros(3)

    @property
    def image_bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the image area in pixel coordinates."""
        return -0.5, -0.5, self.width - 0.5, self.height - 0.5

    def pose(self, position_ned, R_ned_body: np.ndarray) -> Pose:
        """The NED -> optical map for the body at `position_ned` with attitude `R_ned_body`."""
        R = np.asarray(R_ned_body, dtype=np.float64)
        centre = np.asarray(position_ned, dtype=np.float64) + R @ self.offset_body
        return Pose(R @ self.mount, centre)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of optical-frame points (..., 3) in front of the camera (z > 0)."""
        pts = np.asarray(points_cam, dtype=np.float64)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 3)
        if len(flat) == 0:
            return np.zeros((*shape, 2))
        if self.model == "fisheye":
            # cv2.fisheye.projectPoints at the identity pose is exactly x/z, y/z and then
            # cv2.fisheye.distortPoints; this skips the Jacobian projectPoints always builds.
            normalized = flat[:, :2] / flat[:, 2:3]
            out = cv2.fisheye.distortPoints(normalized.reshape(-1, 1, 2), self.K, self.dist)
        else:
            out, _ = cv2.projectPoints(flat, self._zero, self._zero, self.K, self.dist)
        return out.reshape(*shape, 2)

    def _field_half_angle(self) -> float:
        """Half-angle (rad) of the cone outline samples are clipped to: a little wider than
        the largest angle off the axis that any point of the image border sees."""
        w, h = self.width, self.height
        border = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5],
                           [w / 2, -0.5], [w / 2, h - 0.5], [-0.5, h / 2], [w - 0.5, h / 2]])
        if self.model == "fisheye":
            fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
            radii = np.hypot((border[:, 0] - cx) / fx, (border[:, 1] - cy) / fy)
            widest = max(_fisheye_angle(float(r), self.dist) for r in radii)
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            norm = cv2.undistortPoints(border.reshape(-1, 1, 2), self.K, self.dist, None, None,
                                       None, criteria).reshape(-1, 2)
            widest = float(np.max(np.arctan(np.hypot(norm[:, 0], norm[:, 1]))))
        return min(widest * _FIELD_MARGIN_REL + math.radians(_FIELD_MARGIN_DEG),
                   math.radians(_MAX_HALF_FIELD_DEG))


def _fisheye_angle(theta_d: float, dist: np.ndarray) -> float:
    """The angle off the axis theta whose Kannala-Brandt image radius is theta_d:
    the smallest positive real root of theta (1 + k1 theta^2 + ... + k4 theta^8) = theta_d,
    or pi when the model never reaches that radius."""
    k1, k2, k3, k4 = (float(k) for k in dist[:4])
    # coefficients, highest degree first: k4 t^9 + k3 t^7 + k2 t^5 + k1 t^3 + t - theta_d
    coeffs = [k4, 0.0, k3, 0.0, k2, 0.0, k1, 0.0, 1.0, -theta_d]
    while coeffs and coeffs[0] == 0.0:
        coeffs.pop(0)
    roots = np.roots(coeffs)
    real = roots[np.abs(roots.imag) < 1e-9].real
    candidates = real[(real > 0.0) & (real <= math.pi)]
    return float(candidates.min()) if len(candidates) else math.pi
