"""`ibvs sweep`: the scenario draw (pure, no processes), the statistics, and a tiny campaign
flown end to end whose flight is then replayed by `ibvs demo --seed K --randomize`."""

from __future__ import annotations

import json
import math
import shlex
from dataclasses import replace

import numpy as np
import pytest

from sim.sweep.campaign import replay_command
from sim.sweep.outcome import is_success, meets_final_error_goal
from sim.sweep.scenario import (
    Ranges,
    default_control_config,
    draw_scenario,
    image_margin_px,
    randomized_spec,
)
from sim.sweep.stats import distribution, quantile, statistics

SEEDS = range(40)


@pytest.fixture(scope="module")
def draws():
    return [draw_scenario(k) for k in SEEDS]


def test_same_seed_same_draws(draws):
    again = [draw_scenario(k) for k in SEEDS[:5]]
    assert again == draws[:5]
    assert len({d.start_ned_m for d in draws}) == len(draws)  # seeds differ


def test_draws_stay_inside_their_ranges(draws):
    r = Ranges()
    for d in draws:
        x, y, z = d.start_ned_m
        assert r.depth_m[0] - 1e-4 <= -z <= r.depth_m[1] + 1e-4
        assert math.hypot(x, y) <= r.horizontal_radius_m + 1e-4
        ratio = d.dhat0_m / d.depth_m
        assert r.dhat0_over_d[0] * (1 - 1e-3) <= ratio <= r.dhat0_over_d[1] * (1 + 1e-3)
        assert r.mass_scale[0] <= d.mass_scale <= r.mass_scale[1]
        assert r.noise_std[0] <= d.noise_std <= r.noise_std[1]
        assert r.gust_std_m_s[0] <= d.gust_std_m_s <= r.gust_std_m_s[1]
    # the ranges are used, not just respected: both ends of dhat0/d, heavier and lighter
    ratios = [d.dhat0_m / d.depth_m for d in draws]
    assert min(ratios) < 0.5 and max(ratios) > 2.0
    assert min(d.mass_scale for d in draws) < 0.95 < 1.05 < max(d.mass_scale for d in draws)


def test_every_disc_is_inside_the_image_at_the_start(draws):
    """Checked independently of the sampler: the camera model's projection of each disc
    outline from the level start pose, every vertex inside the image with the margin."""
    from companion.core.camera_model import CameraModel
    from companion.core.disc_projection import project_targets

    control = default_control_config()
    camera = CameraModel.from_config(control.camera)
    margin = Ranges().visibility_margin_px
    for d in draws:
        discs = project_targets(camera, control.targets, np.array(d.start_ned_m), np.eye(3))
        assert len(discs) == len(control.targets.blobs) == 4
        for disc in discs:
            assert disc.fully_visible, (d.seed, disc.name)
            assert camera.in_image(disc.outline_px, margin).all(), (d.seed, disc.name)


def test_a_start_that_loses_a_disc_is_rejected():
    assert image_margin_px((0.0, 0.0, -3.0)) > 100  # above the pattern: well inside
    assert image_margin_px((6.0, 0.0, -2.0)) < 0  # 72 deg off the optical axis: outside
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        draw_scenario(-1)


def test_randomized_spec_flies_the_draws():
    from sim.demo.flight import FlightSpec

    spec, scenario = randomized_spec(FlightSpec(seed=7, tables={"physics": {"mass_scale": 1.0}}))
    assert spec.start_ned_m == scenario.start_ned_m
    assert spec.takeoff_altitude_m() == pytest.approx(scenario.depth_m)
    assert spec.tables["estimator"]["dhat0_m"] == scenario.dhat0_m
    assert spec.tables["frames"]["noise_std"] == scenario.noise_std
    assert spec.tables["physics"]["gust_std_m_s"] == scenario.gust_std_m_s
    assert spec.tables["physics"]["mass_scale"] == 1.0  # an explicit override wins


def test_statistics_and_success_rule():
    assert quantile([3.0, 1.0, 2.0, 4.0], 0.9) == pytest.approx(np.quantile([1, 2, 3, 4], 0.9))
    d = distribution(list(range(101)))
    assert (d["median"], d["p90"], d["p99"], d["max"]) == (50, 90, 99, 100)
    ok = {"converged": True, "final_position_error_m": 0.019, "settling_time_s": 8.0}
    # success is docs/SCORING.md §5 "converged" (the scoring's verdict: final error <= 5 cm ...)
    assert is_success(ok) and is_success({**ok, "final_position_error_m": 0.03})
    assert not is_success({**ok, "converged": False}) and not is_success(None)
    # ... and the report counts those that also meet the nominal flight's 2 cm
    assert meets_final_error_goal(ok)
    assert not meets_final_error_goal({**ok, "final_position_error_m": 0.021})
    assert not meets_final_error_goal({**ok, "converged": False})
    gusty = {**ok, "final_position_error_m": 0.03}
    records = [{"seed": 1, "success": True, "summary": ok},
               {"seed": 3, "success": True, "summary": gusty},
               {"seed": 2, "success": False, "summary": None, "failure": "x"}]
    stats = statistics(records)
    assert stats["success_rate"] == pytest.approx(2 / 3) and stats["worst"][0] == 2
    assert stats["within_goal_final_error"] == 1
    assert replay_command(5, "ardupilot", "paper") == (
        "ibvs demo --seed 5 --randomize --dialect ardupilot --gains paper")


KNOBS = replace(Ranges(), centroid_noise_px=(0.5, 2.0), latency_ms=(40.0, 80.0),
               wind_ned_m_s=(1.0, -0.5, 0.0))
OLD_FIELDS = ("start_ned_m", "dhat0_m", "mass_scale", "noise_std", "gust_std_m_s",
              "start_draws", "min_margin_px")


def test_knobs_are_drawn_in_range_reproducibly_and_change_no_other_draw(draws):
    knobbed = [draw_scenario(k, KNOBS) for k in SEEDS]
    assert knobbed[:5] == [draw_scenario(k, KNOBS) for k in SEEDS[:5]]
    for plain, d in zip(draws, knobbed, strict=True):
        # the campaign without knobs flies what it always flew: same draws, nothing added
        assert (plain.centroid_noise_px, plain.latency_ms, plain.wind_ned_m_s) == (None,) * 3
        assert "camera" not in plain.tables() and "vision" not in plain.tables()
        assert all(getattr(d, f) == getattr(plain, f) for f in OLD_FIELDS), d.seed
        assert 0.5 <= d.centroid_noise_px <= 2.0 and 40.0 <= d.latency_ms <= 80.0
        assert d.wind_ned_m_s == (1.0, -0.5, 0.0)
    # the ranges are used (40 uniform draws: each half of the range holds some)
    assert min(d.latency_ms for d in knobbed) < 60.0 < max(d.latency_ms for d in knobbed)
    assert min(d.centroid_noise_px for d in knobbed) < 1.25 < max(
        d.centroid_noise_px for d in knobbed)
    # each knob on a sub-stream of its own: the latency alone draws what it draws beside
    # the centroid noise
    alone = draw_scenario(3, replace(Ranges(), latency_ms=(40.0, 80.0)))
    assert alone.latency_ms == knobbed[3].latency_ms and alone.centroid_noise_px is None
    tables = knobbed[3].tables()
    assert tables["camera"] == {"latency_ms": knobbed[3].latency_ms}
    assert tables["vision"] == {"centroid_noise_px": knobbed[3].centroid_noise_px}
    assert tables["physics"]["wind_ned_m_s"] == [1.0, -0.5, 0.0]


def test_gust_and_mass_ranges_rescale_the_same_draw(draws):
    """--gusts and --mass-spread change the bounds, not the stream: a uniform draw u in
    [lo, hi] is lo + u (hi - lo) with the same u, so every other draw stays and the value maps
    affinely (to the 4 decimals the scenario rounds to)."""
    wide = replace(Ranges(), mass_scale=(0.7, 1.3), gust_std_m_s=(0.5, 1.0))
    for plain in draws[:10]:
        d = draw_scenario(plain.seed, wide)
        assert (d.start_ned_m, d.dhat0_m, d.noise_std) == (
            plain.start_ned_m, plain.dhat0_m, plain.noise_std)
        assert d.mass_scale - 1.0 == pytest.approx(2.0 * (plain.mass_scale - 1.0), abs=2e-4)
        assert d.gust_std_m_s == pytest.approx(0.5 + 2.0 * plain.gust_std_m_s, abs=2e-4)


def _knob_args(*argv: str):
    import argparse

    from sim.sweep.knobs import add_knob_arguments

    parser = argparse.ArgumentParser()
    add_knob_arguments(parser)
    return parser.parse_args(list(argv))


def test_knob_options_parse_into_ranges_tables_and_the_replay():
    from sim.sweep.knobs import fixed_tables, knob_options, parse_envelope, ranges_from_args

    args = _knob_args("--latency", "40-80", "--centroid-noise", "1", "--wind=-1,0,0.5",
                      "--gusts", "0.3", "--mass-spread", "0.2",
                      "--envelope", "height_excursion_m=1,path_ratio=1.5")
    r = ranges_from_args(args)
    assert (r.latency_ms, r.centroid_noise_px, r.wind_ned_m_s) == (
        (40.0, 80.0), (1.0, 1.0), (-1.0, 0.0, 0.5))
    assert r.gust_std_m_s == (0.3, 0.3) and r.mass_scale == pytest.approx((0.8, 1.2))
    env = parse_envelope(args.envelope)
    assert (env.height_excursion_m, env.path_ratio, env.max_tilt_deg) == (1.0, 1.5, 20.0)
    text = knob_options(args)
    assert replay_command(4, "px4", "tuned", text) == (
        "ibvs demo --seed 4 --randomize --centroid-noise 1 --latency 40-80 --wind=-1,0,0.5 "
        "--gusts 0.3 --mass-spread 0.2 --envelope height_excursion_m=1,path_ratio=1.5")
    # the replay's options parse back into the same campaign
    again = _knob_args(*shlex.split(text))
    assert ranges_from_args(again) == r and parse_envelope(again.envelope) == env
    # not randomized: single values become the flight's tables; a range is refused
    fixed = _knob_args("--latency", "80", "--centroid-noise", "0.5", "--wind", "1,0,0")
    assert fixed_tables(fixed) == {"camera": {"latency_ms": 80.0},
                                   "vision": {"centroid_noise_px": 0.5},
                                   "physics": {"wind_ned_m_s": [1.0, 0.0, 0.0]}}
    for argv, message in ((("--latency", "40-80"), "needs --randomize"),
                          (("--mass-spread", "0.1"), "needs --randomize")):
        with pytest.raises(ValueError, match=message):
            fixed_tables(_knob_args(*argv))


@pytest.mark.parametrize("argv, message", [
    (("--latency", "80-40"), "--latency: need finite 0 <= LO <= HI"),
    (("--centroid-noise", "lots"), "--centroid-noise: expected a number or a range"),
    (("--wind", "1,2"), "--wind: expected three numbers"),
    (("--centroid-noise", "0-80"), "--centroid-noise must be at most 50 px"),
    (("--gusts", "nan"), "--gusts: need finite"),
    (("--mass-spread", "0.9"), "--mass-spread must be 0..0.75"),
    (("--envelope", "speed=3"), "--envelope: 'speed=3' is not KEY=VALUE"),
    (("--envelope", "path_ratio=0.5"), "path_ratio must be >= 1"),
])
def test_bad_knobs_are_usage_errors_of_both_commands(argv, message, capsys):
    from companion.cli import main

    assert main(["sweep", *argv]) == 2
    assert main(["demo", "--randomize", *argv]) == 2
    assert main(["demo", *argv]) == 2  # a fixed-value flight checks its knobs the same way
    out = capsys.readouterr().out
    assert out.count(message) == 3, out
    assert "Traceback" not in out


def test_path_statistics_and_the_envelope_fraction():
    from sim.sweep.report import report_markdown

    env = {"height_excursion_m": 0.5, "path_ratio": 1.3, "peak_vertical_speed_m_s": 1.5,
           "peak_horizontal_speed_m_s": 2.0, "max_tilt_deg": 20.0}
    inside = {"converged": True, "final_position_error_m": 0.01, "settling_time_s": 8.0,
              "height_excursion_m": 0.2, "path_ratio": 1.1, "peak_vertical_speed_m_s": 1.0,
              "peak_horizontal_speed_m_s": 1.0, "max_tilt_deg": 15.0, "envelope": env,
              "envelope_ok": True, "envelope_violations": []}
    climb = {**inside, "final_position_error_m": 0.03, "height_excursion_m": 8.0,
             "peak_vertical_speed_m_s": 6.0, "envelope_ok": False,
             "envelope_violations": ["height_excursion_m", "peak_vertical_speed_m_s"]}
    records = [{"seed": k, "success": True, "summary": s, "replay": f"r{k}"}
               for k, s in enumerate([inside, inside, inside, climb])]
    stats = statistics(records)
    h = stats["height_excursion_m"]
    assert (h["median"], h["max"], h["limit"], h["within"]) == (0.2, 8.0, 0.5, 0.75)
    assert h["p95"] == pytest.approx(np.quantile([0.2, 0.2, 0.2, 8.0], 0.95))
    assert stats["path_ratio"]["within"] == 1.0
    assert stats["final_position_error_m"]["within"] == 0.75  # 3 of 4 within 2 cm
    assert stats["settling_time_s"].get("within") is None  # no limit
    assert stats["within_envelope"] == {"judged": 4, "within": 3}
    meta = {"dialect": "px4", "gains": "tuned", "first_seed": 0, "workers": 1, "wall_s": 1.0}
    report = report_markdown(meta, stats, records)
    assert "Within the pilot envelope (docs/SCORING.md §9, every limit): 3/4 (75.0 %)" in report
    assert "| height excursion, m | 4 | 0.20 |" in report and "| 0.50 | 75 % |" in report
    assert "height_excursion_m, peak_vertical_speed_m_s" in report  # the worst flight's row


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_tiny_campaign_runs_and_its_flight_replays(tmp_path):
    """Two flights in two workers, with knobs (latency range, centroid noise, wind), write the
    report; flight 0 flown again by its replay command (`ibvs demo --seed 0 --randomize` and
    the knobs, which also lands) scores the same to 1e-9: lockstep flights are deterministic,
    the centroid noise is seeded per frame, and the replay builds the same spec."""
    from companion.cli import main

    out = tmp_path / "sweep"
    knobs = ["--latency", "40-80", "--centroid-noise", "0.1", "--wind", "0.2,0,0"]
    assert main(["sweep", "--flights", "2", "--workers", "2", "--seed", "0",
                 "--out", str(out), *knobs]) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert [f["seed"] for f in report["flights"]] == [0, 1]
    assert report["variants"][0]["statistics"]["flights"] == 2
    md = (out / "sweep.md").read_text()
    assert "Success rate" in md and "| height excursion, m | 2 |" in md
    flight = report["flights"][0]
    assert flight["summary"] is not None, flight.get("failure")
    assert flight["replay"] == ("ibvs demo --seed 0 --randomize --centroid-noise 0.1 "
                                "--latency 40-80 --wind 0.2,0,0")
    assert 40.0 <= flight["draws"]["latency_ms"] <= 80.0

    replay = tmp_path / "replay"
    main([*shlex.split(flight["replay"])[1:], "--out", str(replay), "--no-figures"])
    again = json.loads((replay / "summary.json").read_text())
    for key in ("final_position_error_m", "settling_time_s", "max_tilt_deg",
                "dhat_over_d_initial", "height_excursion_m", "path_ratio",
                "peak_vertical_speed_m_s", "peak_horizontal_speed_m_s"):
        assert again[key] == pytest.approx(flight["summary"][key], abs=1e-9), key
    assert again["initial_position_m"] == pytest.approx(flight["draws"]["start_ned_m"],
                                                        abs=0.15)


def test_sweep_rejects_bad_options(capsys, tmp_path):
    from companion.cli import main

    assert main(["sweep", "--flights", "0"]) == 2
    assert main(["sweep", "--workers", "0"]) == 2
    assert main(["sweep", "--seed", "-3"]) == 2
    assert main(["sweep", "--gains", "nonsense"]) == 2
    assert main(["sweep", "--scheduler", "127.0.0.1:8786"]) == 2
    assert main(["sweep", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"]) == 2
    assert main(["sweep", "--grid", "gains.k"]) == 2
    assert main(["sweep", "report", str(tmp_path / "none")]) == 2
    (tmp_path / "file").write_text("")
    assert main(["sweep", "--out", str(tmp_path / "file")]) == 2
    out = capsys.readouterr().out
    for text in ("--flights", "--workers", "--seed", "nonsense", "not a folder",
                 "expected an address like tcp://HOST:PORT", "a --scheduler's workers",
                 "--grid 'gains.k': expected KEY=V1,V2", "campaign.json"):
        assert text in out
    assert "Traceback" not in out


def test_each_failure_has_one_primary_cause(tmp_path, capsys):
    from companion.cli import main
    from sim.sweep.outcome import primary_cause
    from sim.sweep.records import RecordWriter

    ok = {"converged": True, "final_position_error_m": 0.01, "settling_time_s": 8.0,
          "failsafes": [], "ground_contact": False}
    assert primary_cause({"success": True, "summary": ok}) == "ok"
    depth = {**ok, "converged": False,
             "failsafes": ["companion at 11.78 s: IBVS failsafe: depth estimate 30.09 m "
                           "outside [0.3, 30.0] m"], "settling_time_s": None}
    assert primary_cause({"summary": depth}) == "IBVS failsafe: depth estimate"
    assert primary_cause({"summary": {**ok, "settling_time_s": None}}) == (
        "never settled into 5 %")
    assert primary_cause({"summary": {**ok, "settling_time_s": 59.8}}) == "settled after 30 s"
    assert primary_cause({"summary": {**ok, "converged": False,
                                      "final_position_error_m": 0.07}}) == (
        "final error > 5 cm")
    assert primary_cause({"summary": None}).startswith("no summary")

    records = [{"seed": 3, "success": True, "summary": ok, "replay": "r3",
                "draws": {"start_ned_m": [1.0, 0.0, -3.0], "dhat0_m": 3.0, "mass_scale": 1.0,
                          "noise_std": 2.0, "gust_std_m_s": 0.1}},
               {"seed": 4, "success": False, "summary": depth, "replay": "r4",
                "draws": {"start_ned_m": [1.0, 0.0, -3.0], "dhat0_m": 9.0, "mass_scale": 1.0,
                          "noise_std": 2.0, "gust_std_m_s": 0.1}}]
    meta = {"dialect": "px4", "gains": "tuned", "knobs": "", "variants": [{"name": ""}]}
    (tmp_path / "campaign.json").write_text(json.dumps(meta))
    with RecordWriter(tmp_path) as writer:
        for record in records:
            writer.write(record)
    assert main(["sweep", "report", str(tmp_path)]) == 0
    report = (tmp_path / "sweep.md").read_text()
    assert "**Success rate: 1/2 (50.0 %)**" in report
    assert "| IBVS failsafe: depth estimate | 0 | 0 | 0 | 0 | 1 | 1 |" in report
    assert "`r4`" in report


def test_the_breakdown_bins_hold_values_beyond_the_default_ranges():
    """Gusts drawn up to 0.5 m/s (`--gusts 0-0.5`) still land in a bin of the report."""
    from sim.sweep.stats import breakdown

    records = [{"draws": {"gust_std_m_s": g}, "success": g < 0.45} for g in (0.05, 0.25, 0.44, 0.5)]
    bins = breakdown(records, lambda r: r["draws"]["gust_std_m_s"], (0.0, 0.1, 0.2, 0.3))
    assert sum(b["flights"] for b in bins) == 4
    assert bins[-1]["high"] == 0.5 and bins[-1]["flights"] == 2 and bins[-1]["successes"] == 1
    default = breakdown(records[:2], lambda r: r["draws"]["gust_std_m_s"], (0.0, 0.1, 0.2, 0.3))
    assert [(b["low"], b["high"]) for b in default] == [(0.0, 0.1), (0.1, 0.2), (0.2, 0.3)]
