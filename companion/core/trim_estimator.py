"""Two accelerometer estimates the servo's thrust corrections rest on (pure).

Samples are HIGHRES_IMU specific forces in the body frame (FRD, m/s^2), on the autopilot
clock (s). `down_body` is gravity's direction in the body frame, R^T e3 (R body->NED).

Accelerometer bias, on the ground. Resting with the motors off, the specific force is
exactly -g R^T e3, so what differs from it is the accelerometer's bias; it is removed from
the flight samples. Otherwise a 0.02 m/s^2 z bias (a typical turn-on bias) would bias the
hover estimate by 0.2 %, a constant force error the law cannot reject.

Trim, in flight (an extension beyond the paper): the thrust axis's tilt against the body z
axis (motor mounting, CG offset). In steady flight the rotor drag vanishes, so what the
accelerometer measures sideways in the body frame is that tilt (whatever attitude the law
holds); it is low-passed, skipping samples while the image shows motion, and bounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.hover_estimator import GRAVITY

MAX_BIAS_SAMPLE_M_S2 = 1.0  # a larger deviation is a bump or a hand on the vehicle, no bias
BIAS_AVERAGE_SAMPLES = 1000  # a running mean up to this many samples, then a slow average
MAX_TRIM_SAMPLE_GAP_S = 0.5  # a longer gap between samples restarts the trim's low-pass


@dataclass(frozen=True)
class AccelBias:
    """The accelerometer's bias (body frame, m/s^2) and how many samples measured it."""

    z: float = 0.0
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    samples: int = 0


def calibrate_on_ground(bias: AccelBias, f_z: float, f_xy: np.ndarray | None,
                        down_body: np.ndarray) -> AccelBias:
    """One sample resting on the ground, disarmed: the bias is f + g R^T e3."""
    if not math.isfinite(f_z):
        return bias
    sample_z = f_z + GRAVITY * float(down_body[2])
    if abs(sample_z) >= MAX_BIAS_SAMPLE_M_S2:
        return bias
    samples = bias.samples + 1
    n = min(samples, BIAS_AVERAGE_SAMPLES)
    z = bias.z + (sample_z - bias.z) / n
    xy = bias.xy
    if f_xy is not None and np.all(np.isfinite(f_xy)):
        sample_xy = f_xy + GRAVITY * down_body[:2]
        xy = bias.xy + (sample_xy - bias.xy) / n
    return AccelBias(z=z, xy=xy, samples=samples)


@dataclass(frozen=True)
class TrimParams:
    time_constant_s: float = 5.0  # of the low-pass
    max_m_s2: float = 0.3  # the trim is bounded to this horizontal specific force
    max_flow_per_s: float = 0.05  # samples while |W| is larger are skipped


@dataclass(frozen=True)
class TrimEstimate:
    """Body-frame horizontal specific force of the thrust axis in steady flight, m/s^2."""

    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    t_s: float | None = None  # the previous sample's time


def update_trim(est: TrimEstimate, params: TrimParams, t_s: float, f_xy: np.ndarray,
                W_body: np.ndarray | None) -> TrimEstimate:
    """One bias-corrected sample (body x, y) with the latest frame's W (body, 1/s; None when
    there is none). Every sample advances the time; only steady ones move the estimate."""
    prev_t = est.t_s
    if (prev_t is None or not 0.0 < t_s - prev_t < MAX_TRIM_SAMPLE_GAP_S or W_body is None
            or float(np.linalg.norm(W_body)) > params.max_flow_per_s
            or not np.all(np.isfinite(f_xy))):
        return TrimEstimate(xy=est.xy, t_s=t_s)
    alpha = 1.0 - math.exp(-(t_s - prev_t) / params.time_constant_s)
    trim = est.xy + alpha * (f_xy - est.xy)
    norm = float(np.linalg.norm(trim))
    if norm > params.max_m_s2:
        trim *= params.max_m_s2 / norm
    return TrimEstimate(xy=trim, t_s=t_s)
