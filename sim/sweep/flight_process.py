"""`python -m sim.sweep.flight_process JOB RECORD`: one campaign flight in a process of its
own (started by the task, sim/sweep/campaign.py fly_one): the pickled FlightJob in, its record
out as JSON, written whole (to a temporary name, then renamed).

When the worker that started it dies (killed, its machine lost), the flight stops: its stand-in
and companion are stopped by their PIDs as on Ctrl-C, and no record is written, since the
scheduler flies the flight again elsewhere, maybe in this same folder.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import sys
import threading
import time
from pathlib import Path

from sim.sweep.campaign import FlightJob, fly

PARENT_POLL_S = 1.0


def _stop_when_orphaned(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os.kill(os.getpid(), signal.SIGINT)  # the flight's own Ctrl-C path stops its processes


def main(argv: list[str]) -> int:
    parent = os.getppid()
    threading.Thread(target=_stop_when_orphaned, args=(parent,), daemon=True).start()
    job_file, record_file = (Path(a) for a in argv)
    job = pickle.loads(job_file.read_bytes())  # written by fly_one for this process
    if not isinstance(job, FlightJob):
        raise SystemExit(f"{job_file}: not a flight job")
    try:
        record = fly(job)
    except KeyboardInterrupt:
        return 1
    if os.getppid() != parent:
        return 1
    tmp = record_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(record) + "\n")
    os.replace(tmp, record_file)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
