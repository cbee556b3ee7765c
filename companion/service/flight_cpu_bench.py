"""The companion's CPU per second of flight, in a real flight, broken down by stage.

`bench_flight_cpu()` flies `ibvs demo`'s plan (take-off, offboard, engage, servo to the goal
and hold over the pattern, no landing) with a real `ibvs sim` and a real `ibvs run` as
separate processes, in real time and in lockstep, at 25 Hz 640x480 and 60 Hz 1280x720: the
stand-in's ideal camera sending raw frames (the realistic camera's MJPEG would add the JPEG
decode, docs/CAMERA.md), the debug views off, the flight log and .tlog on as deployed.

Measured from outside the companion, so the measurement costs it nothing:
- its CPU (user + system) from Linux /proc/<pid>/stat, and each thread's from
  /proc/<pid>/task/<tid>/stat, read every 0.1 s and interpolated at the moments the plan
  engaged and ended the servo: ms of CPU per second of flight (simulated seconds; in real
  time they are wall seconds) over the servo and hold alone;
- the stage breakdown from py-spy (a sampling profiler reading the process's memory from
  its own process, non-blocking, 100 Hz, idle threads left out) attached while the servo
  runs: each busy sample is charged to a stage by `companion.service.cpu_stages`, and each
  thread's measured CPU is shared out over the stages of its own samples (the sampler's
  notion of a busy thread is not the kernel's, so shares are taken within a thread only).
  Without py-spy on PATH (or next to the interpreter; `pip install py-spy`) the breakdown
  is missing and says so.

Timing figures only: never pass/fail (Linux only).
"""

from __future__ import annotations

import bisect
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from companion.service import cpu_stages

SAMPLE_PERIOD_S = 0.1
PROFILE_RATE_HZ = 100
# (name, width, height, rate, focal length): the default camera's field of view at each size
CAMERAS = (("25Hz_640x480", 640, 480, 25.0, 250.0), ("60Hz_1280x720", 1280, 720, 60.0, 500.0))


def _cpu_of(path: str) -> float | None:
    """User + system CPU seconds in a /proc .../stat file; None once it is gone."""
    try:
        with open(path) as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _threads_cpu(pid: int) -> dict[int, float]:
    """{tid: CPU seconds} of every thread of `pid`."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    out = {}
    for tid in tids:
        seconds = _cpu_of(f"/proc/{pid}/task/{tid}/stat")
        if seconds is not None:
            out[int(tid)] = seconds
    return out


def py_spy() -> str | None:
    """The py-spy executable: on PATH or beside this interpreter."""
    found = shutil.which("py-spy")
    beside = Path(sys.executable).parent / "py-spy"
    return found or (str(beside) if beside.is_file() else None)


class CompanionWatch(threading.Thread):
    """Finds the `ibvs run` child of this process, reads its CPU every SAMPLE_PERIOD_S and,
    once `servo_started` is set, attaches py-spy to it."""

    def __init__(self, profile_dir: Path, profile_s: float | None) -> None:
        super().__init__(name="companion-cpu-watch", daemon=True)
        self.readings: list[tuple[float, float, dict[int, float]]] = []  # (monotonic, cpu, threads)
        self.servo_started = threading.Event()
        self.servo_cut: tuple[float, float | None] | None = None  # (monotonic, simulated s)
        self.done = threading.Event()
        self.pid: int | None = None
        self.raw_path = profile_dir / "companion.raw"
        self._profile_s = profile_s
        self._profiler: subprocess.Popen | None = None
        self.profiler_note = "" if py_spy() else "py-spy not found (pip install py-spy)"

    def run(self) -> None:
        from companion.service.bench import _children_cpu_s

        while not self.done.wait(SAMPLE_PERIOD_S):
            if self.pid is None:
                found = [pid for pid, (cmd, _) in _children_cpu_s().items()
                         if " run " in f"{cmd} "]
                self.pid = found[0] if found else None
                continue
            now = time.monotonic()
            cpu = _cpu_of(f"/proc/{self.pid}/stat")
            if cpu is None:
                break  # it exited
            self.readings.append((now, cpu, _threads_cpu(self.pid)))
            if self.servo_started.is_set() and self._profiler is None and self.servo_cut is None:
                self._start_profiler()
        self._stop_profiler()

    def _start_profiler(self) -> None:
        exe = py_spy()
        if exe is None or self.pid is None:
            self._profiler = subprocess.Popen(["true"])  # nothing to run: mark it tried
            return
        argv = [exe, "record", "--pid", str(self.pid), "--rate", str(PROFILE_RATE_HZ),
                "--format", "raw", "--nonblocking", "--threads", "-o", str(self.raw_path)]
        if self._profile_s is not None:
            argv += ["--duration", f"{max(1, int(self._profile_s))}"]
        self._profiler = subprocess.Popen(argv, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL)

    def end_profile(self) -> None:
        """Stop the profiler now (it writes what it has): the servo ended early."""
        proc = self._profiler
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # our own child, by its handle

    def _stop_profiler(self) -> None:
        proc = self._profiler
        if proc is None:
            return
        try:
            proc.wait(15.0)  # it ends with its duration, or when the companion exits
        except subprocess.TimeoutExpired:
            proc.kill()  # our own child, by its handle
            proc.wait(5.0)

    def cpu_at(self, t: float) -> tuple[float, dict[int, float]] | None:
        """The process's and its threads' CPU seconds at monotonic time `t`, interpolated."""
        times = [r[0] for r in self.readings]
        i = bisect.bisect_left(times, t)
        if not self.readings or i == 0 or i >= len(times):
            return None
        (t0, c0, th0), (t1, c1, th1) = self.readings[i - 1], self.readings[i]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        # a thread that ended between the readings keeps its last figure
        threads = {tid: th0.get(tid, 0.0) + w * (th1.get(tid, th0.get(tid, 0.0)) - th0.get(tid, 0.0))
                   for tid in th0.keys() | th1.keys()}
        return c0 + w * (c1 - c0), threads


def fly_and_measure(realtime: bool, width: int, height: int, rate_hz: float, focal_px: float,
                    servo_s: float = 30.0, seed: int = 0,
                    keep_profile: Path | None = None) -> dict[str, Any]:
    """One flight; the companion's CPU over its servo and hold (see the module doc).
    `keep_profile`: where to copy py-spy's collapsed stacks (for reading them)."""
    from sim.demo.flight import FlightSpec, run_flight

    camera = {"width_px": width, "height_px": height, "fx_px": focal_px, "fy_px": focal_px,
              "cx_px": (width - 1) / 2.0, "cy_px": (height - 1) / 2.0, "rate_hz": rate_hz}
    # the live views off (a deployment runs without them): the stand-in's and the companion's
    tables: dict[str, dict[str, Any]] = {"camera": camera, "frames": {"mjpeg_port": 0},
                                         "service": {"debug_view_port": 0}}
    if rate_hz > 50.0:  # the setpoints come at least as often as the frames (config rule)
        tables["service"]["setpoint_rate_hz"] = rate_hz
    with tempfile.TemporaryDirectory(prefix="ibvs-cpu-") as tmp:
        watch = CompanionWatch(Path(tmp), servo_s if realtime else None)

        def say(text: str) -> None:
            line = text.rstrip()
            if line.endswith(" servo"):
                watch.servo_started.set()
            elif watch.servo_started.is_set() and watch.servo_cut is None and (
                    "autopilot mode" in line or "ailsafe" in line):
                # the flight is failing (on a starved host, a stale camera or setpoint
                # stream): the servo's figures end here
                watch.servo_cut = (time.monotonic(), _sim_time_of(line))
                watch.end_profile()

        spec = FlightSpec(out_dir=Path(tmp) / "flight", servo_s=servo_s, land=False, seed=seed,
                          realtime=realtime, camera="ideal", tables=tables,
                          prefer_default_ports=False, wall_limit_s=300.0, say=say)
        watch.start()
        try:
            result = run_flight(spec)
        finally:
            watch.done.set()
            watch.join(30.0)
        raw = (watch.raw_path.read_text().splitlines() if watch.raw_path.is_file() else [])
        if keep_profile is not None and raw:
            shutil.copyfile(watch.raw_path, keep_profile)
    return _figures(result, watch, raw)


def _sim_time_of(line: str) -> float | None:
    """The simulated time of a plan progress line ("t =  12.30 s  ..."), None if none."""
    head = line.strip()
    if not head.startswith("t ="):
        return None
    with contextlib.suppress(ValueError, IndexError):
        return float(head[3:].split()[0])
    return None


def _figures(result: Any, watch: CompanionWatch, raw: list[str]) -> dict[str, Any]:
    wall, sim = dict(result.plan_wall_times), dict(result.plan_times)
    cut = watch.servo_cut
    if "servo_end" not in wall and cut is not None and cut[1] is not None:
        wall["servo_end"], sim["servo_end"] = cut  # the servo until the flight failed
    if not {"servo", "servo_end"} <= set(wall) or not {"servo", "servo_end"} <= set(sim):
        return {"flight_ok": result.ok, "failure": result.failure or "no servo phase"}
    start, end = watch.cpu_at(wall["servo"]), watch.cpu_at(wall["servo_end"])
    flight_s = sim["servo_end"] - sim["servo"]
    if start is None or end is None or flight_s <= 0:
        return {"flight_ok": result.ok, "failure": "the companion's CPU was not read"}
    ms_per_s = 1000.0 * (end[0] - start[0]) / flight_s
    prof = cpu_stages.profile(cpu_stages.parse_raw(raw))
    per_tid = {tid: 1000.0 * (seconds - start[1].get(tid, 0.0)) / flight_s
               for tid, seconds in end[1].items()}
    threads: dict[str, float] = {}
    for tid, ms in per_tid.items():
        name = prof.threads.get(tid, ("", 0))[0] or f"tid {tid}"
        threads[name] = round(threads.get(name, 0.0) + ms, 1)
    out: dict[str, Any] = {
        "companion_ms_per_s": round(ms_per_s, 1),
        "flight_s": round(flight_s, 2),
        "wall_s": round(wall["servo_end"] - wall["servo"], 2),
        "flight_ok": result.ok,
        "threads_ms_per_s": dict(sorted(threads.items(), key=lambda kv: -kv[1])),
    }
    if prof.total:
        out["stages_ms_per_s"] = cpu_stages.split_threads_ms(per_tid, ms_per_s, prof)
        out["profile_samples"] = prof.total
    else:
        out["stages_ms_per_s"] = watch.profiler_note or "no profile samples"
    if not result.ok:
        out["failure"] = result.failure  # the figures cover the servo until then
    return out


def bench_flight_cpu(servo_s: float = 30.0) -> dict[str, Any]:
    """{"realtime_25Hz_640x480": {...}, "lockstep_25Hz_640x480": {...}, ... 60Hz_1280x720}:
    companion_ms_per_s (CPU per second of flight over the servo and hold), the stages and
    threads that spent it. Real time first: the figure a deployment lives with."""
    results: dict[str, Any] = {}
    for name, width, height, rate, focal in CAMERAS:
        for realtime in (True, False):
            key = f"{'realtime' if realtime else 'lockstep'}_{name}"
            try:
                results[key] = fly_and_measure(realtime, width, height, rate, focal, servo_s)
            except Exception as exc:  # a benchmark never fails the command
                results[key] = f"failed: {type(exc).__name__}: {exc}"
    return results


if __name__ == "__main__":  # pragma: no cover - a manual run
    import json

    # python -m companion.service.flight_cpu_bench [realtime_25Hz_640x480 ...] [--keep DIR]
    args = sys.argv[1:]
    keep = Path(args.pop(args.index("--keep") + 1)) if "--keep" in args else None
    args = [a for a in args if a != "--keep"] or ["realtime_25Hz_640x480"]
    known = [f"{m}_{c[0]}" for m in ("realtime", "lockstep") for c in CAMERAS]
    unknown = [a for a in args if a not in known]
    if unknown:
        sys.exit(f"flight_cpu_bench: unknown case {unknown[0]!r}; the cases: {', '.join(known)}")
    for arg in args:
        mode, rest = arg.split("_", 1)
        cam = next(c for c in CAMERAS if c[0] == rest)
        with contextlib.redirect_stdout(sys.stderr):
            figures = fly_and_measure(mode == "realtime", *cam[1:], keep_profile=(
                keep / f"{arg}.raw" if keep is not None else None))
        print(arg, json.dumps(figures, indent=1))
