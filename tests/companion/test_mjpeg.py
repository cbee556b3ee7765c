"""The MJPEG live view: cv2.VideoCapture reads frames from it, a browser page and snapshots
exist, nothing is encoded while nobody watches."""

from __future__ import annotations

import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from companion.io.mjpeg import MjpegServer, MjpegServerError

pytestmark = pytest.mark.timeout(60)


def _frame(value: int) -> np.ndarray:
    img = np.full((120, 160, 3), value, np.uint8)
    cv2.circle(img, (80, 60), 30, (0, 0, 255), -1)
    return img


class _Publisher:
    """Publishes frames from a thread, as the stand-in's loop would, until stopped."""

    def __init__(self, server: MjpegServer) -> None:
        self.server, self.stop = server, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        i = 0
        while not self.stop.is_set():
            self.server.publish(_frame(60 + i % 10))
            i += 1
            time.sleep(0.02)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=5)


def test_videocapture_reads_the_stream():
    with MjpegServer(port=0, max_fps=30) as server, _Publisher(server):
        time.sleep(0.1)
        assert server.encoded == 0  # nobody watching yet: nothing encoded
        cap = cv2.VideoCapture(server.url, cv2.CAP_FFMPEG,
                               [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 10000,
                                cv2.CAP_PROP_READ_TIMEOUT_MSEC, 10000])
        try:
            assert cap.isOpened()
            ok, img = cap.read()
            assert ok and img.shape == (120, 160, 3)
            # The red disc survived JPEG: centre red, corner grey.
            b, g, r = (int(v) for v in img[60, 80])
            assert r > 200 and g < 60 and b < 60
            assert abs(int(img[5, 5, 1]) - 65) < 15
        finally:
            cap.release()
        assert server.encoded >= 1


def test_page_and_snapshot():
    with MjpegServer(port=0, title="stand-in camera") as server:
        server.publish(_frame(100))
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/", timeout=5) as resp:
            page = resp.read().decode()
        assert "stream.mjpg" in page and "stand-in camera" in page
        url = f"http://127.0.0.1:{server.port}/snapshot.jpg"
        with urllib.request.urlopen(url, timeout=5) as resp:
            assert resp.headers["Content-Type"] == "image/jpeg"
            img = cv2.imdecode(np.frombuffer(resp.read(), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (120, 160, 3)
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/nope", timeout=5)


def test_port_in_use_is_a_clear_error():
    with MjpegServer(port=0) as server, pytest.raises(MjpegServerError, match="cannot serve"):
        MjpegServer(port=server.port).start()
    with pytest.raises(MjpegServerError, match="loopback only"):
        MjpegServer(host="0.0.0.0")
