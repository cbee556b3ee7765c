"""The demo's pure parts, without flying: the generated config, the scoring, bad options."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim.demo.analysis import CompanionLog, Truth, summarize
from sim.demo.flight import FlightSpec, Ports, choose_ports, flight_config, gains_file


def test_generated_config_loads_for_both_processes(tmp_path):
    from companion.service.config import load_companion_config
    from sim.config import load_sim_config

    spec = FlightSpec(dialect="ardupilot", gains="paper", out_dir=tmp_path,
                      tables={"faults": {"frame_drop": 0.1},
                              "service": {"hover_estimator": {"enabled": False}}})
    path = tmp_path / "flight.toml"
    path.write_text(flight_config(spec, Ports(), tmp_path, tmp_path / "c.sock"))
    sim = load_sim_config(path)
    comp = load_companion_config(path)
    assert sim.autopilot.dialect == "ardupilot"
    assert sim.autopilot.params == {"GUID_OPTIONS": 8, "ATC_ANGLE_BOOST": 0}
    assert sim.faults.frame_drop == pytest.approx(0.1)
    assert sim.frames.mjpeg_port == 0  # no live view in lockstep
    assert comp.gains.k == pytest.approx(0.005) and comp.gains.lambda_ == pytest.approx(0.5)
    assert comp.service.clock == "lockstep"
    assert comp.service.link_url == "udpin:127.0.0.1:14540"
    assert not comp.service.hover_estimator.enabled


def test_tuned_gains_file_is_the_default_and_loads(tmp_path):
    from companion.service.config import load_companion_config

    path = tmp_path / "flight.toml"
    path.write_text(flight_config(FlightSpec(out_dir=tmp_path), Ports(), tmp_path,
                                  tmp_path / "c.sock"))
    cfg = load_companion_config(path)
    assert (cfg.gains.k, cfg.gains.sigma, cfg.gains.c, cfg.gains.lambda_) == (1.0, 0.05, 3.0,
                                                                             0.05)
    assert cfg.estimator.freeze_adaptation_when_saturated


def test_unknown_gains_are_a_clear_error():
    with pytest.raises(ValueError, match="neither 'tuned', 'paper' nor a TOML file"):
        gains_file("fast")


def test_demo_command_rejects_bad_options(capsys):
    from companion.cli import main

    assert main(["demo", "--gains", "nonsense"]) == 2
    assert main(["demo", "--wall-limit", "-1"]) == 2
    out = capsys.readouterr().out
    assert "nonsense" in out and "--wall-limit" in out and "Traceback" not in out


def test_fresh_ports_are_distinct():
    ports, _ = choose_ports(prefer_defaults=False)
    values = [ports.api_bind, ports.companion, ports.gcs_bind, ports.gcs]
    assert len(set(values)) == 4


def _truth(t, pos, on_ground=None) -> Truth:
    n = len(t)
    return Truth(t=t, position=pos, quat=np.tile([1.0, 0, 0, 0], (n, 1)), mode=["offboard"] * n,
                 armed=np.ones(n, bool), on_ground=np.zeros(n, bool) if on_ground is None
                 else on_ground, failsafe=np.zeros(n, bool))


def test_summary_scores_from_engagement():
    t = np.arange(0.0, 40.0, 0.01)
    goal = np.array([0.0, 0.0, -1.0])
    start = np.array([2.0, 1.5, -3.0])
    decay = np.exp(-np.clip(t - 5.0, 0, None))[:, None]  # engaged at 5 s, tau = 1 s
    pos = goal + (start - goal) * decay
    frames = np.column_stack([t[500::4], 2.0 / 3.0 * -pos[500::4, 2], np.ones(len(t[500::4]))])
    log = CompanionLog(records=[], t_engaged=5.0, t_disengaged=None, engagements=1,
                       failsafes=[], frames=frames)
    s = summarize(_truth(t, pos), log, t_end=35.0)
    assert s["settling_time_s"] == pytest.approx(-np.log(0.05), abs=0.02)  # 3 tau
    assert s["overshoot_xy_percent"] == 0.0
    assert s["final_position_error_m"] < 1e-3
    assert s["dhat_over_d_initial"] == pytest.approx(2 / 3)
    assert s["min_depth_m"] == pytest.approx(1.0, abs=1e-3) and s["converged"]
    json.dumps(s)  # summary.json must be plain JSON


def test_summary_counts_ground_contact_and_failsafes():
    t = np.arange(0.0, 20.0, 0.01)
    pos = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    ground = t > 15.0
    log = CompanionLog(records=[], t_engaged=1.0, t_disengaged=None, engagements=1,
                       failsafes=["companion at 3.00 s: targets lost"], frames=np.zeros((0, 3)))
    s = summarize(_truth(t, pos, ground), log)
    assert s["ground_contact"] and not s["converged"]
    assert s["failsafes"] == ["companion at 3.00 s: targets lost"]


def test_summary_refuses_a_flight_that_never_engaged():
    t = np.arange(0.0, 5.0, 0.01)
    log = CompanionLog(records=[], t_engaged=None, t_disengaged=None, engagements=0,
                       failsafes=[], frames=np.zeros((0, 3)))
    with pytest.raises(ValueError, match="never engaged"):
        summarize(_truth(t, np.zeros((len(t), 3))), log)


def test_readme_mentions_the_demo():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert "## Closed-loop flights" in readme
