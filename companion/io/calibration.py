"""Camera calibration files -> intrinsics ready for `CameraModel` and `CameraConfig`.

Three formats load without conversion by hand:

- OpenCV `cv2.FileStorage` YAML/XML/JSON as written by calibration tools: `camera_matrix`
  (also `cameraMatrix`, `K`), `distortion_coefficients` (also `dist_coeffs`, `distCoeffs`,
  `D`), `image_width` / `image_height` (or an `image_size` / `imageSize` pair), and the lens
  model from a `fisheye` flag, a `model` / `camera_model` / `distortion_model` name.
- ROS `camera_info` YAML (camera_calibration's output): `image_width`, `image_height`,
  `camera_matrix: {rows, cols, data}`, `distortion_model` (plumb_bob, rational_polynomial,
  equidistant), `distortion_coefficients: {rows, cols, data}`. Read with OpenCV's parser too
  (no YAML library needed).
- TOML with the keys of the `[camera]` table (model, width_px, height_px, fx_px, fy_px,
  cx_px, cy_px, distortion), at the top level or under `[camera]`.

Every error is a `CalibrationError` (a ConfigError) naming the file and the key.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.config import (
    CameraConfig,
    ConfigError,
    MountConfig,
    read_small_file,
    read_toml,
    validate,
)
from companion.core.camera_model import CameraModel, mount_rotation

_PINHOLE_NAMES = {"pinhole", "plumb_bob", "rational_polynomial", "radtan", "radial-tangential",
                  "opencv", "brown", "brown_conrady"}
_FISHEYE_NAMES = {"fisheye", "equidistant", "kannala_brandt", "kannala-brandt", "kb4",
                  "opencv_fisheye"}
_PINHOLE_COUNTS = (0, 4, 5, 8, 12, 14)

_MATRIX_KEYS = ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix")
_DIST_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion", "D")
_MODEL_KEYS = ("distortion_model", "camera_model", "model", "lens_model")


class CalibrationError(ConfigError):
    """A calibration file is unreadable or inconsistent; the message names file and key."""


@dataclass(frozen=True)
class Calibration:
    """Intrinsics of one camera: lens model, image size, K (3x3) and distortion."""

    model: str  # "pinhole" or "fisheye"
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    source: str = "<memory>"

    def config_updates(self) -> dict:
        """The CameraConfig keys this calibration sets (for `CameraConfig.model_copy`)."""
        return {
            "model": self.model, "width_px": self.width, "height_px": self.height,
            "fx_px": float(self.K[0, 0]), "fy_px": float(self.K[1, 1]),
            "cx_px": float(self.K[0, 2]), "cy_px": float(self.K[1, 2]),
            "distortion": [float(v) for v in self.dist],
        }

    def apply_to(self, camera: CameraConfig) -> CameraConfig:
        """The camera config with these intrinsics (rate, latency, mount kept), re-validated."""
        data = camera.model_dump(by_alias=True)
        data.update(self.config_updates())
        data["calibration_file"] = None
        return validate(CameraConfig, data, self.source)

    def to_camera_model(self, mount: MountConfig | None = None) -> CameraModel:
        mount = mount or MountConfig()
        return CameraModel(
            kind=self.model, width=self.width, height=self.height, K=self.K, dist=self.dist,
            R_body_cam=mount_rotation(mount.roll_deg, mount.pitch_deg, mount.yaw_deg),
            t_body_cam=np.array(mount.offset_m, dtype=float),
        )

    def scaled_to(self, width: int, height: int) -> Calibration:
        """The same lens at another resolution of the same aspect ratio (binning, resizing)."""
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise CalibrationError(
                f"{self.source}: calibrated at {self.width}x{self.height}; {width}x{height} has "
                "another aspect ratio (cropped?): recalibrate at that resolution"
            )
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        # Pixel centres sit at integers: the centre shifts by half a pixel under scaling.
        K[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        return Calibration(self.model, width, height, K, self.dist.copy(), self.source)


def load_calibration(path: str | Path) -> Calibration:
    """Load a calibration file (format from its suffix and content); CalibrationError if bad."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file")
    if path.suffix.lower() == ".toml":
        return _from_toml(path)
    if path.suffix.lower() in (".yaml", ".yml", ".xml", ".json"):
        return _from_filestorage(path)
    raise CalibrationError(f"{path}: unknown calibration format (use .yaml, .yml, .xml, .json or .toml)")


def resolve_camera(camera: CameraConfig, config_path: str | Path | None = None) -> CameraConfig:
    """Apply `camera.calibration_file` (relative to the config file) if the config names one."""
    if not camera.calibration_file:
        return camera
    calib_path = Path(camera.calibration_file)
    if not calib_path.is_absolute() and config_path is not None:
        calib_path = Path(config_path).parent / calib_path
    return load_calibration(calib_path).apply_to(camera)


# -------------------------------------------------------------------------------------- TOML


def _from_toml(path: Path) -> Calibration:
    try:
        data = read_toml(path)
        data = {k: v for k, v in data.items() if not k.startswith("_")}
        table = data.get("camera", data)
        if not isinstance(table, dict):
            raise CalibrationError(f"{path}: camera: must be a table")
        cam = validate(CameraConfig, table, str(path))
    except CalibrationError:
        raise
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    K = np.array([[cam.fx_px, 0.0, cam.cx_px], [0.0, cam.fy_px, cam.cy_px], [0.0, 0.0, 1.0]])
    if cam.model == "sphere":
        raise CalibrationError(f"{path}: model: 'sphere' has no intrinsics to calibrate")
    return _checked(cam.model, cam.width_px, cam.height_px, K, np.array(cam.distortion), str(path))


# ------------------------------------------------------------------- OpenCV FileStorage / ROS


def _open_storage(path: Path) -> cv2.FileStorage:
    try:
        text = read_small_file(path).decode("utf-8")
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not readable: {exc}") from None
    is_yaml = path.suffix.lower() in (".yaml", ".yml")
    # ROS writes plain YAML without OpenCV's "%YAML" directive, which OpenCV's parser needs.
    if is_yaml and not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n" + text
    _refuse_a_parse_that_hangs_or_crashes(path, text)
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser errors surface as either
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ else exc
        detail = str(cause).strip().splitlines()[-1] if str(cause).strip() else "parse error"
        raise CalibrationError(f"{path}: not a readable calibration file: {detail}") from None
    if not fs.isOpened() or not fs.root().isMap():
        raise CalibrationError(f"{path}: not a calibration file (no key/value mapping at the top)")
    return fs


PARSE_TIMEOUT_S = 5.0  # OpenCV parses a real calibration file in well under a millisecond


def _refuse_a_parse_that_hangs_or_crashes(path: Path, text: str) -> None:
    """OpenCV's FileStorage parser loops forever on some malformed YAML (found by fuzzing),
    and it runs in C++, where no timeout reaches it. So it first parses the text in a forked
    child, killed after PARSE_TIMEOUT_S; a child that hangs or dies by a signal means the file
    is refused, never parsed here. (Without fork, as on Windows, the parse runs unguarded.)"""
    if not hasattr(os, "fork"):
        return
    pid = os.fork()
    if pid == 0:  # the child: parse, then leave without running any of the parent's cleanup
        try:
            cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        finally:
            os._exit(0)
    deadline = time.monotonic() + PARSE_TIMEOUT_S
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise CalibrationError(f"{path}: not a readable calibration file: OpenCV's parser "
                                   f"did not finish within {PARSE_TIMEOUT_S:g} s (malformed YAML?)")
        time.sleep(0.0005)
    if os.WIFSIGNALED(status):
        raise CalibrationError(f"{path}: not a readable calibration file: OpenCV's parser "
                               f"crashed on it (signal {os.WTERMSIG(status)})")


def _node(fs: cv2.FileStorage, keys: tuple[str, ...]) -> tuple[str | None, cv2.FileNode | None]:
    for key in keys:
        node = fs.getNode(key)
        if not node.empty() and not node.isNone():
            return key, node
    return None, None


def _numbers(node: cv2.FileNode, where: str) -> np.ndarray:
    """A matrix as !!opencv-matrix, a ROS {rows, cols, data} map, or a plain sequence."""
    try:
        if node.isMap():
            data = node.getNode("data")
            if data.empty():
                # Never FileNode.mat() here: on a malformed !!opencv-matrix (no `cols`, say)
                # OpenCV's reader corrupts the heap (found by fuzzing). A well-formed one
                # always has `data`, read below like any other.
                raise CalibrationError(f"{where}: a matrix needs 'data' (rows, cols, data)")
            values = _numbers(data, f"{where}.data")
            rows, cols = node.getNode("rows"), node.getNode("cols")
            if not rows.empty() and not cols.empty():
                r, c = int(rows.real()), int(cols.real())
                if r * c != values.size:
                    raise CalibrationError(
                        f"{where}: rows x cols = {r}x{c} but data has {values.size} numbers"
                    )
                values = values.reshape(r, c)
            return values
        if node.isSeq():
            vals = []
            for i in range(node.size()):
                item = node.at(i)
                if not (item.isReal() or item.isInt()):
                    raise CalibrationError(f"{where}[{i}]: not a number")
                vals.append(item.real())
            return np.array(vals, dtype=np.float64)
        if node.isReal() or node.isInt():
            return np.array([node.real()])
    except cv2.error as exc:
        raise CalibrationError(f"{where}: unreadable matrix: {exc}") from None
    raise CalibrationError(f"{where}: expected a matrix or a list of numbers")


def _integer(fs: cv2.FileStorage, key: str, where: str) -> int | None:
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if not (node.isInt() or node.isReal()):
        raise CalibrationError(f"{where}: {key}: must be a number of pixels")
    value = node.real()
    if value != int(value) or value <= 0:
        raise CalibrationError(f"{where}: {key}: must be a positive whole number, got {value}")
    return int(value)


def _model_name(fs: cv2.FileStorage, where: str) -> str | None:
    for key in _MODEL_KEYS:
        node = fs.getNode(key)
        if node.empty() or node.isNone():
            continue
        if not node.isString():
            raise CalibrationError(f"{where}: {key}: must be a model name")
        name = node.string().strip().lower()
        if name in _PINHOLE_NAMES:
            return "pinhole"
        if name in _FISHEYE_NAMES:
            return "fisheye"
        raise CalibrationError(
            f"{where}: {key}: unsupported lens model {node.string()!r} (plumb_bob, "
            "rational_polynomial, equidistant/fisheye)"
        )
    flag = fs.getNode("fisheye")
    if not flag.empty() and not flag.isNone():
        if flag.isInt() or flag.isReal():
            return "fisheye" if flag.real() else "pinhole"
        if flag.isString() and flag.string().strip().lower() in ("true", "false", "yes", "no"):
            return "fisheye" if flag.string().strip().lower() in ("true", "yes") else "pinhole"
        raise CalibrationError(f"{where}: fisheye: must be 0/1 or true/false")
    return None


def _from_filestorage(path: Path) -> Calibration:
    where = str(path)
    fs = _open_storage(path)
    try:
        key, node = _node(fs, _MATRIX_KEYS)
        if node is None:
            raise CalibrationError(f"{where}: camera_matrix: required key is missing")
        K = _numbers(node, f"{where}: {key}")
        if K.size != 9:
            raise CalibrationError(f"{where}: {key}: must be 3x3, got {K.size} numbers")
        K = K.reshape(3, 3)
        dkey, dnode = _node(fs, _DIST_KEYS)
        dist = np.zeros(0) if dnode is None else _numbers(dnode, f"{where}: {dkey}").ravel()
        width = _integer(fs, "image_width", where)
        height = _integer(fs, "image_height", where)
        if width is None or height is None:
            skey, snode = _node(fs, ("image_size", "imageSize", "resolution"))
            if snode is not None:
                size = _numbers(snode, f"{where}: {skey}").ravel()
                if size.size != 2 or np.any(size <= 0):
                    raise CalibrationError(f"{where}: {skey}: must be [width, height]")
                width, height = int(size[0]), int(size[1])
        if width is None or height is None:
            raise CalibrationError(f"{where}: image_width/image_height: required keys are missing")
        model = _model_name(fs, where)
        if model is None:
            # No model named: OpenCV's fisheye calibration writes exactly 4 coefficients, but
            # so can a pinhole one (k1 k2 p1 p2): refuse to guess.
            if dist.size == 4:
                raise CalibrationError(
                    f"{where}: distortion_model: 4 coefficients fit both a pinhole and a fisheye "
                    "lens; add `fisheye: 1` or `distortion_model: equidistant` / `plumb_bob`"
                )
            model = "pinhole"
        return _checked(model, width, height, K, dist, where)
    finally:
        fs.release()


def _checked(model: str, width: int, height: int, K: np.ndarray, dist: np.ndarray, where: str):
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
        raise CalibrationError(f"{where}: camera_matrix/distortion: contains NaN or infinity")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"{where}: camera_matrix: focal lengths must be positive")
    if abs(K[0, 1]) > 1e-9 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or abs(K[1, 0]) > 1e-9:
        raise CalibrationError(
            f"{where}: camera_matrix: must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)"
        )
    if model == "fisheye" and dist.size != 4:
        raise CalibrationError(
            f"{where}: distortion_coefficients: a fisheye lens takes 4 coefficients, got {dist.size}"
        )
    if model == "pinhole" and dist.size not in _PINHOLE_COUNTS:
        raise CalibrationError(
            f"{where}: distortion_coefficients: a pinhole lens takes 0, 4, 5, 8, 12 or 14 "
            f"coefficients, got {dist.size}"
        )
    if not (0 < width <= 8192 and 0 < height <= 8192):
        raise CalibrationError(f"{where}: image size {width}x{height} outside 1..8192")
    if not (0 <= K[0, 2] < width and 0 <= K[1, 2] < height):
        raise CalibrationError(
            f"{where}: camera_matrix: principal point ({K[0, 2]}, {K[1, 2]}) is outside the "
            f"{width}x{height} image (wrong image size?)"
        )
    return Calibration(model, int(width), int(height), K.astype(np.float64), dist.astype(np.float64), where)
