"""A campaign's records on disk, streamed as its flights finish (docs/SWEEP.md "Records").

DIR/campaign.json names what the campaign flies (dialect, gains, knobs, ranges, envelope,
variants: everything that decides what flight K of a variant is, the seeds aside), and
DIR/records.jsonl holds one JSON line per finished flight, appended and fsynced as it
arrives. A campaign resumed into DIR must name the same campaign, and flies only the
(variant, seed) pairs without a record, so an interrupted campaign loses at most the flights
that were in the air. A line torn by a crash mid-write (no newline at its end) is dropped, and a flight recorded as
interrupted flies again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

SPEC_FILE = "campaign.json"
RECORDS_FILE = "records.jsonl"
FORMAT = 1
INTERRUPTED = "interrupted"  # run_flight's failure for a flight stopped by Ctrl-C


class CampaignMismatch(ValueError):
    """DIR holds another campaign (or no readable campaign): the message says what differs."""


def record_key(record: dict) -> tuple[str, int]:
    """(variant name, seed): what identifies a flight within a campaign."""
    return record.get("variant", ""), int(record["seed"])


def flown(records: list[dict]) -> set[tuple[str, int]]:
    """The flights a resumed campaign need not fly again: those with a result (a flight
    stopped by an interrupt has none)."""
    return {record_key(r) for r in records if r.get("failure") != INTERRUPTED}


def differences(old: dict, new: dict) -> list[str]:
    """The top-level keys whose values differ between two campaign specs, sorted."""
    return sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))


def open_campaign(out_dir: Path, spec: dict, resume: bool) -> list[dict]:
    """Prepare DIR for the campaign `spec`; the records already there (resume) or none.

    Without `resume`, a folder that already holds records is refused (they would be mixed
    with the new ones); with it, the folder's campaign must be `spec`."""
    spec = {"format": FORMAT, **spec}
    spec_path, records_path = out_dir / SPEC_FILE, out_dir / RECORDS_FILE
    if resume and spec_path.exists():
        changed = differences(read_spec(out_dir), json.loads(json.dumps(spec)))
        if changed:
            raise CampaignMismatch(
                f"{out_dir} holds another campaign ({', '.join(changed)} differ): resume it "
                f"with its own options, or use another --out")
        return read_records(records_path)
    if records_path.exists() and records_path.stat().st_size > 0:
        raise CampaignMismatch(f"{out_dir} already holds a campaign's records: --resume to "
                               "continue it, or use another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_synced(spec_path, json.dumps(spec, indent=1) + "\n")
    records_path.touch()
    return []


def read_spec(out_dir: Path) -> dict:
    """DIR's campaign description (CampaignMismatch when there is none to read)."""
    path = out_dir / SPEC_FILE
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CampaignMismatch(f"cannot read {path}: {exc}") from None
    if not isinstance(spec, dict):
        raise CampaignMismatch(f"{path} is not a campaign description")
    return spec


def read_records(path: Path) -> list[dict]:
    """Every complete record of a records file (the last per flight if one flew twice); a
    torn last line is cut off the file, so the next record starts on a line of its own."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(path, "r+b") as f:
            f.truncate(end)
            os.fsync(f.fileno())
    latest: dict[tuple[str, int], dict] = {}
    for number, line in enumerate(data[:end].splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            latest[record_key(record)] = record
        except (ValueError, KeyError, TypeError):
            raise CampaignMismatch(f"{path} line {number} is not a flight record") from None
    return list(latest.values())


class RecordWriter:
    """Appends records to DIR/records.jsonl, each flushed and fsynced before the next."""

    def __init__(self, out_dir: Path) -> None:
        self._file = open(out_dir / RECORDS_FILE, "a", encoding="utf-8")  # noqa: SIM115

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write_synced(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
