"""The laws linearised about the goal: per-direction natural frequency, damping, settling.

Near the goal (delta, W small, Omega ~ 0, Q ~ Q0) each eigen-direction of Q0, with eigenvalue
l, decouples into a second-order system in e = delta along that direction:

    modified law:  e'' + g (k + c) e' + g (sigma l^2 + c k) e = 0
    Theorem 4.1:   e'' + g (k l + c) e' + g (sigma l^2 + c k l) e = 0

where g = a rhohat = (dhat/d) rhohat is the loop's input gain (1 when the depth estimate is
right and rhohat = 1). Derivation: delta' = -Q W, so W = -e'/l; W' = g U; substitute U and eps.
Rotor drag D (1/s) adds D to the damping coefficient, since it enters W' as -D W.

This is what docs/GAINS.md uses to derive the flight gains, and what explains the paper's
own run (tests/core/test_tuning.py checks it against `ibvs paper`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.law import Gains


@dataclass(frozen=True)
class AxisResponse:
    eigenvalue: float  # l, the eigenvalue of Q0 along this direction
    natural_frequency: float  # omega_n, rad/s
    damping_ratio: float  # zeta
    poles: tuple[complex, complex]
    overshoot_percent: float  # step-response overshoot of the second-order system
    settling_time_5pct_s: float  # from the slowest pole's envelope, 3 / |Re p|


def axis_response(gains: Gains, eigenvalue: float, input_gain: float = 1.0, drag_per_s: float = 0.0) -> AxisResponse:
    l, g = eigenvalue, input_gain
    if gains.law == "modified":
        damping = g * (gains.k + gains.c) + drag_per_s
        stiffness = g * (gains.sigma * l * l + gains.c * gains.k)
    else:
        damping = g * (gains.k * l + gains.c) + drag_per_s
        stiffness = g * (gains.sigma * l * l + gains.c * gains.k * l)
    wn = math.sqrt(stiffness)
    zeta = damping / (2.0 * wn)
    roots = np.roots([1.0, damping, stiffness])
    p1, p2 = (complex(r) for r in roots)
    if zeta < 1.0:
        overshoot = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))
    else:
        overshoot = 0.0
    slowest = min(abs(p1.real), abs(p2.real))
    return AxisResponse(l, wn, zeta, (p1, p2), overshoot, 3.0 / slowest)


def goal_response(gains: Gains, Q0: np.ndarray, input_gain: float = 1.0, drag_per_s: float = 0.0) -> list[AxisResponse]:
    """One response per eigen-direction of Q0, smallest eigenvalue (the depth) first."""
    return [axis_response(gains, float(l), input_gain, drag_per_s) for l in np.linalg.eigvalsh(Q0)]
