"""The service's events: logged, written to the flight log, and sent to the autopilot as
STATUSTEXT (the pilot sees them); a repeating problem is reported once per few seconds."""

from __future__ import annotations

import contextlib
import logging
import re
import time
from typing import Any

from companion.service import state_machine as sm
from companion.service.context import ServiceContext

log = logging.getLogger("companion.service")

MAV_SEVERITY_INFO = 6
EVENT_REPEAT_S = 5.0  # the same event text is sent at most this often


class EventReporter:
    def __init__(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._last: dict[str, float] = {}
        self.suppressed = 0

    def __call__(self, text: str, severity: int = MAV_SEVERITY_INFO,
                 transition: sm.Transition | None = None) -> None:
        ctx = self._ctx
        if transition is None:
            # A repeating problem (a bad frame every frame) is reported once per few seconds.
            key = re.sub(r"[0-9.]+", "#", text)[:64]  # numbers (frame seq, times) aside
            now = time.monotonic()
            last = self._last.get(key)
            if last is not None and now - last < EVENT_REPEAT_S:
                self.suppressed += 1
                return
            self._last[key] = now
        level = logging.WARNING if severity <= 4 else logging.INFO
        log.log(level, "%s", text)
        if ctx.flight_log is not None:
            rec: dict[str, Any] = {"t": ctx.clock.now(), "text": text, "severity": severity}
            if transition is not None:
                rec.update({"from": transition.from_state.value, "to": transition.to_state.value})
            ctx.flight_log.write("event", rec)
        if ctx.link_ready():
            with contextlib.suppress(Exception):
                ctx.link.send_statustext(severity, text[:200])
