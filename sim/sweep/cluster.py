"""The campaign's flights as dask.distributed tasks: on a LocalCluster of W worker processes,
or on a running cluster (`dask scheduler` + `dask worker`, docs/SWEEP.md "On a cluster").
One code path for both: a Client, one task per flight, records as they finish.

Each worker runs one flight at a time (one thread): a flight is already two busy processes,
the stand-in and the companion, which the task starts with subprocess.Popen (that works in
the workers' daemonic processes; only multiprocessing children are barred there). When a
worker dies, the scheduler runs its flights again elsewhere; a flight's task is idempotent
(sim/sweep/campaign.py fly_one), and a flight whose workers died
`distributed.scheduler.allowed-failures` times is recorded as lost.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import uuid
from collections.abc import Callable, Iterator

from sim.sweep.campaign import FlightJob, fly_one, lost_flight

# The local cluster's dask settings. A flight is latency-bound (each lockstep datagram wakes
# another process) on a machine whose cores it fills, so the cluster keeps its own wake-ups
# few: no statistical profiler sampling every 10 ms, event-loop health checks every 0.5 s
# instead of 20 ms (measured: an idle LocalCluster of 2 workers took 14 % of a core, 5 % so);
# and no thread-count variables in the workers' environment, which the flights' programs
# would inherit: they run as they do outside dask. docs/SWEEP.md gives a cluster's equivalent.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.nanny.pre-spawn-environ": {},
}


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, connect_timeout_s: float) -> Iterator:
    """A distributed.Client: to `scheduler` (an address, tcp://HOST:PORT) when given, within
    `connect_timeout_s`, else to a LocalCluster of `workers` single-threaded worker processes
    on 127.0.0.1."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        with Client(scheduler, timeout=connect_timeout_s) as client:
            yield client
        return
    # a free port: another campaign's dashboard may hold dask's default 8787
    with dask.config.set(LOCAL_CLUSTER_CONFIG), LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client


def _has_bokeh() -> bool:
    return importlib.util.find_spec("bokeh") is not None


def dashboard_link(client) -> str | None:
    """The dask dashboard's address, when the scheduler serves one (its pages need bokeh
    where the scheduler runs; without it the port serves only health and metrics)."""
    if "dashboard" not in client.scheduler_info().get("services", {}):
        return None
    return client.dashboard_link if client.run_on_scheduler(_has_bokeh) else None


def run_flights(client, jobs: list[FlightJob], on_record: Callable[[dict], None]) -> None:
    """Fly every job as a task; `on_record` gets each record as its flight finishes (in the
    order they finish). Returns when all are done; KeyboardInterrupt cancels the rest."""
    from distributed import as_completed

    run = uuid.uuid4().hex[:8]  # task keys of this run only: a rerun submits new tasks
    futures = {client.submit(fly_one, job, key=f"flight-{run}-{i}", pure=False): job
               for i, job in enumerate(jobs)}
    try:
        for future in as_completed(futures):
            job = futures[future]
            try:
                record = future.result()
            except Exception as exc:  # noqa: BLE001 - the task's workers died (KilledWorker)
                record = lost_flight(job, f"lost: {type(exc).__name__}: {exc}")
            on_record(record)
    except KeyboardInterrupt:
        client.cancel(list(futures))
        raise
