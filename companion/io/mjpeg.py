"""MJPEG-over-HTTP live view on 127.0.0.1, for people (a browser) and `cv2.VideoCapture`.

Shared by the stand-in's camera view (default port 8090) and the companion's debug view
(8091). Pages:

    /              a minimal HTML page showing the stream
    /stream.mjpg   multipart/x-mixed-replace JPEG stream (also /stream, /video)
    /snapshot.jpg  the latest frame as one JPEG

`publish(image)` is O(1) and never blocks the caller's loop: it only stores a reference to the
newest frame. JPEG encoding happens in the viewers' threads, once per new frame however many
viewers there are, at most `max_fps` times a second, and not at all while nobody watches. This
view is for people only: the control path gets raw frames (companion.io.frame_protocol).

It can never starve the process it runs in: at most `max_clients` connections are served at
once (one thread each; the next ones get a 503 and are closed without a thread), and every
connection has a socket timeout, so a client that sends its request too slowly or stops
reading the stream is dropped after `client_timeout_s`.

    cv2.VideoCapture("http://127.0.0.1:8090/stream.mjpg")
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

STAND_IN_PORT = 8090
COMPANION_DEBUG_PORT = 8091
_BOUNDARY = "frame"
DEFAULT_MAX_CLIENTS = 8
DEFAULT_CLIENT_TIMEOUT_S = 5.0
_BUSY = b"HTTP/1.0 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"


class _BoundedHTTPServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with a cap on concurrent connections: over the cap a connection is
    answered 503 from the accepting thread (non-blocking send) and closed, so a flood of
    clients costs no threads."""

    daemon_threads = True

    def __init__(self, address, handler, max_clients: int) -> None:
        super().__init__(address, handler)
        self.max_clients = max_clients
        self._active = 0
        self._active_lock = threading.Lock()
        self.refused = 0

    @property
    def active(self) -> int:
        with self._active_lock:
            return self._active

    def process_request(self, request, client_address) -> None:
        with self._active_lock:
            full = self._active >= self.max_clients
            if not full:
                self._active += 1
        if full:
            self.refused += 1
            with contextlib.suppress(OSError):
                request.setblocking(False)
                request.send(_BUSY)
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._release()
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release()

    def _release(self) -> None:
        with self._active_lock:
            self._active -= 1


class MjpegServerError(RuntimeError):
    """The live view cannot start; the message says why."""


class MjpegServer:
    """Serves the newest published frame as an MJPEG stream (and snapshots) over HTTP."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = STAND_IN_PORT,
        *,
        title: str = "camera",
        quality: int = 80,
        max_fps: float = 15.0,
        max_clients: int = DEFAULT_MAX_CLIENTS,
        client_timeout_s: float = DEFAULT_CLIENT_TIMEOUT_S,
    ) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise MjpegServerError(f"the live view listens on loopback only, not {host!r}")
        if not 1 <= quality <= 100:
            raise MjpegServerError(f"JPEG quality must be 1..100, got {quality}")
        if not max_fps > 0:
            raise MjpegServerError(f"max_fps must be positive, got {max_fps}")
        if not 1 <= int(max_clients) <= 256:
            raise MjpegServerError(f"max_clients must be 1..256, got {max_clients}")
        if not 0.1 <= float(client_timeout_s) <= 600.0:
            raise MjpegServerError(f"client_timeout_s must be 0.1..600 s, got {client_timeout_s}")
        self.max_clients, self.client_timeout_s = int(max_clients), float(client_timeout_s)
        self.host, self.port, self.title = host, int(port), title
        self.quality, self.min_interval_s = int(quality), 1.0 / max_fps
        self._cond = threading.Condition()
        self._image: np.ndarray | None = None
        self._seq = 0
        self._jpeg: bytes | None = None
        self._jpeg_seq = -1
        self._encode_lock = threading.Lock()
        self._viewers = 0
        self._closing = False
        self._httpd: _BoundedHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self.encoded = 0  # JPEG encodes so far (zero while nobody watches)

    # ------------------------------------------------------------------------ lifecycle

    def start(self) -> MjpegServer:
        if self._httpd is not None:
            return self
        handler = _make_handler(self)
        try:
            httpd = _BoundedHTTPServer((self.host, self.port), handler, self.max_clients)
        except OSError as exc:
            raise MjpegServerError(
                f"cannot serve the live view on {self.host}:{self.port}: {exc.strerror} "
                "(another viewer server running? choose another port)"
            ) from None
        self._httpd = httpd
        self.port = httpd.server_address[1]
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.2}, name="mjpeg", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        if self._httpd is None:
            return
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._httpd = None

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/stream.mjpg"

    @property
    def viewers(self) -> int:
        with self._cond:
            return self._viewers

    @property
    def connections(self) -> int:
        """Connections being served now (streams, pages and snapshots)."""
        return self._httpd.active if self._httpd is not None else 0

    @property
    def refused(self) -> int:
        """Connections turned away because `max_clients` were being served."""
        return self._httpd.refused if self._httpd is not None else 0

    # ----------------------------------------------------------------------- publishing

    def publish(self, image: np.ndarray) -> None:
        """Offer the newest frame (BGR or grey uint8). Keeps a reference: do not modify it."""
        with self._cond:
            self._image = image
            self._seq += 1
            self._cond.notify_all()

    # -------------------------------------------------------------- used by the handlers

    def _wait_newer(self, seq: int, timeout_s: float) -> int | None:
        """The sequence number of a frame newer than `seq`, or None (timeout or closing)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._seq <= seq and not self._closing:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return None if self._closing else self._seq

    def _jpeg_latest(self) -> tuple[int, bytes] | None:
        """The newest frame as JPEG, encoded once per frame for all viewers."""
        with self._cond:
            image, seq = self._image, self._seq
        if image is None:
            return None
        with self._encode_lock:
            if self._jpeg_seq != seq:
                ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                if not ok:
                    return None
                self._jpeg, self._jpeg_seq = buf.tobytes(), seq
                self.encoded += 1
            return self._jpeg_seq, self._jpeg  # type: ignore[return-value]

    def _viewer(self, delta: int) -> None:
        with self._cond:
            self._viewers += delta

    @property
    def closing(self) -> bool:
        return self._closing


def _make_handler(server: MjpegServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.0"
        server_version = "ibvs-mjpeg/1"
        timeout = server.client_timeout_s  # StreamRequestHandler: the socket's timeout

        def log_message(self, format: str, *args) -> None:  # noqa: A002 - quiet by design
            return

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._page()
            elif path in ("/stream.mjpg", "/stream", "/video", "/video.mjpg"):
                self._stream()
            elif path in ("/snapshot.jpg", "/snapshot"):
                self._snapshot()
            else:
                self.send_error(404, "try /stream.mjpg or /snapshot.jpg")

        def _page(self) -> None:
            body = (
                f"<!doctype html><html><head><title>{server.title}</title></head>"
                f"<body style='margin:0;background:#222'><img src='/stream.mjpg' "
                f"style='max-width:100%' alt='{server.title}'></body></html>"
            ).encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _snapshot(self) -> None:
            if server._wait_newer(0, 2.0) is None and server._image is None:
                self.send_error(503, "no frame published yet")
                return
            latest = server._jpeg_latest()
            if latest is None:
                self.send_error(503, "no frame published yet")
                return
            self.send_response(200)
            self.send_header("Content-Type", "image/jpeg")
            self.send_header("Content-Length", str(len(latest[1])))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(latest[1])

        def _stream(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={_BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Pragma", "no-cache")
            self.end_headers()
            server._viewer(+1)
            sent_seq = 0
            last_sent = 0.0
            try:
                with contextlib.suppress(OSError):
                    self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                while not server.closing:
                    if server._wait_newer(sent_seq, 1.0) is None:
                        continue
                    wait = server.min_interval_s - (time.monotonic() - last_sent)
                    if wait > 0:
                        time.sleep(wait)
                    latest = server._jpeg_latest()
                    if latest is None:
                        continue
                    sent_seq, jpeg = latest
                    last_sent = time.monotonic()
                    self.wfile.write(
                        f"--{_BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(jpeg)}\r\n\r\n".encode() + jpeg + b"\r\n"
                    )
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
                pass  # the viewer went away
            finally:
                server._viewer(-1)

    return Handler
