"""What the autopilot wants sent, in order: `Outgoing(msg, link)`, `link=None` for every
link; STATUSTEXTs longer than one message are chunked as MAVLink 2 does."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot.mavconst import MAX_STATUSTEXT


@dataclass
class Outgoing:
    msg: mavlink.MAVLink_message
    link: int | None  # None: every link


class Outbox:
    """The queue the runner drains after each message and each physics step."""

    def __init__(self, counters: Counter[str]) -> None:
        self.items: list[Outgoing] = []
        self.counters = counters
        self._text_id = 0

    def __bool__(self) -> bool:
        return bool(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def take(self) -> list[Outgoing]:
        out, self.items = self.items, []
        return out

    def send(self, msg: mavlink.MAVLink_message, link: int | None) -> None:
        self.items.append(Outgoing(msg, link))

    def move_last_to(self, index: int) -> None:
        """Put the newest item at `index` (an ACK ahead of what its command produced)."""
        self.items.insert(index, self.items.pop())

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for every link (and count it)."""
        self.counters["statustext"] += 1
        data = text.encode("ascii", "replace")[:4 * MAX_STATUSTEXT]
        if len(data) <= MAX_STATUSTEXT:
            self.send(mavlink.MAVLink_statustext_message(severity, data), None)
            return
        # MAVLink 2 chunking: same id, chunk_seq 0.., the last chunk shorter than 50 bytes
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + MAX_STATUSTEXT] for i in range(0, len(data), MAX_STATUSTEXT)]
        if len(chunks[-1]) == MAX_STATUSTEXT:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self.send(mavlink.MAVLink_statustext_message(severity, chunk, self._text_id, seq),
                      None)
