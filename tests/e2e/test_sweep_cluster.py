"""`ibvs sweep` on dask.distributed, flown for real: a campaign on a running cluster (a
`dask scheduler` and two `dask worker` processes on 127.0.0.1, one of them SIGKILLed in the
middle of a flight) records every flight, each equal to the same seed flown on the default
LocalCluster; a campaign resumed after losing a record flies that flight alone, and again
equally. Flights are lockstep, so a seed's record is the same wherever and whenever it flies,
up to the wall-clock fields."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from companion.cli import main
from sim.demo.child_env import companion_cli_env
from sim.sweep.records import RECORDS_FILE

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SEEDS = 2  # the shortest campaign that keeps both workers busy
WALL_FIELDS = {"wall_s", "real_time_factor", "out_dir", "host", "finished_unix_s",
               "probe_timeouts",
               # the companion's last estimate in the scored window: measured to differ in its
               # 4th digit between two runs of the same seed on a loaded host, on the process
               # pool as on dask (the path, the scores and the other estimates did not)
               "dhat_final_m", "rhohat_final", "dhat_over_d_final"}
START_TIMEOUT_S = 90.0


def _records(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / RECORDS_FILE).read_text().splitlines()]


def _flown(record: dict) -> dict:
    """A record without what depends on the wall clock or the folder it flew in."""
    out = {k: v for k, v in record.items() if k not in WALL_FIELDS}
    if out.get("summary"):
        out["summary"] = {k: v for k, v in out["summary"].items() if k not in WALL_FIELDS}
    return out


def _by_seed(records: list[dict]) -> dict[int, dict]:
    return {r["seed"]: _flown(r) for r in records}


def _plan_times(record: dict) -> dict | None:
    return (record.get("summary") or {}).get("plan_times_s")


def assert_same_flights(records: list[dict], others: list[dict]) -> None:
    """Seed for seed the same records, the wall-clock fields aside. Two causes make a flight
    depend on the host's load, both wall-clock waits of the flight plan (sim/demo/) that run
    out on an overloaded host: a probe timeout (the companion did not answer within 5 s,
    sim/demo/probe.py; the record counts them) and the 0.5 s wait for a command's thread
    (sim/demo/plan.py CONFIRM_WAIT_S; measured at a real-time factor of 0.25: the takeoff one
    simulated second late, so the plan's times differ). Such seeds are left out; when no seed
    is left the host was too loaded to compare at all."""
    mine, theirs = _by_seed(records), _by_seed(others)
    assert sorted(mine) == sorted(theirs)
    raw = {r["seed"]: r for r in others}
    timed = {r["seed"] for r in records
             if r.get("probe_timeouts") or raw[r["seed"]].get("probe_timeouts")
             or _plan_times(r) != _plan_times(raw[r["seed"]])}
    if timed == set(mine):
        pytest.skip(f"every flight waited out the wall clock (host load "
                    f"{os.getloadavg()[0]:.0f})")
    assert {s: r for s, r in mine.items() if s not in timed} == {
        s: r for s, r in theirs.items() if s not in timed}


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM (a nanny closes its worker on it), then SIGKILL; by our own PID only."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _kill(procs: list[psutil.Process]) -> None:
    for proc in procs:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()


@pytest.fixture(scope="module")
def local_campaign(tmp_path_factory) -> Path:
    """The campaign on the default LocalCluster (2 workers)."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    assert main(["sweep", "--flights", str(SEEDS), "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture
def cluster(tmp_path):
    """A scheduler and two workers started with dask's own commands, on 127.0.0.1; the
    scheduler's address read from its scheduler file."""
    env = companion_cli_env(os.environ)  # the workers import this checkout's code
    scheduler_file = tmp_path / "scheduler.json"
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    procs: list[subprocess.Popen] = []

    def start(name: str, *argv: str) -> None:
        log = open(logs / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", *argv], cwd=tmp_path,
                                      env=env, stdout=log, stderr=subprocess.STDOUT))

    start("scheduler", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
          "--scheduler-file", str(scheduler_file), "--idle-timeout", "900")
    deadline = time.monotonic() + START_TIMEOUT_S
    while not scheduler_file.exists() and time.monotonic() < deadline:
        assert procs[0].poll() is None, (logs / "scheduler.log").read_text()
        time.sleep(0.2)
    address = json.loads(scheduler_file.read_text())["address"]
    for i in range(2):
        start(f"worker{i}", "worker", "--scheduler-file", str(scheduler_file), "--host",
              "127.0.0.1", "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
              "--name", f"w{i}", "--local-directory", str(tmp_path / f"w{i}"),
              "--death-timeout", "60")
    from distributed import Client

    client = Client(address, timeout=30)
    try:
        client.wait_for_workers(2, timeout=START_TIMEOUT_S)
        yield address, client
    finally:
        client.close()
        for proc in reversed(procs):
            _stop(proc)


def _kill_a_worker_mid_flight(client, sweep: subprocess.Popen) -> list[psutil.Process]:
    """SIGKILL the process of a worker that is flying a flight (its stand-in running); the
    processes it had started (the flight's process, its stand-in and companion)."""
    deadline = time.monotonic() + 300.0
    while time.monotonic() < deadline and sweep.poll() is None:
        pids = client.run(os.getpid)  # each worker process's PID, by its address
        for address, keys in client.processing().items():
            if not keys or address not in pids:
                continue
            worker = psutil.Process(pids[address])
            children = worker.children(recursive=True)
            if any("sim" in c.cmdline() for c in children):  # mid-flight
                os.kill(worker.pid, signal.SIGKILL)
                return children
        time.sleep(0.5)
    raise AssertionError("no worker was seen flying a flight")


def test_a_cluster_flies_the_local_clusters_records_and_survives_a_killed_worker(
        cluster, local_campaign, tmp_path):
    address, client = cluster
    out = tmp_path / "sweep"
    sweep = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "sweep", "--flights", str(SEEDS), "--seed",
         "0", "--scheduler", address, "--out", str(out)],
        env=companion_cli_env(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    orphans: list[psutil.Process] = []
    try:
        orphans = _kill_a_worker_mid_flight(client, sweep)
        # the killed worker's flight stops its own processes (sim/sweep/flight_process.py:
        # 1 s to notice, then SIGINT and at most 10 s before SIGKILL per process)
        _, alive = psutil.wait_procs(orphans, timeout=60)
        assert not alive, [p.cmdline() for p in alive]
        output, _ = sweep.communicate(timeout=600)
    finally:
        _kill(orphans)
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait(10)
    assert sweep.returncode == 0, output
    records = _records(out)
    # every flight recorded once: the killed worker's flight was flown again, not lost
    assert sorted(r["seed"] for r in records) == list(range(SEEDS))
    assert all(r["summary"] is not None for r in records), records
    assert_same_flights(records, _records(local_campaign))
    assert "flying on the cluster at " + address in output


def test_resume_flies_only_the_flights_without_a_record(local_campaign, tmp_path):
    out = tmp_path / "sweep"
    shutil.copytree(local_campaign, out)
    before = (out / RECORDS_FILE).read_text().splitlines()
    kept = [line for line in before if json.loads(line)["seed"] != 1]
    (out / RECORDS_FILE).write_text("\n".join(kept) + "\n")
    seed0 = out / "flights" / "seed-000000"
    seed0_files = {p.name: p.stat().st_mtime_ns for p in seed0.iterdir()}
    resumed_at = time.time()

    assert main(["sweep", "--flights", str(SEEDS), "--seed", "0", "--out", str(out),
                 "--resume"]) == 0
    after = (out / RECORDS_FILE).read_text().splitlines()
    assert after[:len(kept)] == kept  # the recorded flights' lines untouched ...
    new = [json.loads(line) for line in after[len(kept):]]
    assert [r["seed"] for r in new] == [1]  # ... and only the missing one flown
    assert new[0]["finished_unix_s"] >= resumed_at
    assert {p.name: p.stat().st_mtime_ns for p in seed0.iterdir()} == seed0_files
    assert_same_flights(new, [r for r in map(json.loads, before) if r["seed"] == 1])
    report = json.loads((out / "sweep.json").read_text())
    assert [f["seed"] for f in report["flights"]] == list(range(SEEDS))


def test_resume_refuses_another_campaign_and_a_fresh_run_refuses_records(
        local_campaign, tmp_path, capsys):
    out = tmp_path / "sweep"
    shutil.copytree(local_campaign, out)
    records = (out / RECORDS_FILE).read_text()
    assert main(["sweep", "--flights", "1", "--out", str(out), "--resume",
                 "--latency", "80"]) == 2
    assert main(["sweep", "--flights", "1", "--out", str(out)]) == 2
    text = capsys.readouterr().out
    assert "holds another campaign (knobs, variants differ)" in text
    assert "already holds a campaign's records: --resume" in text
    assert (out / RECORDS_FILE).read_text() == records  # nothing flown, nothing written
    assert "Traceback" not in text


def test_a_study_flies_each_variant_and_reports_them_side_by_side(local_campaign, tmp_path):
    """Two variants on seed 0: `gains.k=0.9` is the tuned profile's own k, so its flight (with
    a gains file of its own, the profile's tables with k set) is the default campaign's seed 0
    exactly; k=1.2 flies differently and both sit in the report's comparison."""
    out = tmp_path / "study"
    assert main(["sweep", "--flights", "1", "--seed", "0", "--out", str(out),
                 "--grid", "gains.k=0.9,1.2"]) == 0
    records = {r["variant"]: r for r in _records(out)}
    assert set(records) == {"gains.k=0.9", "gains.k=1.2"}
    same, other = records["gains.k=0.9"], records["gains.k=1.2"]
    (base,) = [r for r in _records(local_campaign) if r["seed"] == 0]

    def scores(record: dict) -> dict:  # the summary names the gains file flown: not a score
        return {k: v for k, v in _flown(record)["summary"].items() if k != "gains"}

    assert same["draws"] == base["draws"]
    if not (same["probe_timeouts"] or base["probe_timeouts"]) and (
            _plan_times(same) == _plan_times(base)):  # see assert_same_flights
        assert scores(same) == scores(base)
    assert scores(other) != scores(base)
    assert same["replay"] == (f"ibvs demo --seed 0 --randomize --gains "
                              f"{out / 'variants' / 'v01-gains.k=0.9.toml'}")
    assert (out / "variants" / "v01-gains.k=0.9.toml").is_file()
    md = (out / "sweep.md").read_text()
    assert "# ibvs sweep: 2 variants, 2 flights" in md
    assert "| gains.k=0.9 | 1 |" in md and "| gains.k=1.2 | 1 |" in md
    assert "## variant gains.k=1.2" in md


def test_a_scheduler_that_cannot_be_reached_is_named(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on: bound, never listening
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
        # a short timeout: nothing will ever answer there
        assert main(["sweep", "--flights", "1", "--scheduler", address, "--connect-timeout", "2",
                     "--out", str(tmp_path / "sweep")]) == 3
    assert f"cannot reach the scheduler {address}" in capsys.readouterr().out
