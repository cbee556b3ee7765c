"""Calibration files: OpenCV FileStorage (as cv2 writes it), ROS camera_info YAML, TOML; and
clear errors naming the file and key."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.config import CameraConfig
from companion.io.calibration import (
    CalibrationError,
    load_calibration,
    resolve_camera,
)

K = np.array([[251.5, 0.0, 321.0], [0.0, 250.5, 238.0], [0.0, 0.0, 1.0]])

ROS_YAML = """image_width: 640
image_height: 480
camera_name: downward
camera_matrix:
  rows: 3
  cols: 3
  data: [251.5, 0.0, 321.0, 0.0, 250.5, 238.0, 0.0, 0.0, 1.0]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: {n}
  data: [{coeffs}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [251.5, 0.0, 321.0, 0.0, 0.0, 250.5, 238.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def _write_cv(path, dist, **extra):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.asarray(dist, dtype=float).reshape(1, -1))
    for key, value in extra.items():
        fs.write(key, value)
    fs.release()


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json"])
def test_opencv_filestorage_pinhole(tmp_path, suffix):
    path = tmp_path / f"cam{suffix}"
    _write_cv(path, [-0.2, 0.05, 0.001, -0.001, 0.0])
    cal = load_calibration(path)
    assert cal.model == "pinhole" and (cal.width, cal.height) == (640, 480)
    assert np.allclose(cal.K, K) and np.allclose(cal.dist, [-0.2, 0.05, 0.001, -0.001, 0.0])
    model = cal.to_camera_model()
    # The loaded model projects and back-projects consistently.
    ray = model.pixels_to_rays_cam(np.array([[100.0, 50.0]]))
    assert np.allclose(model.project_cam(ray), [[100.0, 50.0]], atol=1e-3)


def test_opencv_filestorage_fisheye_flag_and_name(tmp_path):
    a = tmp_path / "a.yaml"
    _write_cv(a, [0.02, -0.005, 0.001, 0.0], fisheye=1)
    b = tmp_path / "b.yaml"
    _write_cv(b, [0.02, -0.005, 0.001, 0.0], distortion_model="equidistant")
    for path in (a, b):
        cal = load_calibration(path)
        assert cal.model == "fisheye" and cal.dist.size == 4


def test_four_coefficients_without_a_model_name_are_refused(tmp_path):
    path = tmp_path / "ambiguous.yaml"
    _write_cv(path, [0.02, -0.005, 0.0, 0.0])
    with pytest.raises(CalibrationError, match="ambiguous.yaml: distortion_model: 4 coefficients"):
        load_calibration(path)


@pytest.mark.parametrize(
    "model, coeffs, kind",
    [
        ("plumb_bob", [-0.1, 0.01, 0.0, 0.0, 0.0], "pinhole"),
        ("rational_polynomial", [-0.1, 0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0], "pinhole"),
        ("equidistant", [0.02, -0.005, 0.0, 0.0], "fisheye"),
    ],
)
def test_ros_camera_info_yaml(tmp_path, model, coeffs, kind):
    path = tmp_path / "camera_info.yaml"
    path.write_text(ROS_YAML.format(model=model, n=len(coeffs), coeffs=", ".join(map(str, coeffs))))
    cal = load_calibration(path)
    assert cal.model == kind and np.allclose(cal.K, K) and np.allclose(cal.dist, coeffs)
    cam = cal.apply_to(CameraConfig(rate_hz=30.0))
    assert cam.model == kind and cam.fx_px == 251.5 and cam.rate_hz == 30.0


def test_toml_and_resolve_relative_to_config(tmp_path):
    (tmp_path / "lens.toml").write_text(
        "[camera]\nmodel = 'pinhole'\nwidth_px = 1280\nheight_px = 720\nfx_px = 600.0\n"
        "fy_px = 601.0\ncx_px = 640.0\ncy_px = 360.0\ndistortion = [-0.1, 0.02, 0.0, 0.0, 0.0]\n"
    )
    cfg = CameraConfig(calibration_file="lens.toml", latency_ms=30.0)
    cam = resolve_camera(cfg, tmp_path / "companion.toml")
    assert (cam.width_px, cam.fy_px, cam.latency_ms) == (1280, 601.0, 30.0)
    assert cam.calibration_file is None


def test_scaling_keeps_the_lens(tmp_path):
    path = tmp_path / "c.yaml"
    _write_cv(path, [-0.2, 0.05, 0.0, 0.0, 0.0])
    cal = load_calibration(path)
    half = cal.scaled_to(320, 240)
    ray_full = cal.to_camera_model().pixels_to_rays_cam(np.array([[99.5, 49.5]]))
    ray_half = half.to_camera_model().pixels_to_rays_cam(np.array([[49.5, 24.5]]))
    assert np.allclose(ray_full, ray_half, atol=1e-9)
    with pytest.raises(CalibrationError, match="aspect ratio"):
        cal.scaled_to(640, 360)


@pytest.mark.parametrize(
    "text, message",
    [
        ("image_width: 640\nimage_height: 480\n", "camera_matrix: required key is missing"),
        (
            "image_width: 640\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
            "  data: [250, 0, 320, 0, 250, 240, 0, 0, 1]\n",
            "image_width/image_height",
        ),
        (
            "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
            "  data: [250, 0, 320, 0, 250, 240, 0, 0]\n",
            "rows x cols = 3x3 but data has 8",
        ),
        (
            "image_width: 640\nimage_height: 480\ndistortion_model: unicorn\ncamera_matrix:\n"
            "  rows: 3\n  cols: 3\n  data: [250, 0, 320, 0, 250, 240, 0, 0, 1]\n",
            "distortion_model: unsupported lens model",
        ),
        (
            "image_width: 64\nimage_height: 48\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
            "  data: [250, 0, 320, 0, 250, 240, 0, 0, 1]\n",
            "principal point",
        ),
        ("just: [unbalanced\n", "calib.yaml"),
    ],
)
def test_bad_files_name_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "calib.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(path)
    assert "calib.yaml" in str(info.value)


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "nope.yaml")
    (tmp_path / "x.ini").write_text("a=1")
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_calibration(tmp_path / "x.ini")
    (tmp_path / "bad.toml").write_text("[camera]\nfx_px = -1\n")
    with pytest.raises(CalibrationError, match="camera.fx_px|fx_px"):
        load_calibration(tmp_path / "bad.toml")
