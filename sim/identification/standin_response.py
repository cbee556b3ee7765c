"""The stand-in's own step responses, flown offline (no MAVLink, no clock): what its
calibrated inner loops and motors give for the experiments the recorder flies against a real
SITL, fitted with the same `fitting.fit_step` (docs/STANDIN.md).

It flies `sim.physics.quad.SimulatedQuad` (the true physics under the stand-in's flight
controller) from a hover at 3 m, setting the target every physics step as the autopilot's
mode drivers do, and samples at 100 Hz as the recorder's streams do.
"""

from __future__ import annotations

import math

import numpy as np

from sim.config import SimConfig, calibrated
from sim.flight.attitude import quat_from_euler
from sim.identification.fitting import StepFit, fit_step
from sim.physics.quad import SimulatedQuad

SAMPLE_EVERY_S = 0.01


def _quad(cfg: SimConfig) -> SimulatedQuad:
    # the stand-in as it stands in for the SITL: the autopilot's loops and its airframe
    cfg = calibrated(cfg.model_copy(update={
        "physics": cfg.physics.model_copy(update={"airframe": "sitl"})}))
    # No IMU noise, vibration, gusts or trim: the responses alone (the recorder averages
    # over several steps for the same reason).
    quiet = cfg.physics.model_copy(update={
        "accel_noise_std_m_s2": 0.0, "accel_vibration_std_m_s2": 0.0,
        "accel_turn_on_bias_std_m_s2": 0.0, "gust_std_m_s": 0.0, "trim_bias_m_s2": [0.0, 0.0]})
    return SimulatedQuad(cfg.vehicle, quiet, cfg.flight_control, cfg.limits,
                         rng=np.random.default_rng(0), spawn_ned=(0.0, 0.0, -3.0))


def _fly(quad: SimulatedQuad, seconds: float, q, thrust: float, column, out: list) -> None:
    every = max(1, round(SAMPLE_EVERY_S / quad.dt_s))
    for i in range(int(round(seconds / quad.dt_s))):
        quad.fc.attitude_setpoint(q, thrust)
        truth = quad.step()
        if i % every == 0:
            out.append((quad.t_s, column(truth)))


def attitude_step_trace(cfg: SimConfig, amplitude_deg: float = 10.0,
                        axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(t from the step, fraction of the step) of a roll (axis 0) or pitch (1) step."""
    t, y, t_step = _attitude_samples(cfg, amplitude_deg, axis)
    y0 = float(np.mean(y[t < t_step]))
    return t - t_step, (y - y0) / (math.radians(amplitude_deg) - y0)


def attitude_step(cfg: SimConfig, amplitude_deg: float = 10.0, axis: int = 0) -> StepFit:
    """A roll (axis 0) or pitch (1) step from level hover, fitted on the true angle."""
    t, y, t_step = _attitude_samples(cfg, amplitude_deg, axis)
    return fit_step(t, y, t_step)


def _attitude_samples(cfg: SimConfig, amplitude_deg: float,
                      axis: int) -> tuple[np.ndarray, np.ndarray, float]:
    quad = _quad(cfg)
    hover = quad.true_hover_thrust()
    level = (1.0, 0.0, 0.0, 0.0)
    samples: list[tuple[float, float]] = []

    def angle(truth) -> float:
        w, x, y, z = (float(v) for v in truth.quat_wxyz)
        if axis == 0:
            return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        return math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))

    _fly(quad, 1.0, level, hover, angle, samples)
    t_step = quad.t_s
    angles = [0.0, 0.0, 0.0]
    angles[axis] = math.radians(amplitude_deg)
    tilted = quat_from_euler(*angles)
    _fly(quad, 1.5, tilted, hover / math.cos(math.radians(amplitude_deg)), angle, samples)
    t, y = np.array(samples).T
    keep = t >= t_step - 0.3
    return t[keep], y[keep], t_step


def thrust_step(cfg: SimConfig, thrust: float) -> StepFit:
    """A level thrust step from hover, fitted on the IMU's specific force along body -z
    (noise-free: the true acceleration, as HIGHRES_IMU's mean)."""
    quad = _quad(cfg)
    hover = quad.true_hover_thrust()
    level = (1.0, 0.0, 0.0, 0.0)
    samples: list[tuple[float, float]] = []

    def force(_truth) -> float:
        return -float(quad.body.imu().accel_body[2])

    _fly(quad, 1.0, level, hover, force, samples)
    t_step = quad.t_s
    _fly(quad, 0.3, level, thrust, force, samples)
    t, y = np.array(samples).T
    keep = t >= t_step - 0.3
    return fit_step(t[keep], y[keep], t_step)
