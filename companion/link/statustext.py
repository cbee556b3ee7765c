"""STATUSTEXT chunking (send) and reassembly (receive), MAVLink 2 rules (pure, no I/O).

A STATUSTEXT carries 50 bytes of ASCII text. A longer text is sent as several messages with
the same non-zero `id` and `chunk_seq` 0, 1, 2, ...; a chunk shorter than 50 bytes (i.e. one
holding a NUL) ends the text, so a text whose length is a multiple of 50 gets an extra empty
chunk. `id` 0 means "the whole text is in this one message".
"""

from __future__ import annotations

from dataclasses import dataclass, field

CHUNK_LEN = 50
MAX_CHUNKS = 256  # chunk_seq is a uint8


def encode_text(text: str) -> bytes:
    """The text as the ASCII bytes STATUSTEXT carries (non-ASCII replaced by '?')."""
    return text.replace("\x00", " ").encode("ascii", errors="replace")


def chunk_text(text: str, statustext_id: int) -> list[tuple[bytes, int, int]]:
    """Split `text` into (chunk_bytes, id, chunk_seq) triples ready for STATUSTEXT.

    `statustext_id` (1..65535) is used only when more than one chunk is needed.
    """
    data = encode_text(text)
    if len(data) <= CHUNK_LEN:
        return [(data, 0, 0)]
    if not 1 <= statustext_id <= 0xFFFF:
        raise ValueError(f"statustext id must be 1..65535, got {statustext_id}")
    chunks = [data[i:i + CHUNK_LEN] for i in range(0, len(data), CHUNK_LEN)]
    if len(chunks[-1]) == CHUNK_LEN:
        chunks.append(b"")  # the terminating NUL has to travel somewhere
    chunks = chunks[:MAX_CHUNKS]
    return [(c, statustext_id, seq) for seq, c in enumerate(chunks)]


@dataclass
class _Pending:
    parts: dict[int, str] = field(default_factory=dict)
    started_s: float = 0.0
    severity: int = 6


class StatustextAssembler:
    """Reassembles chunked STATUSTEXTs per (source, id); gives up on a text after `timeout_s`."""

    def __init__(self, timeout_s: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self._pending: dict[tuple[int, int, int], _Pending] = {}

    def add(self, src: tuple[int, int], severity: int, text: str, statustext_id: int,
            chunk_seq: int, now_s: float) -> tuple[int, str] | None:
        """Feed one received chunk; returns (severity, full_text) when a text is complete.

        An incomplete text whose end never arrives is returned as far as it got once it is
        older than `timeout_s` (at the next call), so no text is silently lost.
        """
        text = text.rstrip("\t")  # PX4 marks texts that duplicate an event with a TAB
        if statustext_id == 0:
            return severity, text
        key = (src[0], src[1], statustext_id)
        pending = self._pending.setdefault(key, _Pending(started_s=now_s, severity=severity))
        pending.parts[chunk_seq] = text
        if len(text) < CHUNK_LEN:
            del self._pending[key]
            ordered = [pending.parts[k] for k in sorted(pending.parts)]
            return pending.severity, "".join(ordered)
        return None

    def expire(self, now_s: float) -> list[tuple[int, str]]:
        """Texts whose final chunk never came, as far as they got (oldest first)."""
        out = []
        for key, pending in list(self._pending.items()):
            if now_s - pending.started_s > self.timeout_s:
                del self._pending[key]
                ordered = [pending.parts[k] for k in sorted(pending.parts)]
                out.append((pending.severity, "".join(ordered) + "..."))
        return out
