"""Flight logs: one JSON-lines file per run, and a MAVLink telemetry log (.tlog).

The flight log's first line is a header: software version, the whole config, the seed, the
autopilot's identity and version. The autopilot is known only seconds after start (its
HEARTBEAT, then AUTOPILOT_VERSION answered or timed out), while records must be written from
the start (a crash loses at most a second): so the header line is written at once with room
reserved (trailing spaces, which JSON readers ignore) and rewritten in place, same length,
when the autopilot is identified (`FlightLog.set_autopilot`). Every further line is one record with a `kind`:
- "step": one setpoint period (state, command, estimates, timing),
- "frame": one camera frame (features, W, delta, L measurable),
- "event": a state transition, a failsafe, a mode request, a refusal,
- "autopilot": the autopilot's identity/version once known.
Lines are buffered and flushed about every second, so a crash loses at most that much; a
partial last line is skipped by the reader. Both logs are size-capped and rotated, and a write
error stops them, reported once, never raising into the caller (`log_files.LogFile`); a
rotated flight log's every part starts with the header.

The .tlog is the format MAVProxy and pymavlink's `mavutil.mavlink_connection(path)` read:
each message as an 8-byte big-endian microsecond UNIX time stamp followed by the raw
MAVLink frame, received and sent messages alike.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from companion.service.log_files import LogFile

LOG_FORMAT_VERSION = 1
HEADER_RESERVE_BYTES = 4096  # room in the header line for the autopilot's identity/version
_TLOG_STAMP = struct.Struct(">Q")  # a .tlog record's big-endian microsecond UNIX time


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("ibvs-companion")
    except Exception:  # not installed as a distribution
        return "unknown"


_PASS_THROUGH = (int, str, bool, type(None))  # exact types JSON takes as they are


def _plain(value: Any) -> Any:
    """JSON-friendly: arrays to lists, non-finite floats to None."""
    kind = type(value)
    # Fast paths for what records are made of (exact types: numpy scalars, which subclass
    # float/int, take the general path below). Same output, a few times cheaper per record.
    if kind is float:
        return value if math.isfinite(value) else None
    if kind in _PASS_THROUGH:
        return value
    if kind is list or kind is tuple:
        return [_plain(v) for v in value]
    if kind is dict:
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    return value


def run_stamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime())


class FlightLog:
    """Append-only JSON-lines flight log with periodic flushing; writing never raises."""

    def __init__(self, path: str | Path, flush_s: float = 1.0, *, file: LogFile | None = None
                 ) -> None:
        """`file`: where the lines go (a capped, rotated `LogFile`); by default an uncapped one
        at `path`."""
        self.file = file if file is not None else LogFile(path)
        self.file.on_rotate = self._start_part
        self.path = self.file.path
        self.flush_s = flush_s
        self._last_flush = time.monotonic()
        self.records = 0
        self.dropped = 0  # records that could not be written
        self._header: dict | None = None
        self._header_len = 0  # characters of the header line, padding included (ASCII)

    @property
    def failure(self) -> str | None:
        return self.file.failure

    def header(self, *, config: dict, seed: int, autopilot: dict | None = None,
               extra: dict | None = None) -> None:
        """The first line; `autopilot` None until `set_autopilot` rewrites it in place."""
        if self.records:
            raise RuntimeError("the flight log header must be its first record")
        self._header = _plain({
            "kind": "header",
            "format": LOG_FORMAT_VERSION,
            "software": "ibvs-companion",
            "software_version": software_version(),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "seed": seed,
            "config": config,
            "autopilot": autopilot,
            **(extra or {}),
        })
        line = json.dumps(self._header, separators=(",", ":"))  # ASCII: chars == bytes
        self._header_len = len(line) + HEADER_RESERVE_BYTES
        self.file.write(line.ljust(self._header_len) + "\n", self._header_len + 1)
        self.records += 1
        self.flush()

    def _start_part(self, file: LogFile) -> None:
        """A rotated log's new part starts with the header, as the first part did."""
        if self._header is not None:
            line = json.dumps(self._header, separators=(",", ":")).ljust(self._header_len)
            file.write(line + "\n", len(line) + 1)

    def set_autopilot(self, autopilot: dict) -> bool:
        """Put the autopilot's identity and version into the header (rewritten in place).
        False when there is no header or the reserved room is too small (then the caller's
        separate "autopilot" record is the only place it is logged)."""
        if not self.file.ok or self._header is None:
            return False
        header = {**self._header, "autopilot": _plain(autopilot)}
        line = json.dumps(header, separators=(",", ":"))
        if len(line) > self._header_len:
            return False
        self._header = header
        ok = self.file.rewrite_start(line.ljust(self._header_len))
        self.flush()
        return ok

    def write(self, kind: str, record: dict) -> None:
        """One record; never raises (the setpoint and frame paths call it)."""
        if not self.file.ok:
            self.dropped += 1
            return
        try:
            line = json.dumps({"kind": kind, **_plain(record)}, separators=(",", ":"))
        except (TypeError, ValueError):  # a value JSON cannot hold: this record only
            self.dropped += 1
            return
        if not self.file.write(line + "\n", len(line) + 1):
            self.dropped += 1
            return
        self.records += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        self.file.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.file.close()


def read_flight_log(path: str | Path) -> Iterator[dict]:
    """Records of a flight log in order; a truncated last line (a crash) is skipped."""
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue


class TelemetryLog:
    """A MAVLink .tlog: time-stamped raw frames, both directions; writing never raises."""

    def __init__(self, path: str | Path, *, file: LogFile | None = None) -> None:
        self.file = file if file is not None else LogFile(path, binary=True)
        self.path = self.file.path
        self._last_flush = time.monotonic()
        self.messages = 0

    @property
    def failure(self) -> str | None:
        return self.file.failure

    def write_message(self, msg: Any) -> None:
        try:
            buf = msg.get_msgbuf()
        except Exception:
            return
        self.write_frame(buf)

    def write_frame(self, buf: bytes | bytearray) -> None:
        """One raw MAVLink frame (as received or sent), stamped now."""
        if not buf or not self.file.ok:
            return
        usec = int(time.time() * 1.0e6) & ~3
        # bytes or bytearray as they are: no copy
        if not self.file.write(_TLOG_STAMP.pack(usec) + buf, _TLOG_STAMP.size + len(buf)):
            return
        self.messages += 1
        now = time.monotonic()
        if now - self._last_flush >= 1.0:
            self.file.flush()
            self._last_flush = now

    def close(self) -> None:
        self.file.close()
