"""`ibvs paper`: the Section V reproduction writes what it promises and shows the paper's shape."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from companion.cli import main
from companion.config import CONFIG_DIR, load
from sim.paper.command import CSV_COLUMNS, PaperConfig, scenario_from
from sim.paper.scenario import simulate, summarize


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["paper", "--out", str(out)]) == 0
    return out


def test_outputs_exist_with_the_specified_columns(paper_out):
    with open(paper_out / "paper_run.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == CSV_COLUMNS
    t = np.array([float(r[0]) for r in rows[1:]])
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-9)
    assert t[0] == 0.0 and t[-1] == pytest.approx(400.0)
    for name in ("fig1_trajectory", "fig2_depth", "fig3_rhohat", "fig4_lyapunov"):
        assert (paper_out / f"{name}.png").stat().st_size > 10_000
    summary = json.loads((paper_out / "summary.json").read_text())
    for key in ("settling_time_x_2pct_s", "settling_time_x_5pct_s", "overshoot_x_percent",
                "initial_z_excursion_away_m", "rhohat_final", "dhat_over_d_start",
                "dhat_over_d_end", "L_non_increasing", "min_depth_m"):
        assert key in summary


def test_initial_state_is_the_papers(paper_out):
    with open(paper_out / "paper_run.csv") as fh:
        first = next(csv.DictReader(fh))
    assert [float(first[k]) for k in ("x", "y", "z", "d", "dhat", "rhohat")] == [2, 1.5, -3, 3, 2, 1]


def test_the_paper_claims_that_hold(paper_out):
    s = json.loads((paper_out / "summary.json").read_text())
    assert s["completed"]
    assert s["initial_z_excursion_away_m"] > 0.5  # z first moves away from the goal
    assert s["min_depth_m"] > 0  # d never reaches 0
    assert s["settling_time_x_5pct_s"] is not None and s["settling_time_y_5pct_s"] is not None
    # dhat/d = a stays at its initial 2/3 to within the sampling error of the 25 Hz flow
    assert s["dhat_over_d_end"] == pytest.approx(2 / 3, rel=0.01)
    assert s["L_final"] < s["L_initial"]


def _run(flow, duration=120.0):
    cfg = load(PaperConfig, CONFIG_DIR / "paper.toml")
    sc = scenario_from(cfg)
    sc = type(sc)(**{**sc.__dict__, "flow": flow, "duration_s": duration})
    return simulate(sc)


def test_sampled_camera_follows_the_exact_continuous_loop():
    """The 25 Hz midpoint-differenced flow reproduces the continuous-W closed loop closely."""
    sampled, exact = _run("sampled"), _run("exact")
    assert np.max(np.abs(sampled.position - exact.position)) < 0.15
    assert np.max(np.abs(sampled.dhat / sampled.d - exact.dhat / exact.d)) < 0.005


def test_exact_flow_keeps_L_non_increasing_and_a_constant():
    run = _run("exact")
    s = summarize(run, np.array([0, 0, -1.0]))
    assert s["L_non_increasing"]
    np.testing.assert_allclose(run.dhat / run.d, 2 / 3, rtol=1e-6)


def test_literal_reading_of_the_paper_diverges_and_says_so():
    run = _run("literal", duration=100.0)
    assert run.stop_reason is not None or np.max(run.d) > 15


def test_bad_config_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((CONFIG_DIR / "paper.toml").read_text().replace("k = 0.005", "k = -0.005")
                   .replace('include = ["targets_default.toml"]', f'include = ["{CONFIG_DIR}/targets_default.toml"]'))
    assert main(["paper", "--config", str(bad), "--out", str(tmp_path / "o"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "gains.k" in err and str(bad) in err
