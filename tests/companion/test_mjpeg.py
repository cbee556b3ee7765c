"""The MJPEG live view: cv2.VideoCapture reads frames from it, a browser page and snapshots
exist, nothing is encoded while nobody watches."""

from __future__ import annotations

import socket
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


# ------------------------------------------------------------- bounded clients, slow clients


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    return s


def _wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_connections_over_the_cap_get_503_without_a_thread():
    with MjpegServer(port=0, max_clients=3, client_timeout_s=30.0) as srv:
        silent = [_connect(srv.port) for _ in range(3)]  # never send a request line
        assert _wait_until(lambda: srv.connections == 3, 5.0)
        threads_before = threading.active_count()
        extra = [_connect(srv.port) for _ in range(20)]
        for s in extra:
            assert s.recv(64).startswith(b"HTTP/1.0 503")
            s.close()
        assert srv.refused == 20
        assert threading.active_count() <= threads_before + 1
        for s in silent:
            s.close()


def test_a_client_that_never_finishes_its_request_is_dropped_after_the_timeout():
    with MjpegServer(port=0, max_clients=1, client_timeout_s=0.3) as srv:
        slow = _connect(srv.port)
        slow.sendall(b"GET /snap")  # and nothing more
        assert _wait_until(lambda: srv.connections == 1, 5.0)
        assert _wait_until(lambda: srv.connections == 0, 3.0)  # freed by the timeout
        srv.publish(np.zeros((8, 8, 3), np.uint8))
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/snapshot.jpg",
                                    timeout=5.0) as resp:
            assert resp.status == 200
        slow.close()


def test_a_viewer_that_stops_reading_is_dropped():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8) for _ in range(2)]
    with MjpegServer(port=0, max_clients=2, client_timeout_s=0.3, max_fps=200.0,
                     quality=95) as srv:
        viewer = _connect(srv.port)
        viewer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        viewer.sendall(b"GET /stream.mjpg HTTP/1.0\r\n\r\n")  # then never reads
        assert _wait_until(lambda: srv.viewers == 1, 5.0)
        deadline = time.monotonic() + 10.0
        i = 0
        while srv.viewers and time.monotonic() < deadline:  # noisy ~1 MB JPEGs fill the pipe
            srv.publish(frames[i % 2])
            i += 1
            time.sleep(0.01)
        assert srv.viewers == 0 and srv.connections == 0
        viewer.close()
