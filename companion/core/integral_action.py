"""Integral action on the image error: constant disturbances leave no steady offset.

An extension beyond the paper (docs/SHAPING.md 5). The paper's law has no integral: a
constant force it does not model (wind drag, a trim error, a mass error the hover estimate
has not caught) moves the equilibrium to where sigma Q delta - c eps balances it, a steady
offset of a few centimetres per 0.1 m/s^2. The servo integrates the tracking error in the
inertial frame, z_A' = R delta, and adds k_I Q0^-1 R^T z_A to U (the same sign as the law's
own sigma Q delta). About the goal each
eigen-direction of Q0 (eigenvalue l) then obeys, with e the error along it and g the loop's
input gain (companion/core/tuning.py's model, one order higher):

    e''' + g (k + c) e'' + g (sigma l^2 + c k) e' + g k_I e = 0

(the Q0^-1 makes it independent of l, as the modified law's own terms are), stable for
k_I < g (k + c)(sigma l^2 + c k). Anti-wind-up: no integration while the command sits on a
limit, and the correction's size is bounded (`limit`, in U's units, 1/s^2: an acceleration
over the height).

Frames: delta in the body frame, R body -> NED, z_A inertial (s); pure functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.errors import CoreError


@dataclass(frozen=True)
class IntegralParams:
    gain: float  # k_I, 1/s^3 in U's units per unit of integrated error
    limit: float  # the largest |k_I Q0^-1 R^T z_A|, 1/s^2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise CoreError(f"integral gain must be positive and finite, got {self.gain!r}")
        if not (math.isfinite(self.limit) and self.limit > 0):
            raise CoreError(f"integral limit must be positive and finite, got {self.limit!r}")


def correction(params: IntegralParams, z_A: np.ndarray, R: np.ndarray, Q0_inv: np.ndarray
               ) -> np.ndarray:
    """k_I Q0^-1 R^T z_A: what the law adds to U (body frame)."""
    return params.gain * (Q0_inv @ (R.T @ z_A))


def integrate(params: IntegralParams, z_A: np.ndarray, delta_body: np.ndarray, R: np.ndarray,
              Q0_inv: np.ndarray, dt: float) -> np.ndarray:
    """z_A advanced by dt with delta held, then scaled back onto the bound if its
    correction would exceed it."""
    z = z_A + (R @ delta_body) * dt
    size = float(np.linalg.norm(correction(params, z, R, Q0_inv)))
    if size > params.limit:
        z = z * (params.limit / size)
    return z
