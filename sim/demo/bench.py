"""The closed loop's speed: stand-in + companion in lockstep, camera 25 Hz at 640x480.

`bench_closed_loop()` flies the demo's scenario (no landing) and reports the real-time
factor of the flight itself (process start-up excluded). Target: >= 10x. A benchmark: it
prints and returns figures, it never fails on time.
"""

from __future__ import annotations

import tempfile
from pathlib import Path


def bench_closed_loop(servo_s: float = 20.0, seed: int = 0) -> dict:
    """Fly once in lockstep; {"real_time_factor" (the whole flight from take-off),
    "real_time_factor_servo" (engaged), "sim_s", "wall_s", ...}."""
    from sim.demo.flight import FlightSpec, run_flight

    with tempfile.TemporaryDirectory(prefix="ibvs-bench-") as tmp:
        spec = FlightSpec(out_dir=Path(tmp), servo_s=servo_s, land=False, seed=seed,
                          prefer_default_ports=False, wall_limit_s=300.0)
        result = run_flight(spec)
    return {
        "what": "closed loop (ibvs sim --lockstep + ibvs run), camera 25 Hz 640x480",
        "real_time_factor": round(result.rtf(), 2),
        # while the companion servos (the closed loop proper, no take-off commands)
        "real_time_factor_servo": (round(result.servo_rtf(), 2)
                                   if result.servo_rtf() is not None else None),
        "sim_s": round(result.loop_sim_s, 2),
        "wall_s": round(result.loop_wall_s, 2),
        "wall_s_with_startup": round(result.wall_s, 2),
        "target_real_time_factor": 10.0,
        "flight_ok": result.ok,
        "failure": result.failure,
    }


if __name__ == "__main__":  # pragma: no cover - manual use
    print(bench_closed_loop())
