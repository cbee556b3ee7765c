"""Typed errors of the pure core. Each says what is wrong in words; none is ever a NaN."""

from __future__ import annotations

import numpy as np


class CoreError(ValueError):
    """Base of every error the pure control core raises on bad or degenerate input."""


class NonFiniteInput(CoreError):
    """An input contains NaN or infinity."""


class DegenerateTargets(CoreError):
    """Too few targets, or targets collinear: Q is not positive definite."""


class TargetAboveHorizon(CoreError):
    """A target ray is on or above the horizon (cos(alpha) <= 0): it cannot be on the floor."""


class InvalidDepth(CoreError):
    """The depth estimate is not positive (the law is defined only for d, dhat > 0)."""


class CameraModelError(CoreError):
    """A camera model is malformed or was asked for something it cannot do."""


def require_finite(name: str, *arrays) -> None:
    """Raise NonFiniteInput unless every element of every array is finite."""
    for a in arrays:
        if not np.isfinite(a).all():
            raise NonFiniteInput(f"{name} is not finite: {a!r}")
