"""The stand-in's MAVLink links: UDP sockets laid out like PX4 SITL, an optional TCP listener.

Per docs/CONVENTIONS.md §5 and docs/WIRE.md §1.1:

- each UDP link binds its own port and *sends first* to a fixed remote port, and also to
  every peer heard on its bound port within `peer_timeout_s` (10 s, wall clock);
- one pymavlink parser per remote address (frames from two peers never interleave);
- everything undecodable (random bytes, truncated or corrupted frames) is counted in
  `counters` and ignored;
- MAVLink-level faults: seeded packet loss in both directions and a delay of outgoing
  packets in *simulated* time (so lockstep runs stay repeatable). Each frame's fate is a
  keyed hash of (seed, link, direction, simulated time, the frame without its sequence
  number, CRC and signature), not the next draw of a generator: a frame a peer sends at a
  wall-clock moment (its HEARTBEAT, a command retry) decides only its own fate, never shifts
  the others';
- batched output: between `begin_batch()` and `end_batch()` the frames a link sends are
  collected and `send_batch()` writes them as few datagrams of up to `MAX_BATCH_BYTES` each,
  as PX4 fills a datagram per loop iteration (every MAVLink parser reads several frames per
  datagram). The faults act per frame before batching: a lost frame is lost, a delayed one
  goes out in a later batch.

Messages are pymavlink's generated classes, one sequence counter per link. Unsigned frames are
framed by sim.mavlink_io.framing (`frame_unsigned`), signed ones by pymavlink.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import heapq
import select
import socket
import time
from collections import Counter
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.mavlink_io.framing import (
    Parser,
    Signing,
    frame_identity,
    frame_unsigned,
    join_frames,
    signing_timestamp_now,
)

MAX_PEERS = 32
MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class LinkFaults:
    """MAVLink faults of one link: loss probability per packet, extra delay (ms)."""

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_ms > 0 or self.jitter_ms > 0


class Link:
    """Common part of the UDP and TCP links: packing, faults, counters."""

    def __init__(self, link_id: int, name: str, profile: str, sysid: int, compid: int,
                 faults: LinkFaults | None = None, seed: int = 0):
        self.link_id = link_id
        self.name = name
        self.profile = profile
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._sysid, self._compid = sysid, compid
        self.faults = faults or LinkFaults()
        # The faults' verdicts: a keyed hash per frame (see the module's docstring)
        self._fault_key = hashlib.blake2b(f"{int(seed)}/{int(link_id)}".encode(),
                                          digest_size=32).digest()
        self._delayed: list[tuple[float, int, bytes]] = []
        self._delay_seq = 0
        self.counters: Counter[str] = Counter()
        self.signing: Signing | None = None
        self._suppress: frozenset[str] = frozenset()
        self._v1 = False
        self._batch: list[bytes] | None = None  # frames waiting for send_batch(), if batching

    # ------------------------------------------------------------------ batching

    def begin_batch(self) -> None:
        """Collect outgoing frames until `send_batch()` / `end_batch()` (idempotent)."""
        if self._batch is None:
            self._batch = []

    def send_batch(self) -> None:
        """Write the collected frames as few datagrams as fit; keep batching."""
        batch = self._batch
        if batch:
            self._batch = []
            for chunk in join_frames(batch) if len(batch) > 1 else batch:
                self.counters["tx_datagrams"] += 1
                self._transmit(chunk)

    def end_batch(self) -> None:
        """Write what was collected and send every later frame at once again."""
        self.send_batch()
        self._batch = None

    @property
    def batching(self) -> bool:
        return self._batch is not None

    def _out(self, buf: bytes) -> None:
        """One frame past the faults: into the batch, or straight to the socket."""
        batch = self._batch
        if batch is not None:
            batch.append(buf)
        else:
            self.counters["tx_datagrams"] += 1
            self._transmit(buf)

    def set_signing(self, signing: Signing | None) -> None:
        """Sign every outgoing frame with `signing.key` (link_id = this link's id) and check
        incoming ones; None or a None key turns signing off."""
        self.signing = signing if signing is not None and signing.key is not None else None
        sg = self.mav.signing
        if self.signing is None:
            sg.secret_key, sg.sign_outgoing = None, False
        else:
            sg.secret_key = self.signing.key
            sg.link_id = self.link_id & 0xFF
            sg.timestamp = max(sg.timestamp, signing_timestamp_now())
            sg.sign_outgoing = True
        for parser in self._all_parsers():
            parser.apply_signing(self.signing)

    def _all_parsers(self) -> list:
        return []

    def configure_output(self, suppress: list[str] | None = None,
                         mavlink1_only: bool = False) -> None:
        """Faults: message names never sent; MAVLink 1 framing only (ids > 255 unsendable)."""
        self._suppress = frozenset(n.upper() for n in (suppress or ()))
        self._v1 = bool(mavlink1_only)

    @property
    def mavlink1(self) -> bool:
        """True while this link frames its output as MAVLink 1."""
        return self._v1

    def set_mavlink1(self, v1: bool) -> None:
        self._v1 = bool(v1)

    def pack(self, msg) -> bytes:
        """One frame of `msg` with this link's ids, sequence, framing and signing."""
        mav = self.mav
        buf = None if self.signing is not None else frame_unsigned(
            msg, mav.seq, self._sysid, self._compid, self._v1)
        if buf is None:
            buf = msg.pack(mav, force_mavlink1=self._v1)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def send(self, msg, now_s: float, exempt: bool = False) -> None:
        """Pack with this link's sequence and send (subject to the faults unless exempt)."""
        if self._refused(msg):
            return
        buf = self.pack(msg)
        if exempt or not self._faults_active:
            self.counters["tx_messages"] += 1
            self._out(buf)
            return
        self.send_raw(buf, now_s)

    @property
    def faults(self) -> LinkFaults:
        return self._faults

    @faults.setter
    def faults(self, faults: LinkFaults) -> None:
        self._faults = faults
        self._faults_active = faults.active  # read per message: a plain attribute

    def _uniforms(self, direction: int, now_s: float, buf: bytes) -> tuple[float, float]:
        """Two uniform numbers in [0, 1) for one frame: its loss and its jitter draw."""
        t_us = int(round(now_s * 1e6))
        digest = hashlib.blake2b(t_us.to_bytes(8, "little", signed=True) + bytes((direction,))
                                 + frame_identity(buf), digest_size=16,
                                 key=self._fault_key).digest()
        return (int.from_bytes(digest[:8], "little") / 2.0 ** 64,
                int.from_bytes(digest[8:], "little") / 2.0 ** 64)

    def send_raw(self, buf: bytes, now_s: float) -> None:
        self.counters["tx_messages"] += 1
        if self._faults_active:
            u_loss, u_jitter = self._uniforms(1, now_s, buf)
            if self.faults.loss > 0 and u_loss < self.faults.loss:
                self.counters["tx_dropped_fault"] += 1
                return
            delay = self.faults.delay_ms
            if self.faults.jitter_ms > 0:
                delay += self.faults.jitter_ms * u_jitter
            if delay > 0:
                self._delay_seq += 1
                heapq.heappush(self._delayed, (now_s + delay / 1000.0, self._delay_seq, buf))
                return
        self._out(buf)

    def _refused(self, msg) -> bool:
        """Suppressed by the fault, or not in MAVLink 1 while the link speaks it (counted)."""
        if self._suppress and msg.get_type() in self._suppress:
            self.counters["tx_suppressed_fault"] += 1
            return True
        if self._v1 and msg.get_msgId() > 255:
            self.counters["tx_not_in_mavlink1"] += 1
            return True
        return False

    def send_at(self, msg, release_s: float) -> None:
        """Pack `msg` now (its sequence number in order) and send it at simulated time
        `release_s` (the stream timing's hold), past the MAVLink faults."""
        if self._refused(msg):
            return
        self.counters["tx_messages"] += 1
        self._delay_seq += 1
        heapq.heappush(self._delayed, (release_s, self._delay_seq, self.pack(msg)))

    @property
    def has_delayed(self) -> bool:
        """Whether the delay fault holds packets (`flush` has something to release)."""
        return bool(self._delayed)

    def flush(self, now_s: float) -> None:
        """Send delayed packets whose release time has come (into the batch, if batching)."""
        while self._delayed and self._delayed[0][0] <= now_s:
            _, _, buf = heapq.heappop(self._delayed)
            self._out(buf)

    def incoming_lost(self, msg, now_s: float) -> bool:
        """The loss fault's verdict on one received message, processed at simulated time
        `now_s` (seeded; the caller decides which messages it applies to, so the lockstep
        protocol itself is never lost)."""
        if self.faults.loss <= 0:
            return False
        try:
            buf = bytes(msg.get_msgbuf())
        except (AttributeError, TypeError):
            buf = b""
        if self._uniforms(2, now_s, buf)[0] < self.faults.loss:
            self.counters["rx_dropped_fault"] += 1
            return True
        return False

    def _transmit(self, buf: bytes) -> None:
        """Write one datagram (UDP) or chunk of the stream (TCP) to every peer."""
        raise NotImplementedError

    def poll(self) -> list:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class UdpLink(Link):
    """A UDP link: bind `bind`, send to `remote` and to every recent peer."""

    def __init__(self, link_id: int, name: str, profile: str, bind: tuple[str, int],
                 remote: tuple[str, int] | None, sysid: int = 1, compid: int = 1,
                 peer_timeout_s: float = 10.0, faults: LinkFaults | None = None, seed: int = 0):
        super().__init__(link_id, name, profile, sysid, compid, faults, seed)
        self.bind = bind
        self.remote = remote
        self.peer_timeout_s = peer_timeout_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"cannot bind UDP {bind[0]}:{bind[1]} for the {name} "
                                     f"link: {exc.strerror} (another stand-in running?)"
                          ) from None
        self.sock.setblocking(False)
        self.bound_port = self.sock.getsockname()[1]
        self.peers: dict[tuple[str, int], float] = {}
        self._parsers: dict[tuple[str, int], Parser] = {}
        self._dests: list[tuple[str, int]] | None = None
        self._dest_checked = 0.0

    def fileno(self) -> int:
        return self.sock.fileno()

    def _all_parsers(self) -> list:
        return list(self._parsers.values())

    def readable(self) -> bool:
        """Whether a datagram is waiting (a cheap check before `poll()`)."""
        return bool(select.select((self.sock,), (), (), 0)[0])

    def destinations(self) -> list[tuple[str, int]]:
        now = time.monotonic()
        if now - self._dest_checked < 0.05 and self._dests is not None:
            return self._dests  # recomputed at most 20 times a second (wall)
        self._dest_checked = now
        stale = [a for a, t in self.peers.items() if now - t > self.peer_timeout_s]
        for addr in stale:
            self.peers.pop(addr, None)
            self._parsers.pop(addr, None)
        dests = list(self.peers)
        if self.remote is not None and self.remote not in self.peers:
            dests.append(self.remote)
        self._dests = dests
        return dests

    def _transmit(self, buf: bytes) -> None:
        for dest in self.destinations():
            try:
                self.sock.sendto(buf, dest)
            except OSError as exc:
                # nobody listening (ICMP refused), buffer full: a datagram is lost, as on UDP
                self.counters[f"tx_error_{errno.errorcode.get(exc.errno, exc.errno)}"] += 1

    def poll(self) -> list:
        """Every message received since the last poll, as (msg, (host, port))."""
        out = []
        for _ in range(10_000):  # bounded: a flood cannot starve the physics forever
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ECONNREFUSED from an earlier send, etc.
                self.counters[f"rx_error_{errno.errorcode.get(exc.errno, exc.errno)}"] += 1
                continue
            self.counters["rx_datagrams"] += 1
            if addr not in self.peers:
                self._dests = None  # a new peer gets traffic at once
            if addr not in self.peers and len(self.peers) >= MAX_PEERS:
                oldest = min(self.peers, key=self.peers.get)
                self.peers.pop(oldest)
                self._parsers.pop(oldest, None)
            self.peers[addr] = time.monotonic()
            parser = self._parsers.get(addr)
            if parser is None:
                parser = self._parsers[addr] = Parser(self.counters, self.signing)
            for msg in parser.feed(data):
                self.counters["rx_messages"] += 1
                out.append((msg, addr))
        return out

    def close(self) -> None:
        self.sock.close()


class TcpLink(Link):
    """A TCP listener (ArduPilot SITL's 5760): every accepted client shares one link."""

    def __init__(self, link_id: int, name: str, profile: str, bind: tuple[str, int],
                 sysid: int = 1, compid: int = 1, faults: LinkFaults | None = None,
                 seed: int = 0, max_clients: int = 8):
        super().__init__(link_id, name, profile, sysid, compid, faults, seed)
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind(bind)
        except OSError as exc:
            self.server.close()
            raise OSError(exc.errno, f"cannot listen on TCP {bind[0]}:{bind[1]}: "
                                     f"{exc.strerror}") from None
        self.server.listen(max_clients)
        self.server.setblocking(False)
        self.bound_port = self.server.getsockname()[1]
        self.max_clients = max_clients
        self.clients: dict[socket.socket, Parser] = {}

    def _all_parsers(self) -> list:
        return list(self.clients.values())

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters["accept_errors"] += 1
                return
            if len(self.clients) >= self.max_clients:
                conn.close()
                continue
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients[conn] = Parser(self.counters, self.signing)

    def _drop(self, conn: socket.socket) -> None:
        self.clients.pop(conn, None)
        with contextlib.suppress(OSError):
            conn.close()

    def _transmit(self, buf: bytes) -> None:
        for conn in list(self.clients):
            try:
                # a slow client loses data rather than blocking physics
                if conn.send(buf) < len(buf):
                    self.counters["tx_tcp_partial"] += 1  # its parser resyncs on the next frame
            except (BlockingIOError, InterruptedError):
                self.counters["tx_tcp_full"] += 1
            except OSError:
                self._drop(conn)

    def poll(self) -> list:
        self._accept()
        out = []
        for conn, parser in list(self.clients.items()):
            for _ in range(1000):
                try:
                    data = conn.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self._drop(conn)
                    break
                if not data:
                    self._drop(conn)
                    break
                for msg in parser.feed(data):
                    self.counters["rx_messages"] += 1
                    out.append((msg, ("tcp", conn.fileno())))
        return out

    def close(self) -> None:
        for conn in list(self.clients):
            self._drop(conn)
        self.server.close()


def is_for(msg, sysid: int, compid: int) -> tuple[bool, bool]:
    """(handle, forward) for a received message.

    Messages addressed to this autopilot (or broadcast) are handled; messages addressed to
    anyone else, and broadcasts, are forwarded to the other links (PX4 SITL forwarding).
    """
    ts = getattr(msg, "target_system", None)
    tc = getattr(msg, "target_component", None)
    if ts is None:
        return True, True  # no target: broadcast
    if ts == 0:
        return True, True
    if ts != sysid:
        return False, True
    if tc is None or tc == 0:
        return True, True
    if tc == compid:
        return True, False
    return False, True
