"""A synchronous look at the companion from the demo's orchestrator, over its control socket.

In lockstep the orchestrator holds the stand-in's tick while a plan command is sent, so the
command lands at a tick fixed by simulated time. Rather than guess how long the companion
takes, the probe asks it: `wait_stepped(t)` (the companion has finished its step at t: a
request it handles itself lands at its next step) and `wait_dispatched(n)` (the companion
has handed the command to its handler, which puts a forwarded MAVLink command on the wire in
the same step of its event loop). Both are bounded; on a timeout the caller holds the tick
for a fixed wall time instead (sim/demo/plan.py, sim/demo/orchestrator.py).

The protocol is the control socket's (companion/link/control_socket.py: JSON lines). This
client is blocking, polling `status` on one persistent connection every 0.5 ms, because the
orchestrator's loop is not asyncio; the plan's commands themselves go through
companion/client.py (sim/demo/plan_commands.py).
"""

from __future__ import annotations

import contextlib
import json
import socket
import time
from pathlib import Path
from typing import Any

POLL_S = 0.0005  # between status requests while waiting


class CompanionProbe:
    """`status` requests on one persistent connection to the companion's control socket."""

    def __init__(self, path: str | Path, timeout_s: float = 1.0) -> None:
        self.path = str(path)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""
        self._next_id = 1
        self.timeouts = 0  # waits that ran out (the caller fell back to a fixed hold)

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self._sock, self._buf = None, b""

    def status(self) -> dict[str, Any] | None:
        """The companion's part of `status`, or None when it does not answer."""
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(self.timeout_s)
                sock.connect(self.path)
                self._sock = sock
            rid = self._next_id
            self._next_id += 1
            self._sock.sendall(json.dumps({"id": rid, "op": "status"}).encode() + b"\n")
            while b"\n" not in self._buf:
                chunk = self._sock.recv(65536)
                if not chunk:
                    raise OSError("the companion closed its control socket")
                self._buf += chunk
            line, self._buf = self._buf.split(b"\n", 1)
            reply = json.loads(line)
        except (OSError, ValueError):
            self.close()
            return None
        if not isinstance(reply, dict) or not reply.get("ok"):
            return None
        result = reply.get("result", {})
        companion = result.get("companion") if isinstance(result, dict) else None
        return companion if isinstance(companion, dict) else None

    def control_requests(self) -> int | None:
        """How many acting requests the companion has dispatched so far."""
        status = self.status()
        return None if status is None else int(status.get("control_requests", 0))

    def wait_stepped(self, t: float, timeout_s: float) -> bool:
        """Until the companion's last step is at simulated time >= t; False on timeout."""
        return self._wait(lambda s: s.get("last_step_t") is not None
                          and float(s["last_step_t"]) >= t - 1e-9, timeout_s)

    def wait_dispatched(self, count: int, timeout_s: float) -> bool:
        """Until the companion has dispatched more than `count` acting requests."""
        return self._wait(lambda s: int(s.get("control_requests", 0)) > count, timeout_s)

    def _wait(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            status = self.status()
            if status is not None and done(status):
                return True
            if time.monotonic() >= deadline:
                self.timeouts += 1
                return False
            time.sleep(POLL_S)
