"""The pure colour-range fit and margins (companion/vision/colour_calibration.py): coverage of
the fitted pixels, hue wrap-around, the clearance to surrounding pixels, the judgement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.vision.colour_calibration import (
    ColourFitError,
    ColourRange,
    FitMargins,
    TargetMargin,
    assess,
    clearance,
    fit_range,
    hue_difference_deg,
    separate,
    target_margin,
)


def _sample(seed: int, n: int, hue: float, tol: float, sat_lo: float, val_lo: float
            ) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([(hue + rng.uniform(-tol, tol, n)) % 360.0,
                            rng.uniform(sat_lo, 255.0, n), rng.uniform(val_lo, 255.0, n)])


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(5, 600), hue=st.floats(0, 359.99),
       tol=st.floats(0.5, 60.0), sat_lo=st.floats(0, 250), val_lo=st.floats(0, 250),
       coverage=st.floats(0.5, 0.999))
def test_a_fitted_range_holds_at_least_the_stated_share_of_its_pixels(
        seed, n, hue, tol, sat_lo, val_lo, coverage):
    px = _sample(seed, n, hue, tol, sat_lo, val_lo)
    no_margin = FitMargins(0.0, 0.0, 0.0)  # the quantiles alone must already hold `coverage`
    fit = fit_range(px, coverage, no_margin).range
    assert np.mean(fit.contains(px)) >= coverage
    # what a config receives is never narrower
    assert np.mean(fit.rounded_out().contains(px)) >= coverage
    # and the range is no wider than the known one the pixels came from (+ float slack)
    assert fit.hue_tol_deg <= tol + 1e-6


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31), hue=st.floats(0, 359.99), tol=st.floats(0.5, 40.0),
       turn=st.floats(-720.0, 720.0))
def test_rotating_every_hue_rotates_the_fit_and_changes_nothing_else(seed, hue, tol, turn):
    px = _sample(seed, 200, hue, tol, 100.0, 80.0)
    turned = px.copy()
    turned[:, 0] = (turned[:, 0] + turn) % 360.0
    a, b = fit_range(px).range, fit_range(turned).range
    assert abs(float(hue_difference_deg(b.hue_deg, a.hue_deg + turn))) < 1e-6
    assert b.hue_tol_deg == pytest.approx(a.hue_tol_deg, abs=1e-6)
    assert (b.sat_min, b.val_min) == (a.sat_min, a.val_min)


def test_red_across_zero_is_one_narrow_range_centred_on_zero():
    px = _sample(1, 400, 0.0, 5.0, 150.0, 150.0)  # hues in [355, 360) and [0, 5)
    fit = fit_range(px).range
    assert abs(float(hue_difference_deg(fit.hue_deg, 0.0))) < 0.5
    assert fit.hue_tol_deg < 5.0 + FitMargins().hue_deg + 1e-6


def test_hues_all_round_the_circle_are_no_colour():
    px = np.column_stack([np.linspace(0, 359, 360), np.full(360, 200.0), np.full(360, 200.0)])
    with pytest.raises(ColourFitError, match="all round"):
        fit_range(px)


def test_clearance_measures_the_gap_to_the_nearest_surrounding_pixels():
    rng = ColourRange(100.0, 10.0, 120.0, 60.0)
    n = 10_000
    floor = np.column_stack([np.full(n, 115.0), np.full(n, 200.0), np.full(n, 150.0)])
    c = clearance(rng, floor)  # saturated pixels 15 deg off the centre: 5 deg outside the edge
    assert c.fraction_inside == 0.0
    assert c.hue_gap_deg == pytest.approx(5.0)
    assert c.sat_gap == pytest.approx(-80.0)  # saturated enough: only the hue keeps them out
    assert c.nearness == pytest.approx(5.0 / 8.0)  # inside the 8-degree warning band
    # A few pixels inside (fewer than 0.1 %) are noise: left out of the gap, counted inside.
    floor[:5] = (100.0, 200.0, 150.0)
    c = clearance(rng, floor)
    assert c.fraction_inside == pytest.approx(5 / n)
    assert c.hue_gap_deg == pytest.approx(5.0)
    # Grey pixels of the range's hue: the gap is in saturation, 50 levels (beyond the band).
    grey = np.column_stack([np.full(n, 100.0), np.full(n, 70.0), np.full(n, 150.0)])
    c = clearance(rng, grey)
    assert (c.sat_gap, c.nearness) == (pytest.approx(50.0), pytest.approx(50.0 / 30.0))
    # Pixels too dark for the range never come near it.
    dark = grey.copy()
    dark[:, 2] = 30.0
    assert math.isinf(clearance(rng, dark).nearness)


def test_separate_trims_overlapping_margins_and_refuses_colours_that_overlap():
    a = fit_range(_sample(2, 300, 40.0, 6.0, 150, 150), margins=FitMargins(12.0, 20, 20))
    b = fit_range(_sample(3, 300, 62.0, 6.0, 150, 150), margins=FitMargins(12.0, 20, 20))
    out = separate({"a": a, "b": b})
    gap = abs(float(hue_difference_deg(out["a"].hue_deg, out["b"].hue_deg)))
    assert out["a"].hue_tol_deg + out["b"].hue_tol_deg < gap
    assert out["a"].hue_tol_deg >= a.spread_deg and out["b"].hue_tol_deg >= b.spread_deg
    c = fit_range(_sample(4, 300, 48.0, 6.0, 150, 150))
    with pytest.raises(ColourFitError, match="'a' and 'c'"):
        separate({"a": a, "c": c})


def test_assess_names_the_target_and_what_is_too_close():
    rng = ColourRange(0.0, 10.0, 150.0, 100.0)
    own = _sample(5, 500, 0.0, 8.0, 160, 120)
    n = 20_000
    warm_floor = np.column_stack([np.full(n, 14.0), np.full(n, 170.0), np.full(n, 150.0)])
    blob = _sample(6, 300, 0.0, 8.0, 160, 120)
    m = target_margin("red", rng, own, warm_floor, [(412.0, 130.0, blob)])
    verdict = assess(m)
    assert verdict.severity == "warn"
    text = " | ".join(verdict.problems)
    assert "red: the floor is too close to its range" in text
    assert "4.0 deg outside the hue range, saturated enough" in text
    assert "look-alike blob at (412, 130)" in text
    far = target_margin("red", rng, own, warm_floor - (0, 150, 0), [])  # a grey floor
    assert assess(far).severity == "ok"
    lost = TargetMargin("green", rng, 0.3, m.floor)
    assert assess(lost).severity == "fail" and "green: only 30%" in assess(lost).problems[0]
