"""The goal linearisation (companion/core/tuning.py) against the closed loop it describes."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import CONFIG_DIR, load
from companion.core.features import goal_feature
from companion.core.law import Gains
from companion.core.tuning import axis_response, goal_response
from sim.paper.command import PaperConfig, scenario_from
from sim.paper.scenario import simulate, summarize

POINTS = np.array([[0.25, 0, 0], [0, 0.25, 0], [-0.25, 0, 0], [0, -0.25, 0]], float)
Q0 = goal_feature(POINTS, np.array([0.0, 0.0, -1.0])).Q0


def test_second_order_formulas():
    r = axis_response(Gains(k=1.0, sigma=0.0 + 1e-12, c=1.0, lam=0.0), 1.0)
    assert r.natural_frequency == pytest.approx(1.0)
    assert r.damping_ratio == pytest.approx(1.0)
    assert r.overshoot_percent == 0.0


@pytest.mark.parametrize("law", ["modified", "theorem41"])
def test_linearisation_predicts_the_papers_lateral_response(law):
    """The paper's run: x overshoot and settling as the linearisation about the goal predicts.

    The run starts 2.5 m from the goal, so it is not small-signal: the envelope and the first
    overshoot are what the linear model gets right, to within the nonlinearity of the large
    initial transient (here: 10 points of overshoot, 15 % of settling time)."""
    cfg = load(PaperConfig, CONFIG_DIR / "paper.toml")
    sc = scenario_from(cfg)
    sc = type(sc)(**{**sc.__dict__, "gains": Gains(k=0.005, sigma=0.005, c=0.1, lam=0.5, law=law),
                     "duration_s": 200.0})
    s = summarize(simulate(sc), np.array([0.0, 0.0, -1.0]))
    lateral = goal_response(sc.gains, Q0, input_gain=2 / 3)[-1]  # a rhohat = (2/3) * 1
    assert s["overshoot_x_percent"] == pytest.approx(lateral.overshoot_percent, abs=10)
    assert s["settling_time_x_5pct_s"] == pytest.approx(lateral.settling_time_5pct_s, rel=0.15)


def test_depth_is_the_slow_direction_for_the_papers_gains():
    depth, lateral, _ = goal_response(Gains(k=0.005, sigma=0.005, c=0.1, lam=0.5), Q0, 2 / 3)
    assert depth.eigenvalue < 0.25 < 3.5 < lateral.eigenvalue
    assert depth.settling_time_5pct_s > 4 * lateral.settling_time_5pct_s
