"""Telemetry: per-link stream rate tables and the builders of every streamed message.

Rates follow PX4's `configure_streams_to_default()` (docs/WIRE.md §2.3): the API link uses the
`onboard` profile, the GCS link `normal`. ArduPilot (docs/WIRE.md §3.2) streams in groups; the
default profile "mavproxy" behaves as if MAVProxy had asked for every group at 4 Hz, "bare"
sends HEARTBEAT and STATUSTEXT only. SET_MESSAGE_INTERVAL works per message on both.

Scheduling is in integer microseconds of the autopilot clock, so it is exact and repeatable
in lockstep runs; a stream that falls behind skips instead of bursting.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# Message ids
HEARTBEAT = 0
SYS_STATUS = 1
SYSTEM_TIME = 2
GPS_RAW_INT = 24
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
SERVO_OUTPUT_RAW = 36
VFR_HUD = 74
ATTITUDE_TARGET = 83
HIGHRES_IMU = 105
BATTERY_STATUS = 147
AUTOPILOT_VERSION = 148
HOME_POSITION = 242
EXTENDED_SYS_STATE = 245
GPS_GLOBAL_ORIGIN = 49
RAW_IMU = 27
SCALED_PRESSURE = 29
# The simulator's true state, as the real SITLs send it on request: ArduPilot SITL's
# SIM_STATE (libraries/SITL/SITL.cpp), PX4 SIH's HIL_STATE_QUATERNION (its ground truth).
SIM_STATE = 108
HIL_STATE_QUATERNION = 115

# Messages whose content is a position (none of them with --no-position).
POSITION_MESSAGES = frozenset(
    {LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION, GPS_GLOBAL_ORIGIN}
)

PX4_RATES_HZ: dict[str, dict[int, float]] = {
    "onboard": {
        ATTITUDE: 100, ATTITUDE_QUATERNION: 50, HIGHRES_IMU: 50, LOCAL_POSITION_NED: 30,
        GLOBAL_POSITION_INT: 50, ATTITUDE_TARGET: 10, SYS_STATUS: 5, EXTENDED_SYS_STATE: 5,
        BATTERY_STATUS: 0.5, HOME_POSITION: 0.5, GPS_RAW_INT: 10, VFR_HUD: 10, SYSTEM_TIME: 1,
        SERVO_OUTPUT_RAW: 10, GPS_GLOBAL_ORIGIN: 1,
    },
    "normal": {
        ATTITUDE: 15, LOCAL_POSITION_NED: 1, GLOBAL_POSITION_INT: 5, ATTITUDE_TARGET: 2,
        SYS_STATUS: 1, EXTENDED_SYS_STATE: 1, BATTERY_STATUS: 0.5, HOME_POSITION: 0.5,
        GPS_RAW_INT: 1, VFR_HUD: 4,
    },
}

# ArduPilot stream groups (REQUEST_DATA_STREAM ids) and the messages the stand-in has of them.
AP_GROUPS: dict[int, tuple[int, ...]] = {
    1: (RAW_IMU, SCALED_PRESSURE),  # RAW_SENSORS
    2: (SYS_STATUS, GPS_RAW_INT),  # EXTENDED_STATUS
    3: (SERVO_OUTPUT_RAW,),  # RC_CHANNELS
    6: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),  # POSITION
    10: (ATTITUDE,),  # EXTRA1
    11: (VFR_HUD,),  # EXTRA2
    12: (SYSTEM_TIME, BATTERY_STATUS),  # EXTRA3
}
AP_MAVPROXY_GROUP_HZ = 4.0


def ap_rates(profile: str) -> dict[int, float]:
    if profile == "bare":
        return {}
    rates: dict[int, float] = {}
    for group in AP_GROUPS.values():
        for msgid in group:
            rates[msgid] = AP_MAVPROXY_GROUP_HZ
    return rates


MAX_RATE_HZ = 500.0


class StreamTable:
    """Per-link rate table: message id -> interval (us) and the next due time."""

    def __init__(self, defaults_hz: dict[int, float], supported: frozenset[int]):
        self.supported = supported
        # A rate of 0 (a config override) disables that stream by default.
        self._default_us = {m: _interval_us(hz) for m, hz in defaults_hz.items() if hz > 0}
        self.interval_us: dict[int, int] = dict(self._default_us)
        self._next_us: dict[int, int] = {m: 0 for m in self.interval_us}
        self._earliest_us = 0  # no stream is due before this (cheap per-step check)

    def set_interval(self, msgid: int, interval_us: float, now_us: int) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 stop, 0 default, >0 interval. False: unknown."""
        if msgid not in self.supported or not math.isfinite(interval_us):
            return False
        if interval_us < 0:
            self.interval_us.pop(msgid, None)
            return True
        self._earliest_us = min(self._earliest_us, now_us)
        if interval_us == 0:
            if msgid in self._default_us:
                self.interval_us[msgid] = self._default_us[msgid]
            else:
                self.interval_us.pop(msgid, None)
        else:
            self.interval_us[msgid] = max(int(interval_us), int(1e6 / MAX_RATE_HZ))
        self._next_us[msgid] = now_us
        return True

    def set_rate_hz(self, msgid: int, hz: float, now_us: int) -> None:
        if hz <= 0:
            self.interval_us.pop(msgid, None)
        else:
            self.interval_us[msgid] = _interval_us(min(hz, MAX_RATE_HZ))
            self._next_us[msgid] = now_us
            self._earliest_us = min(self._earliest_us, now_us)

    @property
    def earliest_us(self) -> int:
        """No stream of this table is due before this time (us): callers may skip `due()`."""
        return self._earliest_us

    def get_interval(self, msgid: int) -> int:
        """GET_MESSAGE_INTERVAL answer: interval us, -1 off, 0 not available."""
        if msgid not in self.supported:
            return 0
        return self.interval_us.get(msgid, -1)

    def due(self, now_us: int) -> list[int]:
        if now_us < self._earliest_us:
            return []
        out = []
        earliest = now_us + 10**9
        next_us = self._next_us
        for msgid, interval in self.interval_us.items():  # runs ~150 times a second a link
            nxt = next_us.get(msgid, now_us)
            if now_us >= nxt:
                out.append(msgid)
                nxt += interval
                if nxt <= now_us:  # fell behind: skip rather than burst
                    nxt = now_us + interval
                next_us[msgid] = nxt
            if nxt < earliest:
                earliest = nxt
        self._earliest_us = earliest
        return out


def _interval_us(hz: float) -> int:
    return int(round(1e6 / hz))


@dataclass
class BatteryModel:
    """A 4S LiPo that sags with thrust and drains over about 20 minutes of flight."""

    cells: int = 4
    capacity_mah: float = 5000.0
    consumed_mah: float = 0.0

    def update(self, dt_s: float, thrust_fraction: float) -> None:
        self.consumed_mah += self.current_a(thrust_fraction) * dt_s / 3.6

    @staticmethod
    def current_a(thrust_fraction: float) -> float:
        return 0.5 + 30.0 * max(0.0, thrust_fraction) ** 1.5

    def remaining_pct(self) -> int:
        return int(max(0.0, 100.0 * (1.0 - self.consumed_mah / self.capacity_mah)))

    def voltage_v(self, thrust_fraction: float) -> float:
        cell = 4.15 - 0.6 * (1.0 - self.remaining_pct() / 100.0) - 0.15 * thrust_fraction
        return self.cells * cell


Builder = Callable[[], "mavlink.MAVLink_message | None"]
