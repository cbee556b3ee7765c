"""A log file that can fail without taking anything down: size-capped and rotated, and on a
write error (a full disk, a removed card) it reports once and stops, never raising into the
setpoint or frame path (docs/SAFETY.md, "Logging failures").

Rotation follows logging.handlers.RotatingFileHandler's naming: when the file would pass
`max_bytes`, it becomes `NAME.1` (`NAME.1` becomes `NAME.2`, ..., the oldest beyond `backups`
is removed) and a new `NAME` starts, through `on_rotate` (the flight log rewrites its header).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

log = logging.getLogger("companion.service")

Opener = Callable[[Path, str], IO[Any]]  # (path, mode) -> an open file


def _open(path: Path, mode: str) -> IO[Any]:
    if "b" in mode:
        return open(path, mode, buffering=1 << 16)  # noqa: SIM115 (open for the run)
    return open(path, mode, encoding="utf-8")  # noqa: SIM115 (open for the run)


class LogFile:
    """One append-only log file (text or binary) with a size cap, rotation and failure state.

    `on_failure(text)` is called once, on the first error; afterwards every write is a no-op
    and `failure` says what happened. `on_rotate(file)` writes what each new file starts with.
    """

    def __init__(self, path: str | Path, *, binary: bool = False, max_bytes: int = 0,
                 backups: int = 3, on_failure: Callable[[str], None] | None = None,
                 opener: Opener = _open) -> None:
        self.path = Path(path)
        self.binary = binary
        self.max_bytes = max_bytes  # 0: no cap
        self.backups = backups
        self.on_failure = on_failure
        self.on_rotate: Callable[[LogFile], None] | None = None
        self._opener = opener
        self.failure: str | None = None
        self.rotations = 0
        self.bytes = 0  # in the current file
        self._fh: IO[Any] | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = opener(self.path, "wb" if binary else "w")
        except OSError as exc:
            self._fail("open", exc)

    @property
    def ok(self) -> bool:
        return self._fh is not None and self.failure is None

    def write(self, data: Any, size: int) -> bool:
        """Append `data` (str or bytes of `size` bytes); False when it was not written."""
        if self._fh is None:
            return False
        if self.max_bytes and self.bytes and self.bytes + size > self.max_bytes:
            self._rotate()
            if self._fh is None:
                return False
        try:
            self._fh.write(data)
        except OSError as exc:
            self._fail("write", exc)
            return False
        self.bytes += size
        return True

    def rewrite_start(self, data: str) -> bool:
        """Overwrite the file's first bytes in place (same length), then go on at its end."""
        if self._fh is None:
            return False
        try:
            self._fh.flush()
            self._fh.seek(0)
            self._fh.write(data)
            self._fh.seek(0, 2)
        except OSError as exc:
            self._fail("write", exc)
            return False
        return True

    def flush(self) -> None:
        if self._fh is None:
            return
        try:
            self._fh.flush()
        except OSError as exc:
            self._fail("flush", exc)

    def close(self) -> None:
        fh, self._fh = self._fh, None
        if fh is None:
            return
        try:
            fh.close()  # flushes
        except OSError as exc:
            self._fail("close", exc)

    def _rotate(self) -> None:
        self.close()
        if self.failure is not None:
            return
        try:
            for i in range(self.backups, 0, -1):
                older = self.path.with_name(f"{self.path.name}.{i}")
                newer = self.path.with_name(f"{self.path.name}.{i - 1}") if i > 1 else self.path
                if i == self.backups:
                    older.unlink(missing_ok=True)
                if newer.exists():
                    newer.rename(older)
            self._fh = self._opener(self.path, "wb" if self.binary else "w")
        except OSError as exc:
            self._fail("rotate", exc)
            return
        self.bytes = 0
        self.rotations += 1
        if self.on_rotate is not None:
            self.on_rotate(self)

    def _fail(self, what: str, exc: OSError) -> None:
        """Stop logging to this file and say so once; the file is left as it is."""
        fh, self._fh = self._fh, None
        if fh is not None:
            with contextlib.suppress(OSError):  # the buffered tail cannot be written either
                fh.close()
        if self.failure is not None:
            return
        self.failure = f"{self.path.name}: {what} failed ({exc.strerror or exc}); logging stopped"
        log.error("%s", self.failure)
        if self.on_failure is not None:
            self.on_failure(self.failure)
