"""Connection strings as users know them, checked before pymavlink sees them (pure).

Accepted forms (pymavlink's, plus MAVSDK's `scheme://` spelling, which users also type):

    udpin:127.0.0.1:14540   listen on a UDP port (PX4 SITL API link; what the companion uses)
    udpout:127.0.0.1:14580  send to a UDP port first (the autopilot learns our address)
    udp:...                 pymavlink's alias of udpin
    tcp:127.0.0.1:5760      connect to a TCP server (ArduPilot SITL SERIAL0)
    tcpin:0.0.0.0:5760      accept one TCP client
    /dev/ttyAMA0            a serial port; the baud rate comes from --baud (or `,921600`)
    serial:/dev/ttyAMA0:921600, serial:///dev/ttyACM0:57600 (MAVSDK style)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_BAUD = 921600
_NET_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")


class ConnectionUrlError(ValueError):
    """A connection string that pymavlink could not use; the message shows valid examples."""


@dataclass(frozen=True)
class ParsedUrl:
    kind: str  # "udpin", "udpout", "tcp", "tcpin", "serial"
    device: str  # what mavutil.mavlink_connection takes
    host: str | None
    port: int | None
    baud: int

    @property
    def is_serial(self) -> bool:
        return self.kind == "serial"

    @property
    def binds_local_port(self) -> bool:
        return self.kind in ("udpin", "tcpin")


_EXAMPLES = ("udpin:0.0.0.0:14540, udpout:127.0.0.1:14580, tcp:127.0.0.1:5760, "
             "/dev/ttyAMA0 (with --baud)")


def parse_connection_url(url: str, baud: int | None = None) -> ParsedUrl:
    """Validate and normalise `url`; `baud` applies to serial ports only."""
    text = (url or "").strip()
    if not text:
        raise ConnectionUrlError(f"empty connection string; examples: {_EXAMPLES}")
    m = re.fullmatch(r"([a-z]+)://(.*)", text)
    if m:  # MAVSDK spelling: udpin://0.0.0.0:14540, serial:///dev/ttyACM0:57600
        text = f"{m.group(1)}:{m.group(2)}"
    scheme, _, rest = text.partition(":")
    if scheme == "serial":
        device, _, rate = rest.rpartition(":") if re.search(r":\d+$", rest) else (rest, "", "")
        return _serial(device, int(rate) if rate else baud)
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, rate = text.partition(",")
        return _serial(device, int(rate) if rate.isdigit() else baud)
    if scheme not in _NET_SCHEMES:
        raise ConnectionUrlError(f"unknown connection string {url!r}; examples: {_EXAMPLES}")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not port_text.isdigit():
        raise ConnectionUrlError(
            f"{url!r}: {scheme} needs HOST:PORT with a numeric port, e.g. {scheme}:127.0.0.1:14540")
    port = int(port_text)
    if not 0 < port < 65536:
        raise ConnectionUrlError(f"{url!r}: port {port} is out of range 1..65535")
    if not host:
        host = "0.0.0.0" if scheme in ("udpin", "udp", "tcpin") else "127.0.0.1"
    kind = "udpin" if scheme == "udp" else scheme
    return ParsedUrl(kind, f"{scheme}:{host}:{port}", host, port, baud or DEFAULT_BAUD)


def _serial(device: str, baud: int | None) -> ParsedUrl:
    if not device:
        raise ConnectionUrlError(f"serial connection without a device; examples: {_EXAMPLES}")
    rate = baud or DEFAULT_BAUD
    if rate <= 0:
        raise ConnectionUrlError(f"baud rate must be positive, got {rate}")
    return ParsedUrl("serial", device, None, None, rate)
