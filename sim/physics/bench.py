"""Timing of the physics + inner loop (printed by `ibvs bench`; never pass/fail)."""

from __future__ import annotations

import time

import numpy as np

from sim.physics.quad import SimulatedQuad


def bench_physics(seconds_simulated: float = 5.0, seed: int = 0, verbose: bool = True) -> dict:
    """Measure the cost of one physics step alone and with the flight controller.

    Returns microseconds per step (JSBSim + motor/drag model; plus the controller and the
    ground-truth snapshot) and the resulting real-time factor of the physics alone.
    """
    quad = SimulatedQuad(rng=np.random.default_rng(seed))
    n = int(round(seconds_simulated / quad.dt_s))
    quad.fc.position_setpoint((2.0, 1.5, -3.0), 0.0)
    quad.run(n // 4)  # take off first, so the timed part is in flight

    t0 = time.perf_counter()
    quad.run(n)
    closed_us = (time.perf_counter() - t0) / n * 1e6

    body = quad.body
    u = np.full(4, body.true_hover_thrust())
    t0 = time.perf_counter()
    for _ in range(n):
        body.step(u)
    physics_us = (time.perf_counter() - t0) / n * 1e6

    t0 = time.perf_counter()
    for _ in range(n // 10):
        body.imu()
    imu_us = (time.perf_counter() - t0) / max(1, n // 10) * 1e6

    result = {
        "physics_hz": 1.0 / quad.dt_s,
        "physics_step_us": physics_us,
        "physics_plus_control_step_us": closed_us,
        "imu_sample_us": imu_us,
        "realtime_factor_physics_control": 1e6 * quad.dt_s / closed_us,
    }
    if verbose:
        print(
            f"physics: {physics_us:.1f} us/step (JSBSim + motors), "
            f"{closed_us:.1f} us/step with the flight controller at "
            f"{result['physics_hz']:.0f} Hz -> {result['realtime_factor_physics_control']:.0f}x "
            f"real time; IMU sample {imu_us:.1f} us"
        )
    return result


if __name__ == "__main__":  # pragma: no cover
    bench_physics()
