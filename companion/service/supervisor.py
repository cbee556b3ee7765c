"""The service's tasks, restarted when they crash, and every crash reported (docs/SAFETY.md,
"Logging failures"): the setpoint stream must outlive every other part of the companion.

Each part's loop already turns its expected failures into events; an exception that still
escapes one is a bug. The supervisor then reports it (the service log, the flight log, a
STATUSTEXT), and runs the loop again after a short pause. A crash of an essential task (the
setpoint stream) is also a failsafe cause: `on_essential_crash(text)` hands it to the control
loop, whose fault the state machine turns into a failsafe while engaged.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("companion.service")

SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4

LoopFactory = Callable[[], Coroutine[Any, Any, None]]


@dataclass
class TaskRecord:
    name: str
    essential: bool
    restarts: int = 0
    last_error: str | None = None


class TaskSupervisor:
    def __init__(self, report: Callable[[str, int], None],
                 on_essential_crash: Callable[[str], None]) -> None:
        """`report(text, severity)`: an event; `on_essential_crash(text)`: a failsafe cause."""
        self._report = report
        self._on_essential_crash = on_essential_crash
        self.records: dict[str, TaskRecord] = {}

    def start(self, name: str, loop: LoopFactory, *, essential: bool = False,
              restart_delay_s: float = 0.1) -> asyncio.Task:
        """Run `loop()` as a task named `name`, again after each crash; a normal return ends
        it. The task's cancel (shutdown) is never caught."""
        record = self.records[name] = TaskRecord(name, essential)
        return asyncio.create_task(self._supervise(record, loop, restart_delay_s), name=name)

    async def _supervise(self, record: TaskRecord, loop: LoopFactory, delay_s: float) -> None:
        while True:
            try:
                await loop()
                return
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                record.restarts += 1
                record.last_error = f"{type(exc).__name__}: {exc}"
                log.error("task %s crashed", record.name, exc_info=exc)
                text = f"{record.name} crashed ({record.last_error}); restarted"
                if record.essential:
                    self._on_essential_crash(text)
                self._report(text, SEVERITY_CRITICAL if record.essential else SEVERITY_WARNING)
            await asyncio.sleep(delay_s)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        """Restarts and the last crash of each task (`ibvs status`)."""
        return {name: {"restarts": r.restarts, "last_error": r.last_error}
                for name, r in self.records.items()}
