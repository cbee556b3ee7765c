"""3x3 linear algebra for the hot path.

At 3x3, numpy's LAPACK-backed `np.linalg.solve` spends ~5 us in call overhead for ~30
floating-point operations; the control step solves such systems at the camera rate under a
50 us budget, so the closed form (adjugate over determinant) on Python floats is used instead
(~1.2 us). It also checks its input for free: a NaN or infinity anywhere makes the determinant
or the result non-finite.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.errors import CoreError, NonFiniteInput


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors; numpy's general np.cross costs ~15 us a call, this ~2 us."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def solve3(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with M x = b for a 3x3 M. Raises NonFiniteInput / CoreError instead of returning NaN."""
    (a, bb, c), (d, e, f), (g, h, i) = M.tolist()
    x, y, z = b.tolist()
    A = e * i - f * h
    B = f * g - d * i
    C = d * h - e * g
    det = a * A + bb * B + c * C
    if not math.isfinite(det):
        raise NonFiniteInput(f"matrix is not finite: {M.tolist()}")
    if det == 0.0:
        raise CoreError(f"matrix is singular: {M.tolist()}")
    D = c * h - bb * i
    E = a * i - c * g
    F = bb * g - a * h
    G = bb * f - c * e
    H = c * d - a * f
    I = a * e - bb * d
    s = 1.0 / det
    out = ((A * x + D * y + G * z) * s, (B * x + E * y + H * z) * s, (C * x + F * y + I * z) * s)
    if not math.isfinite(out[0] + out[1] + out[2]):
        raise NonFiniteInput(f"right-hand side is not finite: {b.tolist()}")
    return np.array(out)
