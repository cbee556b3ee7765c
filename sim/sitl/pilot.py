"""What a SITL flight's companion log says of the autopilot and of the pilot's mode switch
(pure apart from reading the log): summary.json's `autopilot_reports` and `pilot_switch`.

The switch is timed on the autopilot's clock when the autopilot accepted it (its COMMAND_ACK
on the demo's link) and when its HEARTBEAT first showed the new mode there; the companion's
disengagement is the first transition out of "engaged" in its own log, on the same clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sim.demo.analysis import read_companion_log
from sim.demo.plan import OFFBOARD_MODES


def reported_version(out_dir: Path) -> dict:
    """{"autopilot_reports": ...}: the version the autopilot gave the companion
    (AUTOPILOT_VERSION, in the log's `autopilot` record); empty when it is not there."""
    logs = sorted((out_dir / "companion").glob("flight-*.jsonl"))
    if not logs:
        return {}
    record = next((r for r in read_companion_log(logs[-1]).records
                   if r.get("kind") == "autopilot"), None)
    if record is None:
        return {}
    return {"autopilot_reports": {k: record.get(k) for k in (
        "flight_sw_version_text", "flight_custom_version", "capabilities")}}


def disengage_summary(out_dir: Path, switches: Sequence, mode_log: Sequence[tuple[float, str]]
                      ) -> dict:
    """{"pilot_switch": {...}} for the first switch (empty when the pilot never switched)."""
    if not switches:
        return {}
    sw = switches[0]
    entry: dict = {"mode": sw.mode, "sent_s": round(sw.sent_t, 3),
                   "accepted_s": None if sw.accepted_t is None else round(sw.accepted_t, 3),
                   "result": sw.result}
    # the autopilot's name of the mode may differ from the pilot's ("hold" is LOITER)
    seen = next((t for t, m in mode_log if t >= sw.sent_t and m not in OFFBOARD_MODES), None)
    entry["heartbeat_s"] = None if seen is None else round(seen, 3)
    logs = sorted((out_dir / "companion").glob("flight-*.jsonl"))
    if logs:
        log = read_companion_log(logs[-1])
        # the first disengagement after the switch was sent (an earlier failsafe is not it)
        dis = next((float(r["t"]) for r in log.transitions()
                    if r.get("from") == "engaged" and float(r["t"]) >= sw.sent_t), None)
        before = [r for r in log.transitions() if float(r["t"]) < sw.sent_t]
        entry["engaged_at_switch"] = bool(before) and before[-1]["to"] == "engaged"
        entry["companion_disengaged_s"] = None if dis is None else round(dis, 3)
        entry["engagements"] = log.engagements
        if dis is not None and sw.accepted_t is not None:
            entry["latency_from_accept_ms"] = round((dis - sw.accepted_t) * 1000.0, 1)
        if dis is not None and seen is not None:
            entry["latency_from_heartbeat_ms"] = round((dis - seen) * 1000.0, 1)
    return {"pilot_switch": entry}
