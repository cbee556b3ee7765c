"""The flight's programs as child processes (`python -m companion.cli sim|run ...`, or a
SITL's own binary), each with its output in a file, started and stopped by their own PIDs
only."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from sim.demo.child_env import companion_cli_env
from sim.demo.spec import FlightFailed


class Process:
    """A child process (`python -m companion.cli ...`) with its output in a file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str], *,
                 program: bool = False, cwd: Path | None = None,
                 own_session: bool = False) -> None:
        """`argv`: the `ibvs` command's arguments, or with `program` a whole command line
        (a SITL binary), run in `cwd` (default: the log's folder). `own_session`: in a
        session of its own, which Linux's autogroup scheduling gives a CPU share of its own
        (a real-time flight's processes must not share one with the terminal's other work)."""
        self.name = name
        self.log_path = log_path
        # both programs flush their logs on SIGINT; PX4's daemon ignores it, and stops on
        # SIGTERM as ArduPilot's SITL does
        self.stop_signal = signal.SIGTERM if program else signal.SIGINT
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        # run in the output folder (there is no source tree in a wheel install), with this
        # process's import root first on the path, so a checkout runs its own code
        command = argv if program else [sys.executable, "-m", "companion.cli", *argv]
        self.proc = subprocess.Popen(command, cwd=cwd or log_path.parent, stdout=self._log,
                                     stderr=subprocess.STDOUT,
                                     env=env if program else companion_cli_env(env),
                                     start_new_session=own_session)
        self.pid = self.proc.pid

    def exited(self) -> int | None:
        return self.proc.poll()

    def tail(self, n: int = 6) -> str:
        self._log.flush()
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])

    def kill_hard(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.pid, signal.SIGKILL)

    def stop(self, grace_s: float = 10.0) -> None:
        """`stop_signal`, then SIGKILL; by our own PID only."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, self.stop_signal)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._log.close()


def wait_for_tcp(port: int, proc: Process, timeout_s: float) -> None:
    """Until the stand-in's (or the follow camera's) frame server accepts connections (it
    is then fully up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.exited() is not None:
            raise FlightFailed(f"the {proc.name} exited at start (code {proc.exited()}):\n"
                               f"{proc.tail()}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise FlightFailed(f"the {proc.name}'s frame server did not open port {port} in "
                       f"{timeout_s:g} s")
