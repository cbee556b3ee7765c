"""A recording of `sim/identification/driver.py` to the identified values (pure but for
`analyse_file`, which reads the JSON lines).

What comes out (times on the recorder's clock, so the delays include the loopback link):
- attitude: each roll/pitch step's fit (`fitting.fit_step` on the true angle) and the delay
  from the first SET_ATTITUDE_TARGET of the step to the vehicle's motion;
- thrust: the hover thrust of the altitude-held hover, the curve of specific thrust (HIGHRES_IMU's
  body z, level) against the commanded thrust up to the limit, and the response time to a
  thrust step;
- streams: rate and arrival jitter of each stream the companion uses;
- modes: seconds from each mode request to the first HEARTBEAT reporting it;
- hold: the vertical speed in the hold mode with the sticks centred and at minimum throttle;
- origin: where LOCAL_POSITION_NED's origin is against the spawn point.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from sim.identification.fitting import (
    STANDARD_GRAVITY,
    FitError,
    fit_step,
    fit_thrust_curve,
    report_latency,
    stream_timing,
)
from sim.identification.truth import truth_from_message

STREAMS = ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED", "HEARTBEAT")


class RecordingError(ValueError):
    """A recording without what an identification needs; the message says what."""


class Recording:
    """The recording's records sorted into arrays."""

    def __init__(self, records: list[dict]) -> None:
        self.events = [r for r in records if "event" in r]
        self.sent = [r for r in records if r.get("sent") == "SET_ATTITUDE_TARGET"]
        self.arrivals: dict[str, list[float]] = defaultdict(list)
        self.messages: dict[str, list[dict]] = defaultdict(list)
        truth = []
        for r in records:
            msg = r.get("msg")
            if msg is None:
                continue
            kind = msg["mavpackettype"]
            self.arrivals[kind].append(r["t"])
            if kind in ("HEARTBEAT", "LOCAL_POSITION_NED", "HIGHRES_IMU"):
                self.messages[kind].append({**msg, "t": r["t"]})
            sample = truth_from_message(msg)
            if sample is not None:
                w, x, y, z = sample.quat_wxyz
                # body z in NED (third column of R): where the thrust axis leans
                zx, zy, zz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
                truth.append((r["t"], sample.roll, sample.pitch, sample.alt_m,
                              sample.climb_m_s, sample.north_m_s, sample.east_m_s, zx, zy, zz))
        if len(truth) < 10:
            raise RecordingError("no true state (SIM_STATE / HIL_STATE_QUATERNION) recorded")
        # t, roll, pitch, alt, climb, v north, v east, body z in NED (3)
        self.truth = np.array(truth)
        if not self.sent:
            raise RecordingError("no SET_ATTITUDE_TARGET was sent")
        self.sp = np.array([(r["t"], r["roll"], r["pitch"], r["thrust"]) for r in self.sent])

    def segments(self) -> list[tuple[str, float, float]]:
        """(name, start, end) of each flown segment."""
        segs = [e for e in self.events if e["event"] == "segment"]
        return [(e["name"], e["t"], e["t"] + e["duration_s"]) for e in segs]

    def window(self, array: np.ndarray, t0: float, t1: float) -> np.ndarray:
        return array[(array[:, 0] >= t0) & (array[:, 0] < t1)]


def _body_z_force(rec: Recording) -> np.ndarray:
    """(t, specific force along body -z, m/s^2) from HIGHRES_IMU: what the thrust does, as
    the companion's hover estimate feels it (rotor drag included)."""
    imu = rec.messages["HIGHRES_IMU"]
    if not imu:
        raise RecordingError("no HIGHRES_IMU recorded")
    return np.array([(m["t"], -m["zacc"]) for m in imu])


def attitude_steps(rec: Recording) -> dict[str, dict]:
    out = {}
    for name, t0, t1 in rec.segments():
        axis = "roll" if name.startswith("roll_") else "pitch" if name.startswith("pitch_") else ""
        if not axis:
            continue
        col = 1 if axis == "roll" else 2
        first = rec.window(rec.sp, t0, t1)
        if first.size == 0:
            continue
        t_cmd = float(first[0, 0])
        w = rec.window(rec.truth, t_cmd - 0.3, t1)
        try:
            fit = fit_step(w[:, 0], w[:, col], t_cmd)
        except FitError:
            continue
        out[name] = {**fit.as_dict(), "commanded_deg": math.degrees(float(first[0, col]))}
    return out


def hover_and_thrust(rec: Recording) -> dict:
    force = _body_z_force(rec)
    points: list[tuple[float, float, float]] = []  # thrust, specific force, climb speed
    hover = None
    for name, t0, t1 in rec.segments():
        if name == "hover_probe":
            w = rec.window(rec.sp, t0, t1)
            hover = float(np.mean(w[:, 3]))
            points.append((hover, float(np.mean(rec.window(force, t0, t1)[:, 1])),
                           float(np.mean(rec.window(rec.truth, t0, t1)[:, 4]))))
        elif name.startswith(("thrust_", "brake_")):
            # The last 40 % of the pulse: past the motors' and the loop's response.
            tail0 = t0 + 0.6 * (t1 - t0)
            a = rec.window(force, tail0, t1)
            w = rec.window(rec.sp, t0, t1)
            climb = rec.window(rec.truth, tail0, t1)
            if a.size == 0 or w.size == 0 or climb.size == 0:
                continue
            points.append((float(w[0, 3]), float(np.mean(a[:, 1])),
                           float(np.mean(climb[:, 4]))))
    result: dict = {"hover_thrust_held": hover, "points": [list(p) for p in points]}
    try:
        thrust, accel, climb = (np.array(c) for c in zip(*points, strict=True))
        result["curve"] = fit_thrust_curve(thrust, accel, climb).as_dict()
    except FitError as exc:
        result["curve_error"] = str(exc)
    result["response"] = thrust_response(rec, force)
    return result


def thrust_response(rec: Recording, imu: np.ndarray) -> dict[str, dict]:
    """Fit the specific force along body z (HIGHRES_IMU zacc) at each thrust pulse."""
    out = {}
    for name, t0, t1 in rec.segments():
        if not name.startswith("thrust_"):
            continue
        first = rec.window(rec.sp, t0, t1)
        if first.size == 0:
            continue
        t_cmd = float(first[0, 0])
        w = rec.window(imu, t_cmd - 0.3, t1)
        try:
            out[name] = fit_step(w[:, 0], w[:, 1], t_cmd).as_dict()
        except FitError:
            continue
    return out


def horizontal_drag(rec: Recording) -> dict:
    """The horizontal drag k (1/s) of a_h = g tilt - k v over the attitude steps, where the
    height is held, so the thrust's horizontal part is g times the thrust axis's lean."""
    rows = []
    for name, t0, t1 in rec.segments():
        if name.startswith(("roll_", "pitch_")):
            rows.append(rec.window(rec.truth, t0, t1))
    if not rows:
        return {}
    k_num = k_den = 0.0
    for w in rows:
        if len(w) < 10:
            continue
        t = w[:, 0]
        for v_col, z_col in ((5, 7), (6, 8)):
            accel = np.gradient(w[:, v_col], t)
            thrust_part = -STANDARD_GRAVITY * w[:, z_col] / w[:, 9]
            # least squares of accel - thrust_part = -k v
            k_num += float(np.sum((thrust_part - accel) * w[:, v_col]))
            k_den += float(np.sum(w[:, v_col] ** 2))
    return {"horizontal_drag_per_s": k_num / k_den} if k_den > 0 else {}


def streams(rec: Recording) -> dict[str, dict]:
    out = {}
    for name in STREAMS:
        arrivals = np.array(rec.arrivals.get(name, []))
        if arrivals.size < 3:
            continue
        # Once requested: the last 60 % of the recording, in flight.
        t0 = arrivals[0] + 0.4 * (arrivals[-1] - arrivals[0])
        try:
            out[name] = stream_timing(arrivals[arrivals >= t0]).as_dict()
        except FitError:
            continue
    return out


def mode_reports(rec: Recording) -> list[dict]:
    hb = rec.messages["HEARTBEAT"]
    times = np.array([m["t"] for m in hb])
    values = np.array([m["custom_mode"] for m in hb])
    out = []
    for e in rec.events:
        if e["event"] == "mode_request":
            out.append({"mode": e["mode"], "latency_s": report_latency(
                e["t"], times, values, e["custom_mode"])})
    return out


def hold_behaviour(rec: Recording) -> dict:
    """Climb rate in the hold mode: centred sticks (first 5 s), then at minimum throttle."""
    req = [e for e in rec.events if e["event"] == "mode_request" and e["mode"] in (
        "hold", "loiter")]
    rc = [e for e in rec.events if e["event"] == "rc"]
    if not req:
        return {}
    t0 = req[0]["t"]
    centred = rec.window(rec.truth, t0 + 1.0, t0 + 5.0)
    out = {"centred_climb_m_s": float(np.mean(centred[:, 4])),
           "centred_height_change_m": float(centred[-1, 3] - centred[0, 3])}
    low = [e for e in rc if e["channels"][2] <= 1100 and e["t"] > t0]
    if low:
        w = rec.window(rec.truth, low[0]["t"], low[0]["t"] + 1.5)
        out["throttle_min_climb_m_s"] = float(np.min(w[:, 4]))
    return out


def local_origin(rec: Recording) -> dict:
    """LOCAL_POSITION_NED against the true height above the spawn (origin at the spawn: 0)."""
    ground = next((e for e in rec.events if e["event"] == "ground"), None)
    air = next((e for e in rec.events if e["event"] == "airborne"), None)
    if ground is None or air is None or air.get("local") is None:
        return {}
    local = air["local"]
    height = air["alt_m"] - ground["alt_m"]
    return {"local_xy_m_at_takeoff_point": [local["x"], local["y"]],
            "origin_height_above_spawn_m": float(-local["z"] - height)}


def analyse(records: list[dict]) -> dict:
    rec = Recording(records)
    link = next((e for e in rec.events if e["event"] == "link"), {})
    return {"attitude_steps": attitude_steps(rec), "thrust": hover_and_thrust(rec),
            "streams": streams(rec), "mode_reports": mode_reports(rec),
            "hold": hold_behaviour(rec), "local_origin": local_origin(rec),
            "drag": horizontal_drag(rec),
            "system": link.get("system")}


def analyse_file(path: Path) -> dict:
    records = []
    with path.open() as f:
        for n, line in enumerate(f, 1):
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if line.endswith("\n"):
                    raise RecordingError(f"line {n} is not JSON") from None
    return analyse(records)
