"""The process that flies a worker's flights (`python -m sim.sweep.flight_process`), and the
worker's handle on it (`FlightHost`).

Each dask worker thread starts one such process and hands it its flights one at a time: the
pickled FlightJob's file in, the record's file out (written whole: a temporary name, then
renamed), a line each way on its stdin and stdout. Started once and reused, as a process pool's
worker was: the imports a flight needs take seconds of wall time on a loaded host. Its own
process: the flight's lockstep peer (sim/demo/orchestrator.py) shares no interpreter with the
dask worker's threads.

When the worker that started it dies (killed, its machine lost), the flight stops: its stand-in
and companion are stopped by their PIDs as on Ctrl-C, and no record is written, since the
scheduler flies the flight again elsewhere, maybe in this same folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from sim.demo.child_env import companion_cli_env

PARENT_POLL_S = 1.0
STOP_GRACE_S = 20.0  # SIGINT to SIGKILL: the flight stops its two processes (10 s each at most)
LOG_FILE = "flight_process.out"  # in the flight's folder: this process's output for the flight
DONE = "done"


class FlightHost:
    """A worker thread's flight process, started when first needed (and again after it died),
    stopped by its own PID."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None

    def fly(self, job_file: Path, record_file: Path, timeout_s: float) -> str | None:
        """Fly the job in `job_file` (its record then in `record_file`); None when it was
        flown, else what went wrong."""
        if self._proc is None or self._proc.poll() is not None:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "sim.sweep.flight_process"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                env=companion_cli_env(os.environ))
        proc = self._proc
        try:
            proc.stdin.write(f"{job_file}\t{record_file}\n")
            proc.stdin.flush()
            ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
            answer = proc.stdout.readline().strip() if ready else None
        except OSError as exc:
            answer, ready = f"error: {exc}", True
        if answer == DONE:
            return None
        self.stop()
        if not ready:
            return f"no record after {timeout_s:g} s"
        return f"the flight process ended (code {proc.returncode}) {answer or ''}".strip()

    def stop(self) -> None:
        """SIGINT (its flight stops the stand-in and the companion), then SIGKILL."""
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGINT)
        try:
            proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _stop_when_orphaned(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os.kill(os.getpid(), signal.SIGINT)  # the flight's own Ctrl-C path stops its processes


def main() -> int:
    parent = os.getppid()
    threading.Thread(target=_stop_when_orphaned, args=(parent,), daemon=True).start()
    from sim.sweep.campaign import FlightJob, fly

    answers = os.fdopen(os.dup(sys.stdout.fileno()), "w")  # stdout itself: the flight's log
    for line in sys.stdin:
        job_file, record_file = (Path(p) for p in line.rstrip("\n").split("\t"))
        job = pickle.loads(job_file.read_bytes())  # written by fly_one for this process
        if not isinstance(job, FlightJob):
            raise SystemExit(f"{job_file}: not a flight job")
        with open(job_file.parent / LOG_FILE, "w") as log:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                record = fly(job)
            except KeyboardInterrupt:
                return 1
        if os.getppid() != parent:
            return 1
        tmp = record_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(record) + "\n")
        os.replace(tmp, record_file)
        answers.write(DONE + "\n")
        answers.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
