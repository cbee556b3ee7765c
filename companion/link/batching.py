"""A step's output in one datagram: the write buffer pymavlink's packer writes into.

Each datagram wakes the receiving process (on this VM, a context switch each), so the
service sends a step's messages in a batch: they go out in one write, as PX4 and the
stand-in batch theirs, up to MAX_DATAGRAM_BYTES each. Outside a batch every frame is written
at once. Every frame written is also handed to the listeners (the .tlog), in order.
"""

from __future__ import annotations

from collections.abc import Callable


class WriteBuffer:
    """The file-like object the link's pymavlink packer writes its frames to."""

    MAX_DATAGRAM_BYTES = 1400  # below a typical path MTU, as MAVLink routers batch

    def __init__(self, write: Callable[[bytes], None]) -> None:
        self._write = write
        self._parts: list[bytes] = []
        self._size = 0
        self._batching = False
        self.listeners: list[Callable[[bytes], None]] = []

    @property
    def batching(self) -> bool:
        return self._batching

    def write(self, buf: bytes) -> None:
        if self._batching:
            if self._size + len(buf) > self.MAX_DATAGRAM_BYTES:
                self.flush()
            self._parts.append(bytes(buf))
            self._size += len(buf)
        else:
            self._write(buf)
        for listener in self.listeners:
            listener(buf)

    def flush(self) -> None:
        if self._parts:
            data, self._parts, self._size = b"".join(self._parts), [], 0
            self._write(data)

    def begin(self) -> None:
        """Collect what is written until `end()`."""
        self._batching = True

    def end(self) -> None:
        """Write what was collected (OSError: the connection failed)."""
        self._batching = False
        self.flush()
