"""What the companion sends on its own: the 1 Hz HEARTBEAT of an onboard computer (with the
TIMESYNC requests), SET_ATTITUDE_TARGET, STATUSTEXT and NAMED_VALUE_FLOAT/INT."""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

from companion.link.autopilot_texts import AutopilotTexts
from companion.link.port import AutopilotIdentity
from companion.link.protocol import (
    MAV_AUTOPILOT_INVALID,
    MAV_STATE_ACTIVE,
    MAV_TYPE_ONBOARD_CONTROLLER,
    LinkError,
)
from companion.link.statustext import chunk_text
from companion.link.timesync import TimeSync

log = logging.getLogger("companion.link")

Send = Callable[[Callable[[Any], None]], None]


def _name_bytes(kind: str, name: str) -> bytes:
    raw = name.encode("ascii", errors="replace")
    if not 0 < len(raw) <= 10:
        raise ValueError(f"{kind} name must be 1..10 characters, got {name!r}")
    return raw.ljust(10, b"\x00")


class OffboardOutput:
    def __init__(self, send: Send, target: Callable[[], tuple[int, int]],
                 identity: Callable[[], AutopilotIdentity | None], now: Callable[[], float],
                 timesync: TimeSync, texts: AutopilotTexts, *, heartbeat_period_s: float,
                 timesync_period_s: float) -> None:
        self._send = send
        self._target = target
        self._identity = identity
        self._now = now
        self._timesync = timesync
        self._texts = texts
        self.heartbeat_period_s = heartbeat_period_s
        self.timesync_period_s = timesync_period_s
        self.heartbeat_system_status = MAV_STATE_ACTIVE
        self._statustext_id = 0

    async def heartbeat_loop(self) -> None:
        """HEARTBEAT each period (and TIMESYNC each timesync period) until the link closes."""
        next_sync = 0.0
        while True:
            try:
                self._send(lambda mav: mav.heartbeat_send(
                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                    self.heartbeat_system_status))
                now = self._now()
                if self._identity() is not None and now >= next_sync:
                    self._timesync.request(now)
                    next_sync = now + self.timesync_period_s
                self._texts.expire(now)
            except LinkError:
                return
            except Exception:
                log.exception("heartbeat send failed")
            await asyncio.sleep(self.heartbeat_period_s)

    def send_attitude_target(
        self,
        time_boot_ms: int,
        quat_wxyz: Sequence[float],
        thrust: float,
        body_rates: Sequence[float] | None = None,
        type_mask: int | None = None,
    ) -> None:
        """SET_ATTITUDE_TARGET to the autopilot. Never sends NaN: raises ValueError instead.

        quat_wxyz: body->NED attitude (normalised here; it must not be near zero).
        thrust: normalised collective thrust, clamped to [0, 1].
        body_rates: (p, q, r) rad/s FRD feed-forward; None = rates ignored.
        type_mask: default 7 (attitude + thrust) without rates, 0 with rates.
        """
        q = [float(v) for v in quat_wxyz]
        rates = [0.0, 0.0, 0.0] if body_rates is None else [float(v) for v in body_rates]
        values = [*q, *rates, float(thrust)]
        if len(q) != 4 or len(rates) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"refusing a non-finite or malformed attitude setpoint: q={q} "
                             f"rates={rates} thrust={thrust}")
        norm = math.sqrt(sum(v * v for v in q))
        if norm < 0.5:
            raise ValueError(f"attitude quaternion {q} is not a rotation (norm {norm:.3f})")
        q = [v / norm for v in q]
        if type_mask is None:
            type_mask = 7 if body_rates is None else 0
        thrust_c = min(1.0, max(0.0, float(thrust)))
        ts, tc = self._target()
        self._send(lambda mav: mav.set_attitude_target_send(
            int(time_boot_ms) & 0xFFFFFFFF, ts, tc, int(type_mask), q,
            rates[0], rates[1], rates[2], thrust_c))

    def send_statustext(self, severity: int, text: str) -> int:
        """STATUSTEXT from the companion, chunked per MAVLink 2 rules. Returns chunks sent."""
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = chunk_text(text, self._statustext_id)
        for data, sid, seq in chunks:
            self._send(lambda mav, d=data, i=sid, s=seq: mav.statustext_send(
                int(severity), d.ljust(50, b"\x00"), i, s))
        return len(chunks)

    def send_named_value_float(self, time_boot_ms: int, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name up to 10 ASCII characters) for ground-station plots."""
        raw = _name_bytes("NAMED_VALUE_FLOAT", name)
        if not math.isfinite(float(value)):
            raise ValueError(f"NAMED_VALUE_FLOAT {name} is not finite: {value}")
        self._send(lambda mav: mav.named_value_float_send(
            int(time_boot_ms) & 0xFFFFFFFF, raw, float(value)))

    def send_named_value_int(self, time_boot_ms: int, name: str, value: int) -> None:
        """NAMED_VALUE_INT (name up to 10 ASCII characters), e.g. a state or a counter."""
        raw = _name_bytes("NAMED_VALUE_INT", name)
        self._send(lambda mav: mav.named_value_int_send(
            int(time_boot_ms) & 0xFFFFFFFF, raw, int(value)))
