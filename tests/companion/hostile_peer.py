"""A stranger on the companion computer: sends MAVLink to the companion's UDP port from its own
sockets, posing as the autopilot (system 1, component 1) or as another autopilot. Run as a
process by tests/companion/test_link_trust.py and tests/e2e/test_wire_attacks.py; every loop
is bounded in count and time.

    python hostile_peer.py PORT MODE [--seconds S] [--count N] [--key-hex HEX] [--wait-go]

Modes: attq (ATTITUDE_QUATERNION tilted --tilt-deg, 40 degrees by default), hold (HEARTBEAT:
PX4 HOLD, armed), old-attitude (ATTITUDE stamped 5 ms after boot), nan (ATTITUDE_QUATERNION
of NaN), rogue-heartbeat (an autopilot's HEARTBEAT, ids from --sysid), flood (--count
datagrams, each from a new source port; --watch of those sockets stay open to see whether
anything answers), bind (try to bind --host:PORT with SO_REUSEADDR and SO_REUSEPORT).
With --wait-go it starts (its imports done) and attacks once a line arrives on stdin, so a
test can time the attack itself; end of input ends it without attacking.
Prints one JSON line: what it sent, what it received back, and from which source ports
(`received_from`: another program on the host may send to a port the flood happens to hold).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import socket
import sys
import time
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

PX4_HOLD = (4 << 16) | (3 << 24)  # main mode AUTO, sub mode LOITER
FD_RESERVE = 64  # file descriptors left for the interpreter itself


def tilted_q(tilt_deg: float) -> tuple[float, float, float, float]:
    """A roll of `tilt_deg` as a quaternion [w, x, y, z]."""
    half = math.radians(tilt_deg) / 2
    return (math.cos(half), math.sin(half), 0.0, 0.0)


def packer(sysid: int, compid: int, key: bytes | None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    return mav


def message(mode: str, sysid: int, tilt_deg: float = 40.0) -> mavlink.MAVLink_message:
    if mode == "attq":
        return mavlink.MAVLink_attitude_quaternion_message(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, *tilted_q(tilt_deg), 0.0, 0.0, 0.0)
    if mode == "hold":
        return mavlink.MAVLink_heartbeat_message(2, 12, 129 | 28, PX4_HOLD, 4, 3)
    if mode == "old-attitude":
        return mavlink.MAVLink_attitude_message(5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
    if mode == "nan":
        return mavlink.MAVLink_attitude_quaternion_message(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, *[math.nan] * 4, math.nan, 0.0, 0.0)
    if mode in ("rogue-heartbeat", "flood"):
        return mavlink.MAVLink_heartbeat_message(2, 12, 129, 0, 3, 3)
    raise SystemExit(f"unknown mode {mode}")


def drain(sock: socket.socket, sources: Counter[int]) -> int:
    """Read what is waiting; count it by source port."""
    n = 0
    while True:
        try:
            _, (_, port) = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return n
        sources[port] += 1
        n += 1


def try_bind(host: str, port: int) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        s.bind((host, port))
    except OSError as exc:
        return {"bound": False, "error": exc.strerror}
    finally:
        s.close()
    return {"bound": True}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("port", type=int)
    ap.add_argument("mode")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--count", type=int, default=5000)
    ap.add_argument("--rate-hz", type=float, default=200.0)
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--key-hex", default="")
    ap.add_argument("--tilt-deg", type=float, default=40.0)
    ap.add_argument("--watch", type=int, default=50,
                    help="flood: how many of its sockets stay open (bounded by the fd limit)")
    ap.add_argument("--wait-go", action="store_true")
    ap.add_argument("--host", default="127.0.0.1", help="bind: the address to bind")
    args = ap.parse_args()
    if args.wait_go and not sys.stdin.readline():
        print(json.dumps({"sent": 0, "received": 0, "cancelled": True}))
        return 0
    if args.mode == "bind":
        print(json.dumps(try_bind(args.host, args.port)))
        return 0
    key = bytes.fromhex(args.key_hex) if args.key_hex else None
    dest = ("127.0.0.1", args.port)
    mav = packer(args.sysid, 1, key)
    sent = received = 0
    sources: Counter[int] = Counter()
    deadline = time.monotonic() + max(args.seconds, 0.1)
    if args.mode == "flood":
        count = min(args.count, 20000)
        soft_fds = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        watch = max(1, min(args.watch, count, soft_fds - FD_RESERVE))
        every = max(1, count // watch)
        kept: list[socket.socket] = []  # spread over the flood, to see if anything answers
        for i in range(count):
            if time.monotonic() > deadline:
                break
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            s.sendto(message(args.mode, args.sysid).pack(mav), dest)
            sent += 1
            if i % 20 == 19:
                time.sleep(0.002)  # a steady flood, not a burst the kernel drops
            if i % every == 0 and len(kept) < watch:
                kept.append(s)
            else:
                s.close()
        time.sleep(0.5)
        received = sum(drain(s, sources) for s in kept)
        for s in kept:
            s.close()
        print(json.dumps({"sent": sent, "received": received, "watched": len(kept),
                          "received_from": sources}))
        return 0
    else:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        period = 1.0 / args.rate_hz
        while time.monotonic() < deadline and sent < args.count:
            s.sendto(message(args.mode, args.sysid, args.tilt_deg).pack(mav), dest)
            sent += 1
            received += drain(s, sources)
            time.sleep(period)
        time.sleep(0.3)
        received += drain(s, sources)
        s.close()
    print(json.dumps({"sent": sent, "received": received, "received_from": sources}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
