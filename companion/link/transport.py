"""The link's connection: a pymavlink connection under asyncio, reopened when it drops.

pymavlink's sockets are non-blocking and every connection has a file descriptor (UDP/TCP
socket, serial tty): it is registered with `loop.add_reader`, and when it becomes readable
the parser is drained (bounded per call) and the messages handed on. No reader thread, so no
locks. A connection without a descriptor is polled every 2 ms. A UDP link may instead be read
only when asked (`read_when_asked`): its owner drains it when it needs the inputs (the
service, before each step and frame), so the event loop does not wake for every datagram
(each wake-up costs more CPU than reading a datagram); a fallback reads it when nobody asked
for a while. UDP datagrams are read whole
(`companion.link.datagrams`). A TCP/serial link that closed (peer gone, read error, USB
unplugged) is reopened in the background with exponential backoff; meanwhile sends are
dropped and counted, and `closed_reason` says why.

Frames are packed by the transport's own pymavlink packer, writing into a `WriteBuffer`
(`companion.link.batching`); the connection's parser only reads. UDP goes through
`companion.link.udp` (exclusive bind, one peer); with a key both the packer and the parser
sign and check (`companion.link.signing`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import time
from collections.abc import Callable
from typing import Any

from companion.link.batching import WriteBuffer
from companion.link.datagrams import WantsDecoded, read_datagram
from companion.link.protocol import LinkError, mavlink, mavutil
from companion.link.results import LinkCounters
from companion.link.signing import LinkSigning, SigningSettings
from companion.link.udp import Address, PinnedUdp
from companion.link.urls import ParsedUrl

log = logging.getLogger("companion.link")

REOPEN_BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 5.0)  # waits between reopen attempts (last repeats)
READS_PER_WAKE = 500  # bounded: never starve the loop under a flood


class Transport:
    """One URL's pymavlink connection: open, read, write, reopen."""

    def __init__(self, url: str, parsed: ParsedUrl, *, source_system: int,
                 source_component: int, counters: LinkCounters, reopen: bool,
                 wants_decoded: WantsDecoded,
                 deliver: Callable[[list[Any], Address | None], None],
                 on_reopened: Callable[[Any], None],
                 signing: SigningSettings | None = None) -> None:
        """`deliver(msgs, source)`: each read's messages (and on UDP the datagram's source
        address); `on_reopened(conn)`: a lost link is back."""
        self.url = url
        self.parsed = parsed
        self.source_component = source_component
        self.counters = counters
        self.reopen = reopen
        self._wants_decoded = wants_decoded
        self._deliver = deliver
        self._on_reopened = on_reopened
        self.conn: Any = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.closed_reason: str | None = None
        self.closing = False
        self._reader_fd: int | None = None
        self._poll_task: asyncio.Task | None = None
        self._reopen_task: asyncio.Task | None = None
        self._asked_wait_s: float | None = None  # read when asked, at least this often
        self._fallback: asyncio.TimerHandle | None = None  # the read when nobody asks
        self.buffer = WriteBuffer(self._write)
        # Sends are packed here (sequence numbers, our ids) and written to the buffer.
        self.packer = mavlink.MAVLink(self.buffer, srcSystem=source_system,
                                      srcComponent=source_component)
        self.signing = LinkSigning(signing or SigningSettings())
        self.signing.sign_with(self.packer)
        self._udp: PinnedUdp | None = None
        self.peer: Address | None = None  # the UDP peer: given (udpout) or pinned later
        if parsed.kind == "udpout" and parsed.host is not None and parsed.port is not None:
            self.peer = (socket.gethostbyname(parsed.host), parsed.port)

    # ------------------------------------------------------------------- opening
    async def open(self) -> None:
        """Open the connection and start reading; raises LinkError with the reason."""
        self.loop = asyncio.get_running_loop()
        p = self.parsed
        if p.is_serial:
            try:
                import serial  # noqa: F401
            except ImportError:
                raise LinkError(
                    f"serial link {p.device}: the 'pyserial' package is not installed "
                    "(pip install pyserial)") from None
            if not os.path.exists(p.device):
                raise LinkError(f"serial port {p.device} does not exist (is the flight "
                                "controller plugged in / the UART enabled?)")
        self.closing = False
        self.conn = await self._connect()
        self._attach_reader()

    def pin_peer(self, peer: Address) -> None:
        """Send to `peer` only, from now on (UDP)."""
        self.peer = peer
        if self._udp is not None:
            self._udp.pin(peer)

    def attach(self, conn: Any) -> None:
        """Send through an already open pymavlink-like connection (it needs `write`), without
        reading from it: benches and tests that feed messages themselves."""
        self.conn = conn

    async def _connect(self, tcp_retries: int = 1) -> Any:
        """A new pymavlink connection for our URL (blocking work in a thread); LinkError.
        `tcp_retries`: pymavlink's own retries (1 s apart) of a refused TCP connection."""
        p = self.parsed
        if p.is_serial and not os.path.exists(p.device):
            raise LinkError(f"serial port {p.device} does not exist (is the flight "
                            "controller plugged in / the UART enabled?)")
        src_system = self.packer.srcSystem

        def connect():
            if p.kind in ("udpin", "udpout") and p.host is not None and p.port is not None:
                return PinnedUdp(p.host, p.port, listen=p.kind == "udpin", peer=self.peer,
                                 source_system=src_system,
                                 source_component=self.source_component)
            kwargs: dict[str, Any] = dict(
                source_system=src_system, source_component=self.source_component,
                autoreconnect=False, robust_parsing=True)
            if p.is_serial:
                kwargs["baud"] = p.baud
            if p.kind == "tcp":
                kwargs["retries"] = tcp_retries
            return mavutil.mavlink_connection(p.device, **kwargs)

        assert self.loop is not None
        try:
            conn = await self.loop.run_in_executor(None, connect)
        except LinkError:
            raise
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from None
        except Exception as exc:  # pymavlink/pyserial raise their own types
            raise LinkError(f"cannot open {self.url}: {type(exc).__name__}: {exc}") from None
        self._udp = conn if isinstance(conn, PinnedUdp) else None
        self.signing.check_with(conn.mav)
        return conn

    def _attach_reader(self) -> None:
        assert self.loop is not None
        if self._asked_wait_s is not None:
            self.read_pending()
            return
        fd = getattr(self.conn, "fd", None)  # pymavlink's connections differ: None = no fd
        if isinstance(fd, int) and fd >= 0:
            self._reader_fd = fd
            self.loop.add_reader(fd, self._on_readable)
        else:
            self._poll_task = asyncio.create_task(self._poll_loop(), name="mavlink-poll")

    def read_when_asked(self, max_wait_s: float) -> None:
        """From now on read a UDP link only in `read_pending`, or when nobody asked for
        `max_wait_s` (other links keep reading as their data arrives)."""
        if self.parsed.kind not in ("udpin", "udpout") or self._asked_wait_s is not None:
            return
        self._asked_wait_s = max_wait_s
        if self.conn is not None and self.loop is not None and self.closed_reason is None:
            self._detach_reader()
            self.read_pending()

    def read_pending(self) -> None:
        """Read what has arrived, now (a link read when asked; others read by themselves)."""
        if self._asked_wait_s is None or self.loop is None or self.closing:
            return
        # The fallback read: re-armed at each read, so it fires only when nobody asks (a
        # timer cancelled before its time never wakes the loop).
        if self._fallback is not None:
            self._fallback.cancel()
        self._fallback = self.loop.call_later(self._asked_wait_s, self.read_pending)
        if self.closed_reason is None:  # a lost link is not read (as its reader is removed)
            self._on_readable()

    async def _reopen_loop(self) -> None:
        """Reopen a lost link with backoff until it works or the link is closed by us."""
        attempt = 0
        while not self.closing:
            await asyncio.sleep(REOPEN_BACKOFF_S[min(attempt, len(REOPEN_BACKOFF_S) - 1)])
            attempt += 1
            self.counters.reopen_attempts += 1
            try:
                conn = await self._connect(tcp_retries=0)  # the backoff paces the attempts
            except LinkError as exc:
                if attempt in (1, 10) or attempt % 60 == 0:
                    log.warning("link %s: reopen attempt %d failed: %s", self.url, attempt, exc)
                continue
            if self.closing:
                with contextlib.suppress(Exception):
                    conn.close()
                return
            old, self.conn = self.conn, conn
            with contextlib.suppress(Exception):
                old.close()
            self._attach_reader()
            self.closed_reason = None
            self.counters.reopens += 1
            self._on_reopened(conn)
            log.warning("link %s reopened after %d attempt(s)", self.url, attempt)
            return

    def tasks(self) -> list[asyncio.Task]:
        return [t for t in (self._reopen_task, self._poll_task) if t is not None]

    def close(self) -> None:
        """Stop reading and close the port (its tasks are cancelled by the caller)."""
        self.closing = True
        self._reopen_task = self._poll_task = None
        if self._fallback is not None:
            self._fallback.cancel()
            self._fallback = None
        self._detach_reader()
        self.signing.save(0.0, force=True)
        if self.conn is not None:
            with contextlib.suppress(Exception):
                self.conn.close()
            self.conn = None

    def _detach_reader(self) -> None:
        if self._reader_fd is not None and self.loop is not None:
            with contextlib.suppress(Exception):
                self.loop.remove_reader(self._reader_fd)
            self._reader_fd = None

    # ------------------------------------------------------------------- reading
    async def _poll_loop(self) -> None:
        while True:
            self._on_readable()
            await asyncio.sleep(0.002)

    def _on_readable(self) -> None:
        conn = self.conn
        if conn is None:
            return
        if self.parsed.kind == "tcp" and self._peer_closed(conn):
            self.lost("the TCP peer closed the connection")
            return
        udp = self.parsed.kind in ("udpin", "udpout")
        for _ in range(READS_PER_WAKE):
            try:
                msgs = (read_datagram(conn, self._wants_decoded, self.counters) if udp
                        else [conn.recv_msg()])
            except (OSError, ValueError) as exc:
                self.lost(f"read error: {exc}")
                return
            except Exception as exc:  # a malformed frame must not kill the link
                self.counters.garbage += 1
                log.debug("pymavlink raised on receive: %r", exc)
                continue
            if not msgs or msgs[0] is None:
                break
            self._deliver(msgs, None if self._udp is None else self._udp.last_source)
        else:
            if self.loop is not None:
                self.loop.call_soon(self._on_readable)  # more may be buffered

    @staticmethod
    def _peer_closed(conn: Any) -> bool:
        """A readable TCP socket with nothing to peek at is a closed peer (checked before
        pymavlink's recv, which would print and retry on every EOF)."""
        sock = getattr(conn, "port", None)  # mavtcp's socket
        if sock is None:
            return True
        try:
            return sock.recv(1, socket.MSG_PEEK) == b""
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True

    def lost(self, reason: str) -> None:
        """The port failed: say why, stop reading, and reopen it (TCP and serial)."""
        if self.closed_reason is None:
            log.error("link %s lost: %s", self.url, reason)
        self.closed_reason = reason
        self._detach_reader()
        if (self.reopen and not self.closing and self.loop is not None
                and self.parsed.kind not in ("udpin", "udpout")
                and (self._reopen_task is None or self._reopen_task.done())):
            # UDP has no connection to lose; TCP and serial are reopened.
            with contextlib.suppress(Exception):
                self.conn.close()  # a closed socket stays quiet (closed_reason drops sends)
            self._reopen_task = self.loop.create_task(self._reopen_loop(), name="mavlink-reopen")

    # ------------------------------------------------------------------- writing
    def send(self, fn: Callable[[Any], None]) -> None:
        """`fn(packer)` packs and writes a message (e.g. `lambda mav: mav.heartbeat_send(...)`);
        dropped and counted while the port is lost."""
        if self.conn is None:
            raise LinkError("the link is not open")
        if self.closed_reason is not None:
            self.counters.send_dropped += 1  # the port is gone; `closed_reason` says why
            return
        fn(self.packer)
        self.counters.sent += 1
        if self.signing.enabled:
            self.signing.save(time.monotonic())  # at most every STATE_SAVE_PERIOD_S

    def _write(self, data: bytes) -> None:
        if self.conn is not None:
            self.conn.write(data)

    @contextlib.contextmanager
    def batched(self):
        """Messages sent inside go out in one write (one UDP datagram while they fit)."""
        if self.conn is None or self.buffer.batching:
            yield  # no connection, or already batching
            return
        self.buffer.begin()
        try:
            yield
        finally:
            try:
                self.buffer.end()
            except OSError as exc:  # as an unbatched send would: the link is gone
                self.lost(f"write error: {exc}")
