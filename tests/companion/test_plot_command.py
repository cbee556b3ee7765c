"""`ibvs plot LOG`: four figures from a flight log, clear errors for bad input."""

from __future__ import annotations

import argparse

import numpy as np

from companion.plotting import command
from companion.service.flight_log import FlightLog


def write_log(path, n=50):
    log = FlightLog(path)
    log.header(config={"gains": {"lambda": 0.05}}, seed=0)
    for i in range(n):
        t = 10.0 + 0.04 * i
        log.write("frame", {"t": t, "engaged": True, "delta": [0.1 * np.exp(-t), 0.0, 0.2],
                            "dhat": 2.0 - 0.01 * i, "rhohat": 1.0 + 0.001 * i,
                            "L_meas": float(np.exp(-0.04 * i))})
    log.close()


def test_plot_four_figures(tmp_path, capsys):
    log = tmp_path / "flight.jsonl"
    write_log(log)
    truth = tmp_path / "truth.csv"
    rows = ["t_s,x_m,y_m,z_m"] + [f"{9 + 0.01 * i},{2 - 0.001 * i},1.5,-3" for i in range(400)]
    truth.write_text("\n".join(rows) + "\n")
    args = argparse.Namespace(log=str(log), truth=str(truth), out=str(tmp_path / "out"),
                              format="png")
    assert command.run(args) == 0
    made = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert made == ["fig1_trajectory.png", "fig2_depth.png", "fig3_rhohat.png",
                    "fig4_lyapunov.png"]
    s = command.series_from_log(log)
    depth = np.full(len(s.t), 3.0)
    L = command.full_lyapunov(s, depth)
    assert np.all(s.L_meas <= L)


def test_plot_errors(tmp_path, capsys):
    args = argparse.Namespace(log=str(tmp_path / "missing.jsonl"), truth=None, out=None,
                              format="png")
    assert command.run(args) == 2
    assert "no such flight log" in capsys.readouterr().err
    empty = tmp_path / "empty.jsonl"
    log = FlightLog(empty)
    log.header(config={}, seed=0)
    log.close()
    args.log = str(empty)
    assert command.run(args) == 2
    assert "no engaged frames" in capsys.readouterr().err
