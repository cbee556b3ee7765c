"""Camera models: pixel <-> ray round trips through OpenCV, the default mount, errors."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import CONFIG_DIR, CameraConfig, read_toml, validate
from companion.core.camera_model import R_BODY_FROM_CAM_DOWN, CameraModel, mount_rotation
from companion.core.errors import CameraModelError


def default_camera() -> CameraModel:
    data = read_toml(CONFIG_DIR / "camera_default.toml")
    return CameraModel.from_config(validate(CameraConfig, data["camera"]))


def pinhole() -> CameraModel:
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    return CameraModel("pinhole", 640, 480, K, np.array([-0.2, 0.05, 0.001, -0.001, 0.0]))


@pytest.mark.parametrize("make", [default_camera, pinhole])
def test_project_then_unproject_round_trips(make):
    cam = make()
    rng = np.random.default_rng(3)
    # rays within 50 degrees of the optical axis
    theta = rng.uniform(0, np.radians(50), 200)
    phi = rng.uniform(0, 2 * np.pi, 200)
    rays = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    px = cam.project_cam(rays)
    back = cam.pixels_to_rays_cam(px)
    np.testing.assert_allclose(back, rays, atol=1e-7)


def test_default_mount_looks_down_with_image_top_forward():
    R = R_BODY_FROM_CAM_DOWN
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, 1])  # optical axis = body down
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0])  # image right = body right
    np.testing.assert_allclose(R @ [0, -1, 0], [1, 0, 0])  # image up = body forward
    np.testing.assert_allclose(mount_rotation(0, 0, 0), R)


def test_principal_point_is_straight_down_in_body():
    cam = default_camera()
    ray = cam.pixels_to_rays_body(np.array([[cam.K[0, 2], cam.K[1, 2]]]))
    np.testing.assert_allclose(ray[0], [0, 0, 1], atol=1e-12)


def test_fisheye_needs_four_coefficients():
    with pytest.raises(CameraModelError, match="4 distortion"):
        CameraModel("fisheye", 640, 480, np.eye(3), np.zeros(5))


def test_non_finite_pixels_are_rejected():
    with pytest.raises(CameraModelError, match="not finite"):
        default_camera().pixels_to_rays_cam(np.array([[np.nan, 3.0]]))


def test_points_behind_the_camera_are_rejected():
    with pytest.raises(CameraModelError, match="behind"):
        default_camera().project_cam(np.array([[0.0, 0.0, -1.0]]))
