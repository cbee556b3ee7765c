"""Asking a cv2.VideoCapture camera for a pixel format (`/dev/video0?fourcc=MJPG`): the
request is checked against what the capture then delivers, with errors naming both."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.io.camera_sources import CameraOpenError, CaptureSource, open_source
from companion.io.capture_source import fourcc_text

pytestmark = pytest.mark.timeout(60)


def _mjpg_video(path) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    assert writer.isOpened()
    for i in range(3):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    return str(path)


def test_fourcc_codes_read_back_as_text():
    assert fourcc_text(cv2.VideoWriter_fourcc(*"MJPG")) == "MJPG"
    assert fourcc_text(cv2.VideoWriter_fourcc(*"YUYV")) == "YUYV"
    assert fourcc_text(0) == ""


def test_a_capture_that_delivers_the_asked_format_opens_and_another_is_named(tmp_path):
    """A file's capture cannot switch formats, so it stands in for a camera that refuses."""
    video = _mjpg_video(tmp_path / "mjpg.avi")
    with CaptureSource(video, is_file=True, fourcc="MJPG") as src:
        assert src.read().image.shape == (48, 64, 3)
    with pytest.raises(CameraOpenError, match="asked for YUYV frames but it delivers MJPG"):
        CaptureSource(video, is_file=True, fourcc="YUYV")


@pytest.mark.parametrize("name, message", [
    ("0?fourcc=MJPEG", "fourcc must be 4 letters or digits"),
    ("/dev/video0?exposure=3", "unknown camera option \\['exposure'\\]"),
    ("/dev/video0?fourcc=MJ-G", "fourcc must be 4 letters or digits"),
])
def test_bad_camera_options_are_named(name, message):
    with pytest.raises(CameraOpenError, match=message):
        open_source(name)
