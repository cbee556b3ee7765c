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

from companion.core.features import E3, goal_feature, image_error, rays_to_features, true_rays_body
from companion.core.flow import flow_inertial
from companion.core.law import AdaptiveState, Gains, compute_law, force, integrate_adaptation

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
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=5000, help="repetitions per figure")
    p.add_argument("--only", choices=["control", "all"], default="all")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def percentiles_us(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": len(a)}


def ring_layout(n: int, radius: float = 0.25) -> np.ndarray:
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)])


def bench_control_step(n_targets: int, repeats: int) -> dict:
    """One control step as the service runs it: rays -> q, Q -> delta, W -> law -> F, dhat, rhohat."""
    pts = ring_layout(n_targets)
    goal = goal_feature(pts, np.array([0.0, 0.0, -1.0]))
    gains = Gains(k=0.4, sigma=0.05, c=2.0, lam=0.05, law="modified")
    R = np.eye(3)
    rays_prev = true_rays_body(pts, np.array([2.0, 1.5, -3.0]), R)
    rays_curr = true_rays_body(pts, np.array([1.99, 1.49, -3.0]), R)
    prev = rays_to_features(rays_prev, E3)
    state = AdaptiveState(2.0, 1.0)
    omega = np.array([0.01, -0.02, 0.0])
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        eta = R.T @ E3
        f = rays_to_features(rays_curr, eta)
        flow = flow_inertial(prev.q, R, prev.Q, f.q, R, f.Q, 0.04)
        delta = image_error(f.q, goal.q_star_A, R)
        terms = compute_law(gains, delta, flow.W_body, f.Q, eta, omega, goal.Q0_inv)
        force(state, terms, 1.0)
        integrate_adaptation(state, gains, flow.W_body, eta, terms, 0.02)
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
