"""The stand-in is an oracle: a sign error in the companion's camera model makes a closed-loop
flight fail, because the stand-in renders with its own lens (sim/camera/lens.py) and not with
the companion's model, in which the error would cancel out.

Two short lockstep flights of `ibvs demo`'s plan (both programs as processes, seed 0), a few
seconds of servo each: the companion as shipped, and with the straight-down mount of
companion/core/camera_model.py turned by 180 degrees about the optical axis (image right =
body -y, image down = body +x: the sign of both horizontal axes wrong). The error is
injected by a `sitecustomize` module on the children's import path into every process the
flight starts, the stand-in included, exactly as an edit of that file would be: a stand-in
that projected through the companion's model would render with the same wrong mount, and
the flight would converge as if nothing were wrong. The stand-in's code is the same in both
flights."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from sim.demo.analysis import read_truth
from sim.demo.flight import FlightResult, FlightSpec, run_flight
from sim.demo.spec import START_NED_M

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# s of servo: the shipped companion settles into 5 % of its starting error about 4 s after
# engagement (seed 0; its approach is planned to take 4.5 s)
SERVO_S = 8.0
GOAL_NED = np.array([0.0, 0.0, -1.0])  # docs/CONVENTIONS.md §6

FLIP_MOUNT = textwrap.dedent("""\
    import sys

    if sys.argv[1:2] in (["run"], ["sim"]):  # the companion and the stand-in alike
        import numpy as np

        import companion.core.camera_model as camera_model

        # the default mount with both horizontal optical axes' signs wrong
        camera_model.R_BODY_FROM_CAM_DOWN = np.array(
            [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        print(f"test: camera mount flipped in ibvs {sys.argv[1]}", file=sys.stderr)
""")


def _fly(out_dir, monkeypatch, sitecustomize: str | None) -> FlightResult:
    if sitecustomize is not None:
        hook = out_dir / "hook"
        hook.mkdir(parents=True)
        (hook / "sitecustomize.py").write_text(sitecustomize)
        monkeypatch.setenv("PYTHONPATH", str(hook))  # the children's path, after the repo's
    spec = FlightSpec(out_dir=out_dir / "flight", servo_s=SERVO_S, land=False,
                      prefer_default_ports=False, allow_mode_change=True,
                      sim_limit_s=60.0, wall_limit_s=180.0)
    return run_flight(spec)


def _errors(result: FlightResult) -> tuple[float, float, float]:
    """Distance (m) from the goal at engagement, at the end of the servo window (or of the
    flight, if it ended sooner: a failsafe on a diverging flight) and the closest over it."""
    assert result.truth_csv is not None and "engage" in result.plan_times, result.failure
    truth = read_truth(result.truth_csv)
    t_engage = result.plan_times["engage"]
    at = np.minimum(np.searchsorted(truth.t, [t_engage, t_engage + SERVO_S]), len(truth.t) - 1)
    assert truth.t[at[1]] >= t_engage + 2.0, "the flight ended too soon to tell"
    start, end = (float(np.linalg.norm(truth.position[i] - GOAL_NED)) for i in at)
    window = np.linalg.norm(truth.position[at[0]:at[1] + 1] - GOAL_NED, axis=1)
    return start, end, float(window.min())


def test_a_flipped_camera_sign_in_the_companion_makes_the_flight_diverge(tmp_path,
                                                                          monkeypatch):
    initial = float(np.linalg.norm(np.array(START_NED_M) - GOAL_NED))
    healthy = _fly(tmp_path / "healthy", monkeypatch, None)
    h0, h1, _ = _errors(healthy)
    assert h0 == pytest.approx(initial, abs=0.3)  # engaged at the start pose
    assert h1 < 0.1 * h0, (h0, h1)  # the shipped companion has arrived within the window

    flipped = _fly(tmp_path / "flipped", monkeypatch, FLIP_MOUNT)
    for program, log in (("run", "companion.out"), ("sim", "standin.out")):
        text = (tmp_path / "flipped" / "flight" / log).read_text()
        assert f"camera mount flipped in ibvs {program}" in text  # the error was everywhere
    f0, f1, closest = _errors(flipped)
    assert f0 == pytest.approx(initial, abs=0.3)
    # it never arrives: over the whole window it gets no closer than half its starting
    # error (seed 0: it never gets closer than where it started, 3.21 m)
    print(f"healthy {h0:.2f} -> {h1:.2f} m, flipped {f0:.2f} -> {f1:.2f} m "
          f"(closest {closest:.2f} m)")
    assert closest > 0.5 * f0, (f0, closest)  # not even half way, where the healthy one arrives
    assert not (flipped.summary or {}).get("converged", False)
