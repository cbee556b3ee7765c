"""The companion's UDP socket: bound exclusively, answering one peer only.

pymavlink's `udpin` binds with SO_REUSEADDR (a second process of any user may bind the same
port and take the datagrams) and writes to every address it ever heard from (a flood from
new source ports multiplies every send). Here the port is bound without SO_REUSEADDR or
SO_REUSEPORT, so a port already taken is an error naming it, and every write goes to one
address: the autopilot's, given (`udpout`, `[service] autopilot_address`) or pinned from its
first authenticated message (`companion.link.admission`). Until then nothing is sent.
"""

from __future__ import annotations

import contextlib
import errno
import socket
from typing import Any

from companion.link.protocol import LinkError, mavutil

Address = tuple[str, int]
UDP_MAX_DATAGRAM = 65535


class PinnedUdp(mavutil.mavudp):
    """A pymavlink UDP connection (same parser, same `mav`) with an exclusive bind and a
    single peer. `last_source`: the address of the datagram `recv` returned last."""

    def __init__(self, host: str, port: int, *, listen: bool, peer: Address | None,
                 source_system: int, source_component: int) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if listen:
            try:
                sock.bind((host, port))
            except OSError as exc:
                sock.close()
                if exc.errno == errno.EADDRINUSE:
                    raise LinkError(
                        f"UDP port {host}:{port} is already taken by another process (a "
                        "second companion, MAVSDK, MAVProxy, another user?). The companion "
                        "binds its port exclusively; stop the other process or choose "
                        "another port in [service] link_url") from None
                raise LinkError(f"cannot bind UDP {host}:{port}: {exc.strerror}") from None
        mavutil.set_close_on_exec(sock.fileno())
        sock.setblocking(False)
        # The attributes pymavlink's mavudp methods read (its __init__ would bind again).
        self.port = sock
        self.udp_server = listen
        self.broadcast = False
        self.last_address = None
        self.timeout = 0
        self.clients: set[Address] = set()
        self.clients_last_alive: dict[Address, float] = {}
        self.resolved_destination_addr = None
        self.destination_addr = peer
        self.peer: Address | None = peer
        self.last_source: Address | None = None
        self.unsent = 0  # writes before the peer was known
        mavutil.mavfile.__init__(self, sock.fileno(), f"{host}:{port}",
                                 source_system=source_system,
                                 source_component=source_component, input=listen)

    def pin(self, peer: Address) -> None:
        """From now on, write to `peer` only."""
        self.peer = peer

    def recv(self, n: Any = None) -> bytes:
        try:
            data, addr = self.port.recvfrom(UDP_MAX_DATAGRAM)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b""
            raise
        self.last_source = addr
        return data

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            self.unsent += 1
            return
        # nobody listening (ICMP refused), buffer full: lost, as UDP is
        with contextlib.suppress(OSError):
            self.port.sendto(buf, self.peer)
