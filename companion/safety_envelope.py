"""The safe envelope of the companion's configuration (pure: a config in, violations out).

The schemas (`companion.config`, `companion.service.config`) refuse what cannot work at all
(a negative gain, a tilt of 90 degrees). This table refuses what works but can hurt: values a
typo or a copied config from another vehicle can produce, with which the companion would
still fly, only dangerously (a loop ten times too stiff, a failsafe that waits five seconds,
an intrinsic calibration from another lens). Leaving the envelope is possible, but only by
naming each key in `[service] envelope_overrides`; the companion logs every override in
effect when it loads the config.

Each bound says why it is there. docs/SAFETY.md restates the table for users.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Bound:
    """A closed interval [lo, hi] for one config value (None: unbounded on that side)."""

    lo: float | None
    hi: float | None
    why: str

    def contains(self, value: float) -> bool:
        return (self.lo is None or value >= self.lo) and (self.hi is None or value <= self.hi)

    def describe(self) -> str:
        if self.lo is None:
            return f"<= {self.hi:g}"
        if self.hi is None:
            return f">= {self.lo:g}"
        return f"{self.lo:g}..{self.hi:g}"


# Dotted config keys -> bound. Ratios (camera.*_ratio) are derived below from the intrinsics.
ENVELOPE: dict[str, Bound] = {
    # The law's gains: the tuned set is k 0.9, sigma 0.03, c 3, lambda 0.05; the paper's
    # 0.005/0.005/0.1/0.5. Beyond these the loop outruns the autopilot's attitude loop.
    "gains.k": Bound(1e-4, 5.0, "velocity-reference gain beyond 5 1/s outruns the attitude loop"),
    "gains.sigma": Bound(1e-4, 1.0, "image stiffness beyond 1 drives the tilt into saturation"),
    "gains.c": Bound(1e-3, 20.0, "velocity-error gain beyond 20 1/s amplifies image noise"),
    "gains.lambda": Bound(0.0, 2.0, "faster adaptation winds rhohat up within a second"),
    "estimator.dhat0_m": Bound(0.3, 30.0, "an initial depth guess outside 0.3..30 m"),
    "estimator.rhohat0": Bound(0.05, 20.0, "an initial gain estimate outside 0.05..20"),
    "estimator.rhohat_max": Bound(None, 50.0, "rhohat above 50 scales the loop gain fifty-fold"),
    # Attitude and thrust limits the companion commands within.
    "limits.max_tilt_deg": Bound(5.0, 35.0, "tilts over 35 degrees lose the pattern from view "
                                 "and most of the vertical thrust"),
    "limits.min_thrust": Bound(0.02, 0.5, "below 0.02 the vehicle free-falls; above 0.5 it "
                               "cannot descend"),
    "limits.max_thrust": Bound(0.3, 0.95, "the top 5 % of throttle leaves the autopilot no "
                               "attitude authority"),
    "limits.max_tilt_rate_deg_s": Bound(10.0, 360.0, "tilt-rate limit outside 10..360 deg/s"),
    "limits.max_thrust_rate_per_s": Bound(0.1, 5.0, "thrust-rate limit outside 0.1..5 per s"),
    # Failsafe timing: how long a silent input may stay silent before the companion acts.
    "service.heartbeat_timeout_s": Bound(0.5, 5.0, "a lost autopilot noticed after more than 5 s"),
    "service.attitude_timeout_s": Bound(0.05, 1.0, "stale attitude flown for more than 1 s"),
    "service.targets_lost_timeout_s": Bound(0.05, 2.0, "lost targets flown blind for more "
                                            "than 2 s"),
    "service.frame_timeout_s": Bound(0.05, 2.0, "a dead camera's last frame flown for more "
                                     "than 2 s"),
    "service.failsafe_hover_s": Bound(0.0, 10.0, "a failsafe hover longer than 10 s before "
                                      "the autopilot takes over"),
    "service.q_min_eigenvalue": Bound(1e-5, None, "a singular target geometry accepted as "
                                      "servoable"),
    # The runtime envelope (docs/SAFETY.md 12): the defaults, 1 m and 2.5 m/s, stop a
    # flight-away within 2 m; beyond these a flight-away is caught metres up, at full speed.
    "service.max_height_above_engagement_m": Bound(None, 5.0, "a flight-away climbs more "
                                                   "than 5 m before the envelope trips"),
    "service.max_climb_rate_m_s": Bound(None, 4.0, "a climb faster than 4 m/s flown on"),
    "service.max_descent_rate_m_s": Bound(None, 4.0, "a descent faster than 4 m/s flown on"),
    # The vehicle model the companion's thrust mapping assumes.
    "vehicle.hover_thrust": Bound(0.1, 0.8, "a hover thrust outside 0.1..0.8 is another vehicle"),
    "vehicle.mass_kg": Bound(0.05, 30.0, "a mass outside 0.05..30 kg"),
    # The camera: a calibration of another lens or resolution misplaces every ray.
    "camera.rate_hz": Bound(5.0, 240.0, "a camera rate outside 5..240 Hz"),
    "camera.latency_ms": Bound(0.0, 250.0, "a camera latency over 250 ms"),
    "camera.fx_ratio": Bound(0.1, 5.0, "fx_px / width_px outside 0.1..5: not this resolution's "
                             "focal length"),
    "camera.fy_over_fx": Bound(0.8, 1.25, "fy_px / fx_px outside 0.8..1.25: not square pixels"),
    "camera.cx_ratio": Bound(0.3, 0.7, "cx_px outside the middle 40 % of the width"),
    "camera.cy_ratio": Bound(0.3, 0.7, "cy_px outside the middle 40 % of the height"),
    "camera.distortion_max_abs": Bound(0.0, 5.0, "a distortion coefficient over 5 in size"),
}


@dataclass(frozen=True)
class Violation:
    key: str
    value: float
    bound: Bound

    def describe(self) -> str:
        return (f"{self.key} = {self.value:g} is outside the safe envelope "
                f"({self.bound.describe()}: {self.bound.why})")


def _values(cfg: Any) -> dict[str, float]:
    """The enveloped values of a CompanionConfig-like object, by dotted key."""
    cam = cfg.camera
    values = {
        "gains.k": cfg.gains.k, "gains.sigma": cfg.gains.sigma, "gains.c": cfg.gains.c,
        "gains.lambda": cfg.gains.lambda_,
        "estimator.dhat0_m": cfg.estimator.dhat0_m, "estimator.rhohat0": cfg.estimator.rhohat0,
        "estimator.rhohat_max": cfg.estimator.rhohat_max,
        "vehicle.hover_thrust": cfg.vehicle.hover_thrust, "vehicle.mass_kg": cfg.vehicle.mass_kg,
        "camera.rate_hz": cam.rate_hz, "camera.latency_ms": cam.latency_ms,
        "camera.fx_ratio": cam.fx_px / cam.width_px, "camera.fy_over_fx": cam.fy_px / cam.fx_px,
        "camera.cx_ratio": cam.cx_px / cam.width_px, "camera.cy_ratio": cam.cy_px / cam.height_px,
        "camera.distortion_max_abs": max((abs(d) for d in cam.distortion), default=0.0),
    }
    for key in ("max_tilt_deg", "min_thrust", "max_thrust", "max_tilt_rate_deg_s",
                "max_thrust_rate_per_s"):
        values[f"limits.{key}"] = getattr(cfg.limits, key)
    for key in ("heartbeat_timeout_s", "attitude_timeout_s", "targets_lost_timeout_s",
                "frame_timeout_s", "failsafe_hover_s", "q_min_eigenvalue",
                "max_height_above_engagement_m", "max_climb_rate_m_s", "max_descent_rate_m_s"):
        values[f"service.{key}"] = getattr(cfg.service, key)
    return {k: float(v) for k, v in values.items()}


def violations(cfg: Any) -> list[Violation]:
    """Every enveloped value of `cfg` outside its bound, in ENVELOPE order."""
    values = _values(cfg)
    return [Violation(key, values[key], bound) for key, bound in ENVELOPE.items()
            if not bound.contains(values[key])]


def unknown_overrides(overrides: Iterable[str]) -> list[str]:
    """Override names that are not keys of the envelope (typos, or nothing to override)."""
    return [name for name in overrides if name not in ENVELOPE]


def refused(cfg: Any, overrides: Iterable[str]) -> list[Violation]:
    """The violations not covered by an override: the config must not fly with these."""
    allowed = set(overrides)
    return [v for v in violations(cfg) if v.key not in allowed]
