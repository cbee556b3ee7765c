"""A companion killed outright (SIGKILL: no handler, no close) loses at most the last second
of its logs: the flight log and the .tlog are flushed about once a second
(`[service] log_flush_s`), and what reached the kernel survives the process.

Real processes: a child writes through the companion's own FlightLog and TelemetryLog and
reports each record's stamp on a pipe right after writing it, so the parent knows the newest
record written, whatever the host's scheduling; it kills the child and compares with what is
on disk."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.service.flight_log import read_flight_log

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
FLUSH_S = 1.0
WRITE_PERIOD_S = 0.02
FRAME = bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0]) + bytes(9) + b"\x00\x00"  # a HEARTBEAT's size

CHILD = f"""
import sys, time
from companion.service.flight_log import FlightLog, TelemetryLog
log = FlightLog(sys.argv[1], flush_s={FLUSH_S})
log.header(config={{}}, seed=0)
tlog = TelemetryLog(sys.argv[2])
frame = {FRAME!r}
out = sys.stdout
while True:
    t = time.time()
    log.write("step", {{"wall": t}})
    tlog.write_frame(frame)
    out.write(f"{{t!r}}\\n")
    out.flush()
    time.sleep({WRITE_PERIOD_S})
"""


def _tlog_stamps(path: Path) -> list[float]:
    data = path.read_bytes()
    size = 8 + len(FRAME)
    return [struct.unpack(">Q", data[i:i + 8])[0] / 1e6
            for i in range(0, len(data) - size + 1, size)]


@pytest.mark.parametrize("run_s", [1.3, 2.7])  # killed just after and well after a flush
def test_a_killed_companion_loses_at_most_the_last_second_of_its_logs(tmp_path, run_s):
    flight, tlog = tmp_path / "flight.jsonl", tmp_path / "flight.tlog"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(flight), str(tlog)],
                             stdout=subprocess.PIPE, text=True, cwd=REPO,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    written: list[float] = []
    try:
        # the run is timed from the child's first record: its imports take a while on a
        # loaded host, and a kill before its first flush would test nothing
        start = None
        while start is None or time.monotonic() - start < run_s:
            line = child.stdout.readline()
            if not line:
                break
            written.append(float(line))
            if start is None:
                start = time.monotonic()
        child.send_signal(signal.SIGKILL)
        rest, _ = child.communicate(timeout=10)
        written += [float(x) for x in rest.split()]  # reported before the kill landed
    finally:
        if child.poll() is None:
            child.kill()
    assert written, "the child wrote nothing"
    newest = written[-1]
    on_disk = [r["wall"] for r in read_flight_log(flight) if r.get("kind") == "step"]
    assert on_disk and on_disk == written[:len(on_disk)]  # in order, nothing corrupted
    # lost: what was written after the last flush; a flush follows a write at most FLUSH_S
    # after the previous one, so the gap is FLUSH_S plus one write period
    assert newest - on_disk[-1] <= FLUSH_S + WRITE_PERIOD_S + 0.05, (newest, on_disk[-1])
    tlog_times = _tlog_stamps(tlog)
    assert tlog_times and newest - tlog_times[-1] <= FLUSH_S + WRITE_PERIOD_S + 0.05
