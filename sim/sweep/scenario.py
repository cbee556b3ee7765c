"""The randomized scenario of one Monte Carlo flight: a pure function of its seed.

Flight K of a campaign draws everything from `numpy.random.default_rng([SCENARIO_STREAM, K])`
(a stream of its own, so the draws never share numbers with the stand-in's and the
companion's generators, which are seeded with K too). `ibvs demo --seed K --randomize`
calls the same functions, so it flies exactly the campaign's flight K.

What is drawn (ranges in `Ranges`; docs/SWEEP.md "What is randomized, and how"):
- the start (where the companion engages): depth uniform in [2, 4] m, horizontal position
  uniform in a disc about the pattern centre, redrawn until every disc of the pattern lies
  inside the image with a margin, as the camera model sees it from the level start pose;
- dhat(0): log-uniform in [d/4, 4 d], d the start depth (`[estimator] dhat0_m`);
- the true mass against the mass the hover thrust assumes (`[physics] mass_scale`): uniform
  in [0.85, 1.15], a hover-thrust error of +-15 %;
- the camera's image noise (grey levels: `[frames] noise_std` of the ideal camera, the
  realistic camera's `[camera_realism] shot_noise_dn`) and the Gauss-Markov gusts'
  standard deviation (`[physics] gust_std_m_s`), uniform in their ranges.

Optional knobs (`ibvs sweep --centroid-noise/--latency/--wind`, sim/sweep/knobs.py), off
unless given: the companion's centroid noise (`[vision] centroid_noise_px`) and the camera
latency (`[camera] latency_ms`), uniform in their ranges, each from a sub-stream of its own,
`default_rng([SCENARIO_STREAM, K, <the knob's stream>])`, so that giving a knob changes no
other draw; a constant wind (`[physics] wind_ned_m_s`) is not drawn.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

# Domain separation of the scenario's generator from every other consumer of the seed.
SCENARIO_STREAM = 0x5EED_5CE7
# The optional knobs' sub-streams (the third word of their generator's seed).
CENTROID_NOISE_STREAM = 1
LATENCY_STREAM = 2
MAX_START_DRAWS = 1000  # rejection sampling of the start: bounded


@dataclass(frozen=True)
class Ranges:
    """Bounds of every randomized quantity (closed intervals)."""

    depth_m: tuple[float, float] = (2.0, 4.0)
    horizontal_radius_m: float = 3.5  # the start's distance from the pattern centre, at most
    visibility_margin_px: float = 20.0  # every disc outline this far inside the image
    dhat0_over_d: tuple[float, float] = (0.25, 4.0)  # log-uniform
    mass_scale: tuple[float, float] = (0.85, 1.15)
    noise_std: tuple[float, float] = (0.5, 4.0)  # grey levels (default config: 2)
    gust_std_m_s: tuple[float, float] = (0.0, 0.25)
    # Optional knobs, None: not drawn (the flight keeps the config's value)
    centroid_noise_px: tuple[float, float] | None = None  # default config: 0
    latency_ms: tuple[float, float] | None = None  # default config: 40
    wind_ned_m_s: tuple[float, float, float] | None = None  # constant, not drawn

    def __post_init__(self) -> None:
        pairs = {"depth_m": self.depth_m, "dhat0_over_d": self.dhat0_over_d,
                 "mass_scale": self.mass_scale, "noise_std": self.noise_std,
                 "gust_std_m_s": self.gust_std_m_s}
        pairs.update({name: pair for name, pair in (("centroid_noise_px", self.centroid_noise_px),
                                                    ("latency_ms", self.latency_ms))
                      if pair is not None})
        for name, (lo, hi) in pairs.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"Ranges.{name}: need 0 <= low <= high, got ({lo}, {hi})")
        if self.depth_m[0] <= 0 or self.dhat0_over_d[0] <= 0 or self.mass_scale[0] <= 0:
            raise ValueError("Ranges: depth, dhat0/d and mass scale must be positive")
        if not (self.horizontal_radius_m >= 0 and self.visibility_margin_px >= 0):
            raise ValueError("Ranges: horizontal radius and margin must be >= 0")
        wind = self.wind_ned_m_s
        if wind is not None and not (len(wind) == 3 and all(math.isfinite(v) for v in wind)):
            raise ValueError(f"Ranges.wind_ned_m_s: need 3 finite numbers (N, E, D), got {wind}")


DEFAULT_RANGES = Ranges()


@dataclass(frozen=True)
class Scenario:
    """The draws of one flight (SI units; NED with the floor at z = 0)."""

    seed: int
    start_ned_m: tuple[float, float, float]
    dhat0_m: float
    mass_scale: float
    noise_std: float
    gust_std_m_s: float
    start_draws: int  # how many start positions were drawn before one saw every disc
    min_margin_px: float  # the smallest distance of a disc outline to the image border
    # the optional knobs (None: not given, the config's value flies)
    centroid_noise_px: float | None = None
    latency_ms: float | None = None
    wind_ned_m_s: tuple[float, float, float] | None = None

    @property
    def depth_m(self) -> float:
        return -self.start_ned_m[2]

    def tables(self) -> dict[str, dict]:
        """The config overrides that put this scenario into a flight (FlightSpec.tables)."""
        tables: dict[str, dict] = {
            "estimator": {"dhat0_m": self.dhat0_m},
            "physics": {"mass_scale": self.mass_scale, "gust_std_m_s": self.gust_std_m_s},
            # grey levels of sensor noise: the ideal camera's, and the realistic camera's shot
            # noise at mid-grey (docs/CAMERA.md)
            "frames": {"noise_std": self.noise_std},
            "camera_realism": {"shot_noise_dn": self.noise_std},
        }
        if self.wind_ned_m_s is not None:
            tables["physics"]["wind_ned_m_s"] = list(self.wind_ned_m_s)
        if self.latency_ms is not None:
            tables["camera"] = {"latency_ms": self.latency_ms}
        if self.centroid_noise_px is not None:
            tables["vision"] = {"centroid_noise_px": self.centroid_noise_px}
        return tables

    def to_dict(self) -> dict:
        d = asdict(self)
        d["start_ned_m"] = list(self.start_ned_m)
        if self.wind_ned_m_s is not None:
            d["wind_ned_m_s"] = list(self.wind_ned_m_s)
        return d


@lru_cache(maxsize=4)
def _control_config(path: str):
    from companion.config import ControlConfig, load

    return load(ControlConfig, path)


def default_control_config():
    """The companion's default pattern and camera (configs/companion_default.toml)."""
    from companion.config import CONFIG_DIR

    return _control_config(str(Path(CONFIG_DIR) / "companion_default.toml"))


def image_margin_px(start_ned_m, control=None, yaw_rad: float = 0.0) -> float:
    """Smallest distance (px) of any disc's projected outline to the image border, seen from
    `start_ned_m` in level flight with heading `yaw_rad`; negative or -inf when a disc is
    (partly) outside the image."""
    from companion.core.camera_model import CameraModel
    from companion.core.disc_projection import project_targets

    control = control or default_control_config()
    camera = CameraModel.from_config(control.camera)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    margin = math.inf
    for disc in project_targets(camera, control.targets, np.asarray(start_ned_m, float), R):
        if not disc.fully_visible or len(disc.outline_px) == 0:
            return -math.inf
        px = disc.outline_px
        margin = min(margin, float(px[:, 0].min()), float(px[:, 1].min()),
                     float(camera.width - 1 - px[:, 0].max()),
                     float(camera.height - 1 - px[:, 1].max()))
    return margin


def draw_scenario(seed: int, ranges: Ranges = Ranges(), control=None) -> Scenario:
    """Flight `seed`'s scenario: the same seed always gives the same draws."""
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"the scenario seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng([SCENARIO_STREAM, seed])
    start = None
    margin = -math.inf
    draws = 0
    while start is None and draws < MAX_START_DRAWS:
        draws += 1
        depth = rng.uniform(*ranges.depth_m)
        # uniform over the disc: radius ~ sqrt(u)
        r = ranges.horizontal_radius_m * math.sqrt(rng.uniform())
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        candidate = (r * math.cos(bearing), r * math.sin(bearing), -depth)
        margin = image_margin_px(candidate, control)
        if margin >= ranges.visibility_margin_px:
            start = candidate
    if start is None:
        raise ValueError(f"no start within the ranges sees every disc with a "
                         f"{ranges.visibility_margin_px:g} px margin ({MAX_START_DRAWS} draws)")
    lo, hi = ranges.dhat0_over_d
    ratio = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    return Scenario(
        seed=seed,
        start_ned_m=tuple(round(v, 4) for v in start),
        dhat0_m=round(ratio * depth, 4),
        mass_scale=round(rng.uniform(*ranges.mass_scale), 4),
        noise_std=round(rng.uniform(*ranges.noise_std), 3),
        gust_std_m_s=round(rng.uniform(*ranges.gust_std_m_s), 4),
        start_draws=draws,
        min_margin_px=round(margin, 2),
        centroid_noise_px=_knob_draw(seed, CENTROID_NOISE_STREAM, ranges.centroid_noise_px, 4),
        latency_ms=_knob_draw(seed, LATENCY_STREAM, ranges.latency_ms, 2),
        wind_ned_m_s=None if ranges.wind_ned_m_s is None else tuple(
            float(v) for v in ranges.wind_ned_m_s),
    )


def _knob_draw(seed: int, stream: int, bounds: tuple[float, float] | None,
               digits: int) -> float | None:
    """An optional knob's value: uniform in `bounds` from its own sub-stream (None: off)."""
    if bounds is None:
        return None
    rng = np.random.default_rng([SCENARIO_STREAM, seed, stream])
    return round(float(rng.uniform(*bounds)), digits)


def randomized_spec(spec, ranges: Ranges = Ranges()):
    """`spec` (a sim.demo.flight.FlightSpec) flying the scenario drawn from its own seed.

    The scenario's tables are merged under the spec's own ones (an explicit override in
    `spec.tables` wins), and the start replaces the spec's start."""
    from dataclasses import replace

    scenario = draw_scenario(spec.seed, ranges)
    tables = {name: dict(values) for name, values in scenario.tables().items()}
    for name, values in spec.tables.items():
        tables[name] = {**tables.get(name, {}), **values}
    return replace(spec, start_ned_m=scenario.start_ned_m, tables=tables), scenario
