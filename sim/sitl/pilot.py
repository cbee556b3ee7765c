"""What a SITL flight's companion log says of the autopilot and of the pilot's mode switch
(pure apart from reading the log): summary.json's `autopilot_reports` and `pilot_switch`.

The switch is timed on the autopilot's clock when the autopilot accepted it (its COMMAND_ACK
on the demo's link) and when its HEARTBEAT first showed the new mode there; the companion's
disengagement is the first transition out of "engaged" in its own log, on the same clock.
The companion's log also has its own receipt of that HEARTBEAT ("heartbeat" records, on its
estimate of the autopilot's clock): the latency from it, and the control setpoints that left
after it, are what the companion answers for.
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
        entry.update(_companion_receipt(log.records, sw.sent_t, dis))
    return {"pilot_switch": entry}


def _companion_receipt(records: Sequence[dict], sent_t: float, dis: float | None) -> dict:
    """When the companion received the first HEARTBEAT out of its control mode after the
    switch was sent, how long it then took to disengage, and how many control setpoints it
    sent after that receipt (its steps stamped later with a control setpoint)."""
    # In the log's order after the last step before the switch: until the autopilot's clock
    # is known the service clock reads the local one, so a time alone could mislead.
    start = 1 + max((i for i, r in enumerate(records)
                     if r.get("kind") == "step" and float(r["t"]) < sent_t), default=-1)
    receipt = next((float(r["t"]) for r in records[start:] if r.get("kind") == "heartbeat"
                    and not r["in_control_mode"]), None)
    if receipt is None:
        return {"companion_heartbeat_s": None}
    late = [r for r in records if r.get("kind") == "step" and r.get("setpoint") == "control"
            and float(r["t"]) > receipt]
    out = {"companion_heartbeat_s": round(receipt, 4), "control_setpoints_after_receipt": len(late)}
    if dis is not None:
        out["latency_from_companion_receipt_ms"] = round((dis - receipt) * 1000.0, 1)
    return out
