"""Log files that fail without stopping anything: a full disk is reported once and logging
stops; files are size-capped and rotated; the flight log and .tlog never raise."""

from __future__ import annotations

import errno
import io
from pathlib import Path

import pytest

from companion.service.flight_log import FlightLog, TelemetryLog, read_flight_log
from companion.service.log_files import LogFile


class FullDisk(io.StringIO):
    """A file whose writes fail with ENOSPC after `room` characters."""

    def __init__(self, room: int) -> None:
        super().__init__()
        self.room = room

    def write(self, s: str) -> int:
        if self.tell() + len(s) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(s)


def test_a_full_disk_is_reported_once_and_logging_stops(tmp_path):
    reports: list[str] = []
    disk = FullDisk(room=200)
    file = LogFile(tmp_path / "f.jsonl", on_failure=reports.append, opener=lambda p, m: disk)
    flight_log = FlightLog(tmp_path / "f.jsonl", file=file)
    for i in range(100):
        flight_log.write("step", {"t": i * 0.02, "state": "engaged"})  # never raises
    assert len(reports) == 1
    assert "No space left on device" in reports[0] and "logging stopped" in reports[0]
    assert flight_log.failure == reports[0]
    assert 0 < flight_log.records < 100 and flight_log.dropped == 100 - flight_log.records
    flight_log.flush()
    flight_log.close()  # nothing raised: flying goes on


def test_a_real_full_device_fails_the_same_way(tmp_path):
    """/dev/full: every write fails with ENOSPC once the buffer is flushed."""
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    reports: list[str] = []
    file = LogFile(tmp_path / "f.tlog", binary=True, on_failure=reports.append,
                   opener=lambda p, m: open("/dev/full", m, buffering=0))  # noqa: SIM115
    tlog = TelemetryLog(tmp_path / "f.tlog", file=file)
    for _ in range(10):
        tlog.write_frame(b"\xfd" + bytes(20))
    tlog.close()
    assert len(reports) == 1 and "No space left on device" in reports[0]
    assert tlog.failure is not None and tlog.messages == 0


def test_a_log_that_cannot_be_opened_is_reported_not_raised(tmp_path):
    reports: list[str] = []
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    flight_log = FlightLog(blocker / "f.jsonl", file=LogFile(blocker / "f.jsonl",
                                                             on_failure=reports.append))
    flight_log.header(config={}, seed=0)
    flight_log.write("step", {"t": 0.0})
    assert len(reports) == 1 and flight_log.failure is not None and flight_log.records == 1


def test_a_record_json_cannot_hold_is_dropped_alone(tmp_path):
    flight_log = FlightLog(tmp_path / "f.jsonl")
    flight_log.write("event", {"t": 0.0, "what": object()})
    flight_log.write("event", {"t": 1.0, "text": "fine"})
    flight_log.close()
    assert flight_log.dropped == 1 and flight_log.failure is None
    assert [r["t"] for r in read_flight_log(tmp_path / "f.jsonl")] == [1.0]


def test_the_flight_log_is_rotated_at_its_cap_and_every_part_has_the_header(tmp_path):
    path = tmp_path / "f.jsonl"
    flight_log = FlightLog(path, file=LogFile(path, max_bytes=20_000, backups=2))
    flight_log.header(config={"k": 1}, seed=7)
    for i in range(2000):
        flight_log.write("step", {"t": i * 0.02, "state": "engaged", "pad": "x" * 40})
    flight_log.close()
    parts = [path, path.with_name("f.jsonl.1"), path.with_name("f.jsonl.2")]
    assert all(p.exists() for p in parts) and not path.with_name("f.jsonl.3").exists()
    for part in parts:
        assert part.stat().st_size <= 20_000
        records = list(read_flight_log(part))
        assert records[0]["kind"] == "header" and records[0]["seed"] == 7
    # the parts are in order: .2 oldest, then .1, then the current file
    last_t = [list(read_flight_log(p))[-1]["t"] for p in reversed(parts)]
    assert last_t == sorted(last_t) and last_t[-1] == pytest.approx(1999 * 0.02)
    assert flight_log.file.rotations > 2  # older parts beyond the two backups were removed


def test_the_tlog_is_rotated_at_record_boundaries(tmp_path):
    path = tmp_path / "f.tlog"
    tlog = TelemetryLog(path, file=LogFile(path, binary=True, max_bytes=1000, backups=1))
    frame = b"\xfd" + bytes(29)  # 30 bytes + the 8-byte stamp
    for _ in range(100):
        tlog.write_frame(frame)
    tlog.close()
    for part in (path, path.with_name("f.tlog.1")):
        size = part.stat().st_size
        assert 0 < size <= 1000 and size % 38 == 0
