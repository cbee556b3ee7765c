"""The loopback ports of one closed-loop flight: PX4 SITL's layout when free, else fresh ones."""

from __future__ import annotations

import socket
from dataclasses import dataclass


@dataclass(frozen=True)
class Ports:
    api_bind: int = 14580  # the stand-in's API link binds this ...
    companion: int = 14540  # ... and sends here (`ibvs run` binds it)
    gcs_bind: int = 18570  # the stand-in's GCS link binds this ...
    gcs: int = 14550  # ... and sends here (the orchestrator listens)
    frames: int = 5610  # raw frames, TCP
    mjpeg: int = 8090  # the stand-in's camera live view (realtime only)
    debug_view: int = 8091  # the companion's debug view (realtime only)

    def describe(self) -> str:
        return (f"MAVLink API {self.api_bind}->{self.companion}, GCS {self.gcs_bind}->{self.gcs}, "
                f"frames tcp {self.frames}, views :{self.mjpeg} :{self.debug_view}")


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _free_port(kind: int, taken: set[int]) -> int:
    while True:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in taken:
            taken.add(port)
            return port


def choose_ports(prefer_defaults: bool = True) -> tuple[Ports, bool]:
    """The default ports when all are free, else fresh free ones; (ports, defaults used)."""
    default = Ports()
    udp = (default.api_bind, default.companion, default.gcs_bind, default.gcs)
    tcp = (default.frames, default.mjpeg, default.debug_view)
    if prefer_defaults and all(_port_free(p, socket.SOCK_DGRAM) for p in udp) and all(
            _port_free(p, socket.SOCK_STREAM) for p in tcp):
        return default, True
    taken: set[int] = set()
    u = [_free_port(socket.SOCK_DGRAM, taken) for _ in udp]
    t = [_free_port(socket.SOCK_STREAM, taken) for _ in tcp]
    return Ports(*u, *t), False
