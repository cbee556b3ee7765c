"""`ibvs bench`: timing figures for the parts with a speed target. It prints; it never fails.

Each figure is a median and a 99th percentile over many repetitions on this machine. Other
parts contribute their own `bench_*() -> dict` functions (listed in EXTRA_BENCHES); a part
that is not installed or fails is reported as such instead of stopping the run.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time

import numpy as np

# (title, module, function, target text)
EXTRA_BENCHES = [
    ("physics step (JSBSim + inner loop)", "sim.physics.bench", "bench_physics", ""),
    ("camera render 640x480 / 1280x720", "sim.camera.bench", "bench_render", "<= 1 ms median at 640x480"),
    ("realistic camera render 640x480, and each defect off", "sim.camera.bench",
     "bench_realistic", "<= 4 ms median"),
    ("vision detect+track", "companion.vision.bench", "bench_vision", ""),
    ("frame to setpoint (companion)", "companion.service.bench", "bench_frame_to_setpoint",
     "<= 2 ms median, <= 5 ms p99 at 640x480"),
    ("MAVLink link (companion)", "companion.link.bench", "bench_link", ""),
    ("frame transport (stand-in -> companion)", "sim.camera.bench", "bench_frame_transport", ""),
    ("MJPEG transport: JPEG quality vs centroids, codec cost 640x480", "companion.vision.jpeg_bench",
     "bench_jpeg_transport", ""),
    ("vision accuracy on the realistic camera + MJPEG, against the stand-in's truth",
     "companion.vision.accuracy_bench", "bench_vision_accuracy",
     ">= 99.5 % found, 0 wrong, <= 0.2 px RMS (r >= 4 px), <= 0.4 px (r < 4 px)"),
    ("stand-in real-time factor", "sim.bench", "bench_standin", ">= 30x alone"),
    ("closed loop real-time factor, with each process's CPU per simulated second",
     "companion.service.bench", "bench_closed_loop_cpu", ">= 10x"),
    ("control step vs the same arithmetic in plain numpy, timed interleaved",
     "companion.control_bench", "bench_control_vs_numpy", "ratio <= 0.5"),
    ("tracking four discs vs a textbook full-frame OpenCV pipeline, timed interleaved",
     "companion.vision.bench", "bench_tracking_vs_full_frame", "ratio <= 0.2"),
    ("companion CPU per second of a real flight (ms/s), by stage and thread",
     "companion.service.flight_cpu_bench", "bench_flight_cpu",
     "real time: <= 30 at 25 Hz 640x480, <= 80 at 60 Hz 1280x720"),
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=5000, help="repetitions per figure")
    p.add_argument("--only", choices=["control", "all"], default="all")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def percentiles_us(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": len(a)}


def bench_control_step(n_targets: int, repeats: int) -> dict:
    """One control step as the service runs it: rays -> q, Q -> delta, W -> law -> F, dhat,
    rhohat (`companion.control_bench.companion_step`)."""
    from companion.control_bench import companion_step, previous_features, scene

    s = scene(n_targets)
    prev = previous_features(s)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        companion_step(s, prev)
        samples.append(time.perf_counter() - t0)
    return percentiles_us(samples)


def measure(only: str, repeats: int) -> dict:
    """Every figure, keyed by title; a bench that is missing or fails is a string instead."""
    results: dict = {}
    for n in (4, 16):
        results[f"control_step_{n}_targets"] = bench_control_step(n, repeats)
    if only == "all":
        for title, module, func, _target in EXTRA_BENCHES:
            try:
                results[title] = getattr(importlib.import_module(module), func)()
            except ModuleNotFoundError:
                results[title] = "not available in this build"
            except Exception as exc:  # a benchmark never fails the command
                results[title] = f"failed: {type(exc).__name__}: {exc}"
    return results


def run(args: argparse.Namespace) -> int:
    if args.json:
        # stdout carries the JSON document alone: the benches' progress lines go to stderr
        with contextlib.redirect_stdout(sys.stderr):
            results = measure(args.only, args.repeats)
        print(json.dumps(results, indent=2))
        return 0
    results = measure(args.only, args.repeats)
    from rich.console import Console
    from rich.table import Table

    table = Table(title="ibvs bench (this machine; figures, not pass/fail)")
    table.add_column("what")
    table.add_column("figures")
    table.add_column("target")
    targets = {t: tgt for t, _, _, tgt in EXTRA_BENCHES}
    for key, value in results.items():
        if isinstance(value, dict):
            shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items())
        else:
            shown = str(value)
        target = "<= 50 us median (4 targets)" if key == "control_step_4_targets" else targets.get(key, "")
        table.add_row(key, shown, target)
    Console(width=160).print(table)
    return 0
