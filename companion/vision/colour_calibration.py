"""Colour ranges fitted from a target's pixels, and their margin to everything else in view.

Pure numbers: pixels in, ranges and margins out (no image, camera or file here; finding the
pixels in a frame is `companion.vision.colour_survey`). Shared by `ibvs calibrate-colours`,
which fits the ranges, and `ibvs check`, which measures the configured ones (docs/CAMERA.md
"Colour calibration").

Pixels are (N, 3) arrays of (hue in degrees 0-360, saturation 0-255, value 0-255), the
detector's HSV (`companion.vision.detector.ColourSpec`) with its hue in degrees. Hue is
circular: red sits on both sides of 0/360, so every hue difference is taken on the circle.

The fit (`fit_range`): the hue centre and half-width enclose the target's hues between two
quantiles of their deviation from the circular mean; `sat_min` and `val_min` are low
quantiles. The quantiles split `1 - coverage` in three equal parts (hue, sat, val), so the
range holds at least `coverage` of the pixels it was fitted on; then the margins
(`FitMargins`) widen it for what one set of frames does not show (noise in other frames, a
slightly different distance or angle, the detector's 1.4-degree hue steps).

The margin (`clearance`): how far the range's edges are from the pixels around it, after
leaving out the nearest 0.1 % of them (a few noisy pixels never make a blob): the nearest
remaining pixel's distance outside the hue edge and below `sat_min`, each measured in its
warning band (`Thresholds`), the larger of the two deciding which pixel is nearest. `assess` turns a target's margins into ok / warn / fail
with the reasons, the one judgement both commands print.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

HUE_PERIOD_DEG = 360.0
MAX_HUE_TOL_DEG = 90.0  # the largest tolerance `[vision.colours]` accepts (ColourOverride)
IGNORED_FRACTION = 0.001  # the nearest 0.1 % of the surrounding pixels are left out


class ColourFitError(ValueError):
    """The pixels do not make a colour range (too few, or hues all round the circle)."""


def hue_difference_deg(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Signed circular difference a - b in degrees, in [-180, 180)."""
    return (np.asarray(a, dtype=np.float64) - b + 180.0) % HUE_PERIOD_DEG - 180.0


@dataclass(frozen=True)
class ColourRange:
    """A target's segmentation range: hue centre +- tolerance (degrees), saturation and value
    minima (0-255); what `[vision.colours.<name>]` holds."""

    hue_deg: float
    hue_tol_deg: float
    sat_min: float
    val_min: float

    def contains(self, pixels: np.ndarray) -> np.ndarray:
        """Boolean per pixel: inside the range."""
        p = _as_pixels(pixels)
        return ((np.abs(hue_difference_deg(p[:, 0], self.hue_deg)) <= self.hue_tol_deg)
                & (p[:, 1] >= self.sat_min) & (p[:, 2] >= self.val_min))

    def rounded_out(self) -> ColourRange:
        """The range written to a config: hue to 0.1 degree, the tolerance grown to cover the
        centre's rounding, the minima rounded down to whole levels (never narrower)."""
        hue = round(self.hue_deg % HUE_PERIOD_DEG, 1) % HUE_PERIOD_DEG
        shift = abs(float(hue_difference_deg(hue, self.hue_deg)))
        tol = math.ceil((self.hue_tol_deg + shift) * 10.0 - 1e-9) / 10.0
        return ColourRange(hue, min(tol, MAX_HUE_TOL_DEG), float(math.floor(self.sat_min)),
                           float(math.floor(self.val_min)))


@dataclass(frozen=True)
class FitMargins:
    """How much wider than the fitted pixels a range is made, and why.

    hue_deg: 4 degrees, about three of the detector's hue steps (360/256 degrees), for frame
        to frame noise on the hue of saturated pixels and small changes in the light.
    sat, val: 20 levels below the low quantile: sensor noise (a few levels) on a pixel and the
        vignette's fall-off towards the image corners, where the target may be seen next.
    """

    hue_deg: float = 4.0
    sat: float = 20.0
    val: float = 20.0


@dataclass(frozen=True)
class FittedRange:
    """A fitted range, the pixels' own extent (before margins) and how many pixels it saw."""

    range: ColourRange
    spread_deg: float  # half-width of the pixels' hues between the quantiles (no margin)
    pixels: int


def _as_pixels(pixels: np.ndarray) -> np.ndarray:
    p = np.asarray(pixels, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ColourFitError(f"pixels must be an (N, 3) array of hue, sat, val, got {p.shape}")
    return p


def circular_mean_deg(hues: np.ndarray) -> tuple[float, float]:
    """(mean hue in degrees, resultant length 0..1: 1 = all hues equal)."""
    rad = np.radians(np.asarray(hues, dtype=np.float64))
    c, s = float(np.mean(np.cos(rad))), float(np.mean(np.sin(rad)))
    return math.degrees(math.atan2(s, c)) % HUE_PERIOD_DEG, math.hypot(c, s)


def _low_quantile(sorted_values: np.ndarray, fraction: float) -> float:
    """The value with at most `fraction` of the values strictly below it."""
    k = int(math.floor(fraction * len(sorted_values)))
    return float(sorted_values[min(k, len(sorted_values) - 1)])


def fit_range(pixels: np.ndarray, coverage: float = 0.99,
              margins: FitMargins | None = None, min_pixels: int = 5) -> FittedRange:
    """The range holding at least `coverage` of `pixels`, widened by `margins`."""
    margins = margins or FitMargins()
    if not 0.0 < coverage < 1.0:
        raise ColourFitError(f"coverage must be between 0 and 1, got {coverage}")
    p = _as_pixels(pixels)
    if len(p) < min_pixels:
        raise ColourFitError(f"{len(p)} pixels are too few to fit a colour (at least {min_pixels})")
    part = (1.0 - coverage) / 3.0  # left out by each of hue (both ends), sat and val
    mean, resultant = circular_mean_deg(p[:, 0])
    if resultant < 0.5:
        raise ColourFitError(
            f"the pixels' hues are spread all round the colour circle (resultant {resultant:.2f}): "
            "this is not one colour (a grey or mixed target?)")
    dev = np.sort(hue_difference_deg(p[:, 0], mean))
    lo, hi = _low_quantile(dev, part / 2), -_low_quantile(np.sort(-dev), part / 2)
    spread = (hi - lo) / 2.0 + 1e-7  # + float slack: the extreme pixels stay on the edge
    tol = spread + margins.hue_deg
    if tol > MAX_HUE_TOL_DEG:
        raise ColourFitError(
            f"the pixels' hues spread over {2 * spread:.0f} degrees: too wide for one colour range")
    centre = (mean + (lo + hi) / 2.0) % HUE_PERIOD_DEG
    sat_min = max(0.0, _low_quantile(np.sort(p[:, 1]), part) - margins.sat)
    val_min = max(0.0, _low_quantile(np.sort(p[:, 2]), part) - margins.val)
    return FittedRange(ColourRange(centre, tol, sat_min, val_min), spread, len(p))


def separate(fits: dict[str, FittedRange], min_gap_deg: float = 0.5) -> dict[str, ColourRange]:
    """The ranges with neighbours' hue margins trimmed so no two overlap (the detector refuses
    overlapping ranges, `colour_specs`): a pair too close shares the gap between their pixels'
    own extents in proportion to those extents. Raises ColourFitError naming the two targets
    when their pixels' hues themselves overlap (they cannot be told apart in this light)."""
    tols = {name: f.range.hue_tol_deg for name, f in fits.items()}
    names = list(fits)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            fa, fb = fits[a], fits[b]
            gap = abs(float(hue_difference_deg(fa.range.hue_deg, fb.range.hue_deg)))
            room = gap - min_gap_deg
            if tols[a] + tols[b] <= room:
                continue
            if fa.spread_deg + fb.spread_deg >= room:
                raise ColourFitError(
                    f"targets {a!r} and {b!r} look the same colour in this light (their hues "
                    f"are {gap:.0f} degrees apart and spread {fa.spread_deg:.0f}+"
                    f"{fb.spread_deg:.0f} degrees): they cannot be told apart")
            share = max(fa.spread_deg, 1e-6) / max(fa.spread_deg + fb.spread_deg, 2e-6)
            tols[a] = min(tols[a], room * share)
            tols[b] = min(tols[b], room * (1.0 - share))
    return {name: ColourRange(f.range.hue_deg, tols[name], f.range.sat_min, f.range.val_min)
            for name, f in fits.items()}


# ------------------------------------------------------------------------------ margins


@dataclass(frozen=True)
class Clearance:
    """How far a range's edge is from a set of surrounding pixels: the nearest of them after
    leaving out the nearest 0.1 %, its distance outside the hue edge and below `sat_min`
    (negative: within the range along that axis), and that distance in warning bands
    (`nearness` < 1: within `hue_band_deg` and `sat_band` of the range at once). inf: no
    pixel bright enough to matter."""

    pixels: int
    fraction_inside: float  # of the surrounding pixels, inside the range
    hue_gap_deg: float
    sat_gap: float
    nearness: float


def clearance(rng: ColourRange, pixels: np.ndarray, hue_band_deg: float = 8.0,
              sat_band: float = 30.0, ignored: float = IGNORED_FRACTION) -> Clearance:
    """The margin between `rng` and the surrounding `pixels` (module doc). A pixel's distance
    to the range is the larger of its hue and saturation distances outside the edges, each in
    its band, so a pixel just outside both edges (a corner) counts as near."""
    p = _as_pixels(pixels)
    n = len(p)
    hue_out = np.abs(hue_difference_deg(p[:, 0], rng.hue_deg)) - rng.hue_tol_deg
    sat_out = rng.sat_min - p[:, 1]
    bright = p[:, 2] >= rng.val_min
    inside = (hue_out <= 0) & (sat_out <= 0) & bright
    dist = np.maximum(hue_out / hue_band_deg, sat_out / sat_band)[bright]
    k = int(math.floor(ignored * n))
    if len(dist) <= k:
        return Clearance(n, float(np.count_nonzero(inside)) / max(n, 1), math.inf, math.inf,
                         math.inf)
    nearest = int(np.argpartition(dist, k)[k])
    i = int(np.flatnonzero(bright)[nearest])
    return Clearance(n, float(np.count_nonzero(inside)) / n, float(hue_out[i]),
                     float(sat_out[i]), float(dist[nearest]))


# ------------------------------------------------------------------------------ judgement


@dataclass(frozen=True)
class Thresholds:
    """Where a margin becomes a warning or a failure.

    hue_gap_deg, sat_gap: the warning bands. Surrounding pixels within 8 degrees of hue and
        30 levels of saturation of a range's edges at once are too close: a change of light
        from daylight to warm indoor lamps moves a saturated colour's hue by about 8 degrees
        and lifts a grey floor's saturation by more than 30 levels (docs/CAMERA.md "Colour
        calibration").
    floor_inside: more than 0.1 % of the floor inside a range is no longer noise: the
        detector segments floor as target.
    own_warn, own_fail: the fraction of a target's own pixels inside its range below which the
        detector's blob shrinks and its centroid biases (warn), or it breaks up and is lost.
    lookalike_inside: a blob elsewhere with this fraction of its pixels inside a range is a
        look-alike the detector can take for the target.
    """

    hue_gap_deg: float = 8.0
    sat_gap: float = 30.0
    floor_inside: float = IGNORED_FRACTION
    own_warn: float = 0.9
    own_fail: float = 0.5
    lookalike_inside: float = 0.05


@dataclass(frozen=True)
class Lookalike:
    """A blob in view that is not one of the targets, where it is, and its clearance."""

    x_px: float
    y_px: float
    area_px: int
    clearance: Clearance


@dataclass(frozen=True)
class TargetMargin:
    """One target's range against its own pixels, the floor and the other blobs in view."""

    name: str
    range: ColourRange
    own_inside: float  # fraction of the target's own pixels inside the range
    floor: Clearance
    lookalikes: tuple[Lookalike, ...] = field(default_factory=tuple)


def target_margin(name: str, rng: ColourRange, own: np.ndarray, floor: np.ndarray,
                  blobs: list[tuple[float, float, np.ndarray]],
                  thresholds: Thresholds | None = None) -> TargetMargin:
    """Measure `rng` against the target's own pixels, the floor pixels and each other blob
    ((x, y, pixels)): the one margin computation behind both commands."""
    own_p = _as_pixels(own)
    own_inside = float(np.mean(rng.contains(own_p))) if len(own_p) else 0.0
    th = thresholds or Thresholds()

    def clear(px: np.ndarray) -> Clearance:
        return clearance(rng, px, th.hue_gap_deg, th.sat_gap)

    looks = tuple(Lookalike(x, y, len(px), clear(px)) for x, y, px in blobs)
    return TargetMargin(name, rng, own_inside, clear(floor), looks)


@dataclass(frozen=True)
class Verdict:
    severity: str  # "ok", "warn", "fail"
    problems: tuple[str, ...]  # what is too close, in words, naming the target


def _where(c: Clearance) -> str:
    """Where the nearest surrounding pixels are, in words."""
    if math.isinf(c.nearness):
        return "none near"
    hue = (f"{c.hue_gap_deg:.1f} deg outside the hue range" if c.hue_gap_deg > 0
           else "inside the hue range")
    sat = (f"{c.sat_gap:.0f} levels below sat_min" if c.sat_gap > 0
           else "saturated enough")
    return f"{hue}, {sat}"


def assess(m: TargetMargin, th: Thresholds | None = None) -> Verdict:
    """ok / warn / fail for one target's margins, with every problem named."""
    th = th or Thresholds()
    fails, warns = [], []
    if m.own_inside < th.own_fail:
        fails.append(f"{m.name}: only {m.own_inside:.0%} of its own pixels fall in its range "
                     "(the detector loses it)")
    elif m.own_inside < th.own_warn:
        warns.append(f"{m.name}: only {m.own_inside:.0%} of its own pixels fall in its range")
    if m.floor.fraction_inside > th.floor_inside:
        fails.append(f"{m.name}: {m.floor.fraction_inside:.2%} of the floor falls in its range "
                     "(the floor is seen as the target)")
    elif m.floor.nearness < 1.0:
        warns.append(f"{m.name}: the floor is too close to its range (the nearest 99.9 % of it: "
                     f"{_where(m.floor)})")
    for b in m.lookalikes:
        c = b.clearance
        where = f"a look-alike blob at ({b.x_px:.0f}, {b.y_px:.0f}) ({b.area_px} px)"
        if c.fraction_inside >= th.lookalike_inside:
            warns.append(f"{m.name}: {where} has {c.fraction_inside:.0%} of its pixels in "
                         "the target's range")
        elif c.nearness < 1.0:
            warns.append(f"{m.name}: {where} is close to the target's colour ({_where(c)})")
    if fails:
        return Verdict("fail", tuple(fails + warns))
    return Verdict("warn" if warns else "ok", tuple(warns))


def describe_margin(m: TargetMargin) -> str:
    """One line: the range and its margins to the floor."""
    r = m.range
    return (f"{m.name}: hue {r.hue_deg:.1f}+-{r.hue_tol_deg:.1f} deg, sat >= {r.sat_min:.0f}, "
            f"val >= {r.val_min:.0f}; {m.own_inside:.0%} of its pixels inside; nearest floor: "
            f"{_where(m.floor)}; {m.floor.fraction_inside:.3%} of the floor inside")
