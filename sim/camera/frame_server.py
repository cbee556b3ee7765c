"""Serves the stand-in's frames to the companion over loopback TCP (default 127.0.0.1:5610),
raw or, as a USB camera sends MJPEG, one JPEG per frame (`encoding`, `[frames]` in the config).

Framing: `companion.io.frame_protocol` (docs/FRAME_PROTOCOL.md). Every connected client gets
every frame it can keep up with; a slow client gets the newest frame and the ones it could not
take are dropped, never queued: each client has one frame in flight and one "latest" slot,
and a newer publish overwrites the slot.

Threading: the stand-in's loop is synchronous, so `publish()` never blocks. It stores the frame
in each client's slot and makes one non-blocking send attempt right away (on loopback a whole
frame usually fits in the socket buffer, so it is delivered before publish returns); whatever
does not fit is finished by a background thread that also accepts and drops clients. JPEG
frames are encoded once for all clients: in real time by an encoder thread
(`frame_encoder.FrameEncoder`), not in publish(), a client's frame being sent, and the tick
records after it, once it is encoded; in lockstep by publish() itself (~1 ms), so a tick's
frames are whole records before its tick record, however the threads are scheduled.

Lockstep (docs/LOCKSTEP.md): call `publish()` for the tick's frame (it returns the seq the tick
marker names), then `publish_tick(t_us)`, optionally `flush()` (a bounded wait until every
client has the bytes in its kernel socket buffer, for a reader that drains its socket),
before sending the tick's marker and waiting for the companion's reply. The companion waits
for the tick record (SimSource.frame_at_tick), so its reply to tick N always uses frame N,
whatever the thread scheduling. See docs/FRAME_PROTOCOL.md, "Lockstep".
"""

from __future__ import annotations

import contextlib
import fcntl
import selectors
import socket
import termios
import threading
import time
from dataclasses import dataclass

import numpy as np

from companion.io.frame_protocol import FLAG_LOCKSTEP, pack_header, pack_tick, pixel_format_of
from sim.camera.frame_encoder import ENCODINGS, EncodeJob, FrameEncoder

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5610


class FrameServerError(RuntimeError):
    """The frame server cannot start or was used wrongly; the message says why."""


@dataclass
class _Outgoing:
    seq: int
    parts: list[memoryview] | None  # None: its JPEG is still being encoded (`job`)
    remaining: int
    job: EncodeJob | None = None

    @property
    def ready(self) -> bool:
        """Its bytes exist: it can be sent (a JPEG frame waits for its encoder)."""
        if self.parts is None and self.job is not None and self.job.parts is not None:
            self.parts = list(self.job.parts)
            self.remaining = sum(len(p) for p in self.parts)
        return self.parts is not None


@dataclass
class _Client:
    sock: socket.socket
    address: tuple
    current: _Outgoing | None = None  # partly sent
    latest: _Outgoing | None = None  # waiting; a newer frame replaces it
    tick: _Outgoing | None = None  # waiting tick record, sent after `latest`; newer replaces it
    sent: int = 0
    dropped: int = 0
    dead: bool = False  # a send failed; the I/O thread forgets it (it owns the selector)


def _unacked_bytes(sock: socket.socket) -> int:
    """Bytes in a TCP socket's send queue not yet acknowledged by the peer (Linux SIOCOUTQ);
    0 where the platform cannot tell."""
    try:
        buf = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
        return int.from_bytes(buf, "little", signed=True)
    except (OSError, ValueError):
        return 0


class FrameServer:
    """TCP server sending each published frame to every client (newest-frame-wins).

    host/port: where to listen (127.0.0.1 only, by design; port 0 picks a free one, see
    `.port`). lockstep: mark frames with the lockstep flag. encoding: "raw" pixels or
    "mjpeg" (one JPEG per frame at `jpeg_quality`, 1-100).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 lockstep: bool = False, encoding: str = "raw", jpeg_quality: int = 80):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise FrameServerError(f"the frame server listens on loopback only, not {host!r}")
        if encoding not in ENCODINGS:
            raise FrameServerError(f"unknown frame encoding {encoding!r} (one of {ENCODINGS})")
        if not 1 <= jpeg_quality <= 100:
            raise FrameServerError(f"jpeg_quality must be 1..100, got {jpeg_quality}")
        self.encoding = encoding
        self._encoder: FrameEncoder | None = None
        if encoding == "mjpeg":
            self._encoder = FrameEncoder(jpeg_quality, wanted=self._wanted, done=self._encoded)
        self.host = host
        self.port = int(port)
        self.lockstep = lockstep
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._clients: dict[int, _Client] = {}
        self._listener: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._seq = 0
        self.published = 0
        self.dropped = 0
        self.disconnects = 0
        self.flush_timeouts = 0

    # ------------------------------------------------------------------------- lifecycle

    def start(self) -> FrameServer:
        if self._running:
            return self
        try:
            listener = socket.create_server((self.host, self.port), reuse_port=False)
        except OSError as exc:
            raise FrameServerError(
                f"cannot listen for camera clients on {self.host}:{self.port}: {exc.strerror} "
                "(is another stand-in running? choose another port)"
            ) from None
        listener.setblocking(False)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, "accept")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._running = True
        self._thread = threading.Thread(target=self._run, name="frame-server", daemon=True)
        self._thread.start()
        if self._encoder is not None and not self.lockstep:
            self._encoder.start()  # in lockstep, publish() encodes (see there)
        return self

    def close(self) -> None:
        if not self._running:
            return
        self._running = False
        if self._encoder is not None:
            self._encoder.close()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            for client in list(self._clients.values()):
                self._drop(client)
            self._idle.notify_all()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        if self._selector is not None:
            self._selector.close()

    def __enter__(self) -> FrameServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def url(self) -> str:
        return f"sim://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    # -------------------------------------------------------------------------- publishing

    def publish(self, image: np.ndarray, exposure_us: int, seq: int | None = None) -> int:
        """Queue a frame for every client without blocking; returns its sequence number.

        The image is sent (or encoded) from memory as it is (no copy): do not modify it
        afterwards (the renderer returns a fresh array per frame).
        """
        if not self._running:
            raise FrameServerError("publish() before start() or after close()")
        image = np.ascontiguousarray(image)
        fmt = pixel_format_of(image)
        if seq is None:
            seq = self._seq
        self._seq = int(seq) + 1
        flags = FLAG_LOCKSTEP if self.lockstep else 0
        header = pack_header(int(seq), int(exposure_us), image.shape[1], image.shape[0], fmt, flags)
        inline = None
        if self._encoder is not None and self.lockstep and self._clients:
            # Lockstep: encoded here, before the tick's record can follow it. On the encoder
            # thread, a frame still encoding holds back the tick records behind it, and which
            # of them a late frame's successor then replaces depends on the scheduling: the
            # companion would file frames under other ticks from one run to the next.
            inline = self._encoder.encode_now(
                EncodeJob(int(seq), int(exposure_us), image, flags, header))
        with self._lock:
            self.published += 1
            if not self._clients:  # nobody connected: counted, nothing to queue or wake
                return int(seq)
            job, parts = None, None
            if inline is not None:
                parts = inline
            elif self._encoder is not None:
                job = EncodeJob(int(seq), int(exposure_us), image, flags, header)
            else:
                parts = [memoryview(header), memoryview(image).cast("B")]
            for client in list(self._clients.values()):
                if client.dead:
                    continue
                out = _Outgoing(int(seq), None if parts is None else list(parts),
                                sum(len(p) for p in parts or ()), job)
                if client.current is None:
                    client.current = out
                    self._send_some(client)
                else:
                    if client.latest is not None:
                        client.dropped += 1
                        self.dropped += 1
                    client.latest = out
            busy = any(c.current is not None for c in self._clients.values())
        if job is not None:
            self._encoder.submit(job)  # type: ignore[union-attr]
        if busy:
            self._wake()
        return int(seq)

    def publish_tick(self, time_us: int) -> None:
        """Tell every client that all frames up to autopilot time `time_us` have been sent.

        A lockstep stand-in calls this once per tick, after that tick's publish() (if any) and
        before flush(): the companion waits for it (SimSource.frame_at_tick) and so knows,
        without guessing about thread timing, that it holds every frame due at that tick.
        """
        if not self._running:
            raise FrameServerError("publish_tick() before start() or after close()")
        record = pack_tick(max(self._seq - 1, 0), int(time_us), FLAG_LOCKSTEP if self.lockstep else 0)
        with self._lock:
            for client in list(self._clients.values()):
                if client.dead:
                    continue
                out = _Outgoing(-1, [memoryview(record)], len(record))
                if client.current is None:
                    client.current = out
                    self._send_some(client)
                else:
                    client.tick = out
            busy = any(c.current is not None for c in self._clients.values())
        if busy:
            self._wake()

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait (bounded) until every keeping-up client has received everything published.

        "Received" means in the client's kernel receive queue: every byte handed to the
        socket and acknowledged by the peer's TCP (the send queue is empty, SIOCOUTQ). A
        client that is already behind (a frame of its was superseded, it has one waiting)
        is not waited for: a stalled viewer must not slow a lockstep run to its timeout on
        every tick. True if every waited-for client got everything; False on timeout.
        """
        deadline = time.monotonic() + timeout_s
        with self._lock:
            waited = [c for c in self._clients.values() if c.latest is None and not c.dead]
            while True:
                pending = [c for c in waited if c.sock.fileno() in self._clients and (
                    c.current is not None or c.latest is not None or c.tick is not None
                    or _unacked_bytes(c.sock) > 0)]
                if not pending:
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or not self._running:
                    self.flush_timeouts += 1
                    return False
                # Sends are event driven (notify); kernel acks are not: poll those briefly.
                self._idle.wait(min(left, 0.0005 if all(c.current is None for c in pending)
                                    else 0.05))

    def stats(self) -> dict:
        with self._lock:
            return {
                "encoding": self.encoding,
                **(self._encoder.stats() if self._encoder is not None else {}),
                "clients": len(self._clients),
                "published": self.published,
                "dropped": self.dropped,
                "disconnects": self.disconnects,
                "flush_timeouts": self.flush_timeouts,
                "sent_per_client": [c.sent for c in self._clients.values()],
            }

    # --------------------------------------------------------------------- the I/O thread

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")  # type: ignore[union-attr]

    def _run(self) -> None:
        sel = self._selector
        assert sel is not None
        while self._running:
            for key, events in sel.select(timeout=0.1):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    with contextlib.suppress(OSError):
                        while self._wake_r.recv(4096):  # type: ignore[union-attr]
                            pass
                else:
                    self._service(key.fileobj, events)  # type: ignore[arg-type]
            self._update_interest()

    def _accept(self) -> None:
        try:
            sock, address = self._listener.accept()  # type: ignore[union-attr]
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._clients[sock.fileno()] = _Client(sock, address)
        self._selector.register(sock, selectors.EVENT_READ, "client")  # type: ignore[union-attr]

    def _service(self, sock: socket.socket, events: int) -> None:
        with self._lock:
            client = self._clients.get(sock.fileno())
            if client is None:
                return
            if events & selectors.EVENT_READ:
                try:
                    data = sock.recv(4096)  # clients have nothing to say; EOF means gone
                except BlockingIOError:
                    data = b"?"
                except OSError:
                    data = b""
                if not data:
                    self._drop(client)
                    return
            if events & selectors.EVENT_WRITE:
                self._send_some(client)

    def _update_interest(self) -> None:
        with self._lock:
            for client in list(self._clients.values()):
                if client.dead:
                    self._drop(client)
                    continue
                want = selectors.EVENT_READ
                if client.current is not None and client.current.ready:
                    want |= selectors.EVENT_WRITE
                try:
                    self._selector.modify(client.sock, want, "client")  # type: ignore[union-attr]
                except (KeyError, ValueError, OSError):
                    self._drop(client)

    def _send_some(self, client: _Client) -> None:
        """Non-blocking: send what the socket takes; move on to the latest frame when done."""
        while client.current is not None:
            out = client.current
            if not out.ready:
                return  # the encoder sends it when its JPEG is done (`_encoded`)
            assert out.parts is not None
            try:
                n = client.sock.sendmsg(out.parts)
            except BlockingIOError:
                return
            except OSError:
                client.dead = True
                client.current = client.latest = client.tick = None
                self._idle.notify_all()
                self._wake()
                return
            out.remaining -= n
            while n and out.parts:
                head = out.parts[0]
                if n >= len(head):
                    n -= len(head)
                    out.parts.pop(0)
                else:
                    out.parts[0] = head[n:]
                    n = 0
            if out.remaining > 0:
                return
            if out.seq >= 0:
                client.sent += 1
            if client.latest is not None:
                client.current, client.latest = client.latest, None
            else:
                client.current, client.tick = client.tick, None
        self._idle.notify_all()

    def _wanted(self, job: EncodeJob) -> bool:
        """Whether a client still waits for this frame (else it was superseded everywhere
        before it was encoded, and the encoder skips it)."""
        with self._lock:
            return any(out is not None and out.job is job for c in self._clients.values()
                       for out in (c.current, c.latest))

    def _encoded(self, job: EncodeJob) -> None:
        """The encoder finished `job`: send it to the clients whose next frame it is."""
        with self._lock:
            for client in list(self._clients.values()):
                if client.current is not None and client.current.job is job and not client.dead:
                    self._send_some(client)
            self._idle.notify_all()
        self._wake()  # the I/O thread updates what it waits for

    def _drop(self, client: _Client) -> None:
        """Forget a client (with the lock held, from the I/O thread or close())."""
        if self._clients.pop(client.sock.fileno(), None) is not None:
            self.disconnects += 1
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._selector.unregister(client.sock)  # type: ignore[union-attr]
        with contextlib.suppress(OSError):
            client.sock.close()
        self._idle.notify_all()
