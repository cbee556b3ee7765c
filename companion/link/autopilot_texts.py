"""The autopilot's STATUSTEXTs: chunked ones reassembled, kept with their arrival time (a
refused command's result carries the reasons that came with it), logged."""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any

from companion.link.statustext import StatustextAssembler

log = logging.getLogger("companion.link")


class AutopilotTexts:
    def __init__(self) -> None:
        self._assembler = StatustextAssembler()
        self._texts: deque[tuple[float, int, str]] = deque(maxlen=200)

    def on_statustext(self, msg: Any, now: float) -> bool:
        """Add one STATUSTEXT; False while a chunked text waits for the rest."""
        # id / chunk_seq are MAVLink 2 extensions: absent from a MAVLink 1 message
        done = self._assembler.add((msg.get_srcSystem(), msg.get_srcComponent()),
                                   msg.severity, msg.text, getattr(msg, "id", 0),
                                   getattr(msg, "chunk_seq", 0), now)
        if done is None:
            return False
        severity, text = done
        self._texts.append((now, severity, text))
        level = logging.ERROR if severity <= 3 else logging.INFO
        log.log(level, "autopilot: %s", text)
        return True

    def expire(self, now: float) -> None:
        """Chunked texts whose rest never came are kept as they are."""
        for severity, text in self._assembler.expire(now):
            self._texts.append((now, severity, text))

    def statustexts(self, since_s: float = -math.inf) -> list[tuple[int, str]]:
        """(severity, text) of the autopilot's STATUSTEXTs that arrived after `since_s`."""
        return [(s, t) for ts, s, t in self._texts if ts >= since_s]
