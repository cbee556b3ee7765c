"""Timing figures of the MAVLink link (printed, never pass/fail): what one received message
and one sent setpoint cost on the event loop, and a command round trip over loopback.

`bench_link()` runs a pymavlink peer on a loopback UDP port (in a thread) that floods
ATTITUDE, answers one command, and measures on the link side.
"""

from __future__ import annotations

import asyncio
import os
import socket
import statistics
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from companion.link.mavlink_link import MavlinkLink  # noqa: E402


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peer(port: int, stop: threading.Event, rate_hz: float) -> None:
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=1)
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    n = 0
    while not stop.is_set():
        now = time.monotonic()
        if now >= t_next:
            if n % int(rate_hz) == 0:
                conn.mav.heartbeat_send(2, 12, 29, 50593792, 3)
            conn.mav.attitude_send(n, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
            n += 1
            t_next += period
        while (msg := conn.recv_msg()) is not None:
            if msg.get_type() == "COMMAND_LONG":
                conn.mav.command_ack_send(msg.command, 0, 0, 0, msg.get_srcSystem(),
                                          msg.get_srcComponent())
        time.sleep(0.0002)
    conn.close()


async def _measure(rate_hz: float, seconds: float) -> dict[str, float]:
    port = _free_port()
    stop = threading.Event()
    thread = threading.Thread(target=_peer, args=(port, stop, rate_hz), daemon=True)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    await link.open()
    thread.start()
    try:
        await link.wait_autopilot(5.0)
        cpu0, n0 = time.thread_time(), link.counters.received
        await asyncio.sleep(seconds)
        cpu1, n1 = time.thread_time(), link.counters.received
        received = n1 - n0
        sends = []
        for _ in range(2000):
            t = time.perf_counter()
            link.send_attitude_target(link.time_boot_ms(), [1.0, 0.0, 0.0, 0.0], 0.5)
            sends.append(time.perf_counter() - t)
        rtts = []
        for _ in range(20):
            res = await link.command_long(511, [30.0, 10000.0])
            rtts.append(res.elapsed_s)
        return {
            "rate_hz": rate_hz,
            "received_per_s": received / seconds,
            # CPU of the event-loop thread (the link only) per received message
            "cpu_us_per_msg": 1e6 * (cpu1 - cpu0) / max(1, received),
            "send_setpoint_us_median": 1e6 * statistics.median(sends),
            "send_setpoint_us_p99": 1e6 * sorted(sends)[int(0.99 * len(sends))],
            "command_rtt_ms_median": 1e3 * statistics.median(rtts),
        }
    finally:
        stop.set()
        thread.join(2)
        await link.close()


def bench_link(rates_hz: tuple[float, ...] = (100.0, 1000.0), seconds: float = 2.0
               ) -> list[dict[str, float]]:
    """Print and return the link's timing figures at each flood rate."""
    results = []
    for rate in rates_hz:
        r = asyncio.run(_measure(rate, seconds))
        results.append(r)
        print(f"link @ {rate:>6.0f} Hz ATTITUDE: {r['received_per_s']:7.0f} msg/s received, "
              f"{r['cpu_us_per_msg']:.0f} us loop CPU/msg, "
              f"setpoint send {r['send_setpoint_us_median']:.0f} us median / "
              f"{r['send_setpoint_us_p99']:.0f} us p99, "
              f"command round trip {r['command_rtt_ms_median']:.2f} ms median")
    return results


if __name__ == "__main__":
    bench_link()
