"""Inputs the fuzz campaigns (tests/fuzz/targets.py) or their review found to crash, hang or
allocate without bound, kept as tests. Each one once escaped as a traceback or never
returned; each must now be a clear, named error."""

from __future__ import annotations

import os

import numpy as np
import pytest

from companion.config import ConfigError, read_toml
from companion.io import frame_protocol as fp
from companion.io.calibration import CalibrationError, load_calibration

pytestmark = pytest.mark.timeout(30)


@pytest.mark.parametrize("special", ["/dev/zero", "/dev/urandom"])
def test_an_include_of_a_device_is_refused_not_read_forever(tmp_path, special):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'include = ["{special}"]\n')
    with pytest.raises(ConfigError, match="not a regular file"):
        read_toml(cfg)


def test_an_include_of_a_fifo_does_not_block(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    cfg = tmp_path / "c.toml"
    cfg.write_text('include = ["pipe.toml"]\n')
    with pytest.raises(ConfigError, match="not a regular file"):
        read_toml(cfg)


def _sparse_file(path, size: int = 64 << 20):
    """A file of `size` bytes that costs no disk (sparse)."""
    with open(path, "wb") as fh:
        fh.truncate(size)
    return path


def test_a_huge_config_file_is_refused_unread(tmp_path):
    with pytest.raises(ConfigError, match="larger than"):
        read_toml(_sparse_file(tmp_path / "big.toml"))


def test_deeply_nested_toml_is_a_config_error(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 100_000)
    with pytest.raises(ConfigError, match="nested too deeply"):
        read_toml(deep)


def test_a_nul_byte_in_an_include_name_is_a_config_error(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('include = ["a\\u0000b.toml"]\n')
    with pytest.raises(ConfigError, match="NUL"):
        read_toml(cfg)


def test_a_calibration_file_that_is_a_device_or_huge_is_refused(tmp_path):
    with pytest.raises(CalibrationError, match="larger than"):
        load_calibration(_sparse_file(tmp_path / "big.yaml"))


def test_a_header_larger_than_the_camera_is_refused_before_its_payload():
    """A peer announcing an 8192 x 8192 frame must not make the decoder allocate 200 MB:
    the header is refused and the decoder resynchronises on the next good frame."""
    huge = fp.pack_header(1, 0, 8192, 8192, fp.PIXEL_BGR8)
    good = fp.pack_frame(2, 40_000, np.zeros((120, 160, 3), np.uint8))
    dec = fp.FrameDecoder(max_size=(160, 120))
    frames = dec.feed(huge + good)
    assert [f.seq for f in frames] == [2]
    assert dec.errors == 1 and "larger than the camera" in dec.last_error
    assert dec.buffered == 0
    with pytest.raises(fp.FrameProtocolError, match="larger than the camera"):
        fp.FrameDecoder(strict=True, max_size=(160, 120)).feed(huge)


def _noise_patch_at_the_bottom_edge() -> np.ndarray:
    """A grey frame with 6x8 random pixels in the bottom-left corner and two blue pixels on
    the last row: the fourth draw of this generator made the detector report a 'blue' blob
    centred at y = 121.2 px in a 120-row image (the signed coverage of the noise around it
    pushed the weighted centroid out of its own pixels)."""
    rng = np.random.default_rng(1)
    for _ in range(4):
        img = np.full((120, 160, 3), 128, np.uint8)
        img[114:120, 0:8] = rng.integers(0, 256, (6, 8, 3)).astype(np.uint8)
        img[119, 2:4] = (220, 70, 40)  # BGR of the blue target
    return img


def test_a_blob_is_never_measured_outside_its_own_pixels():
    from companion.config import CONFIG_DIR, TargetsConfig, validate
    from companion.vision.config import VisionConfig
    from companion.vision.detector import BlobDetector

    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    detector = BlobDetector(targets, VisionConfig())
    blobs = detector.measure_window(_noise_patch_at_the_bottom_edge(), "blue", (0, 107, 15, 120))
    for blob in blobs:
        if blob.rejected is None:
            x0, y0, x1, y1 = blob.bbox
            assert x0 - 1 <= blob.x_px <= x1 + 1 and y0 - 1 <= blob.y_px <= y1 + 1, blob
    assert all(b.rejected for b in blobs if not -0.5 <= b.y_px <= 119.5)


def test_a_malformed_opencv_matrix_is_an_error_not_heap_corruption(tmp_path):
    """An !!opencv-matrix without `cols` and without `data`: OpenCV's FileNode.mat() on such a
    node corrupted the heap (free(): invalid next size) within a few hundred reads, killing
    the process; the loader must refuse it by name without asking OpenCV for the matrix."""
    path = tmp_path / "calib.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
                    "camera_matrix: !!opencv-matrix\n   rows: 3\n   colr: 3\n   dt: d\n"
                    "   t:aad [ 250.0, 0.0, 319.5, 0.0, 250.0, 239.5, 0.0, 0.0, 1.0 ]\n"
                    "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n")
    for _ in range(300):  # the corruption showed up after a few hundred reads
        with pytest.raises(CalibrationError, match="camera_matrix"):
            load_calibration(path)


def test_a_calibration_file_that_hangs_opencvs_parser_is_refused_in_bounded_time(tmp_path):
    """Found by fuzzing: OpenCV's FileStorage loops forever on this malformed YAML (an
    indentation that falls back by uneven steps before a stray bracket), in C++ where no
    timeout reaches. The loader parses it first in a forked child and refuses the file when
    the child does not finish within PARSE_TIMEOUT_S."""
    import time

    from companion.io.calibration import PARSE_TIMEOUT_S

    path = tmp_path / "calib.yaml"
    path.write_text("%YAML:1.0\n   dt: d\n  ncv-matrix\ndi 0.0 ]")
    t0 = time.monotonic()
    with pytest.raises(CalibrationError, match="did not finish"):
        load_calibration(path)
    assert time.monotonic() - t0 < PARSE_TIMEOUT_S + 2.0  # the kill and the wait, no more


def test_the_default_calibration_still_loads_through_the_guarded_parse():
    from pathlib import Path

    calib = load_calibration(Path(__file__).resolve().parents[2] / "deploy" /
                             "camera_calibration.yaml")
    assert calib.width > 0 and calib.K[0, 0] > 0
