"""The demo's pure parts, without flying: the generated config, the scoring, bad options."""

from __future__ import annotations

import contextlib
import functools
import json
from pathlib import Path

import numpy as np
import pytest

from sim.demo.analysis import CompanionLog, Truth, summarize
from sim.demo.flight_config import flight_config
from sim.demo.ports import Ports, choose_ports
from sim.demo.spec import FlightSpec, gains_file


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
    assert (cfg.gains.k, cfg.gains.sigma, cfg.gains.c, cfg.gains.lambda_) == (0.9, 0.03, 3.0,
                                                                             0.05)
    # the extensions of the tuned profile (docs/SHAPING.md, docs/GAINS.md 7)
    assert cfg.estimator.freeze_adaptation_when_saturated
    assert cfg.estimator.flow_estimator == "imu" and not cfg.estimator.input_gain_from_imu
    assert cfg.approach.enabled and cfg.approach.rhohat_from_plan and cfg.integral.enabled
    assert cfg.limits.max_tilt_deg == 20.0


def test_spec_tables_merge_into_the_generated_tables(tmp_path):
    """A spec table given as a dotted name or with a sub-table merges key by key over the
    flight's own (here the GCS stream rates and the API link's ports)."""
    from sim.config import load_sim_config

    spec = FlightSpec(out_dir=tmp_path, tables={"links.api": {"bind_port": 15001},
                                                "telemetry": {"normal": {"ATTITUDE": 50.0}}})
    path = tmp_path / "flight.toml"
    path.write_text(flight_config(spec, Ports(), tmp_path, tmp_path / "c.sock"))
    cfg = load_sim_config(path)
    assert (cfg.links.api.bind_port, cfg.links.api.remote_port) == (15001, 14540)
    assert cfg.telemetry.normal == {"LOCAL_POSITION_NED": 10.0, "HEARTBEAT": 1.0,
                                    "ATTITUDE": 50.0}
    assert path.read_text().startswith("# Written by `ibvs demo`")


def test_a_flight_flies_the_realistic_camera_unless_asked_for_the_ideal_one(tmp_path):
    """The demo's default is the stand-in's realistic camera over MJPEG; `camera="ideal"`
    switches the defects off and sends raw frames, and a spec's own tables still win."""
    from sim.config import load_sim_config

    def frames_of(spec: FlightSpec):
        path = tmp_path / f"{spec.camera}.toml"
        path.write_text(flight_config(spec, Ports(), tmp_path, tmp_path / "c.sock"))
        cfg = load_sim_config(path)
        return cfg.camera_realism.enabled, cfg.frames.encoding

    assert frames_of(FlightSpec(out_dir=tmp_path)) == (True, "mjpeg")
    assert frames_of(FlightSpec(out_dir=tmp_path, camera="ideal")) == (False, "raw")
    assert frames_of(FlightSpec(out_dir=tmp_path, camera="ideal",
                                tables={"frames": {"encoding": "mjpeg"}})) == (False, "mjpeg")
    with pytest.raises(ValueError, match="camera must be one of realistic, ideal"):
        FlightSpec(out_dir=tmp_path, camera="fisheye").check()


def test_unknown_gains_are_a_clear_error():
    with pytest.raises(ValueError, match="neither 'tuned', 'paper', 'unshaped' nor a "):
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


def test_the_start_sets_the_spawn_and_the_takeoff_height(tmp_path):
    from sim.config import load_sim_config

    spec = FlightSpec(out_dir=tmp_path, start_ned_m=(-1.25, 0.5, -3.5))
    path = tmp_path / "flight.toml"
    path.write_text(flight_config(spec, Ports(), tmp_path, tmp_path / "c.sock"))
    assert load_sim_config(path).scenario.spawn_ned_m == [-1.25, 0.5, 0.0]
    assert spec.takeoff_altitude_m() == 3.5
    default = FlightSpec(out_dir=tmp_path)
    assert default.start_ned_m == (2.0, 1.5, -3.0) and default.takeoff_altitude_m() == 3.0


def test_bad_starts_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="start_ned_m must be 3 finite numbers"):
        FlightSpec(out_dir=tmp_path, start_ned_m=(0.0, float("nan"), -3.0)).check()
    with pytest.raises(ValueError, match="takeoff height must be 0.5..100 m"):
        FlightSpec(out_dir=tmp_path, start_ned_m=(0.0, 0.0, 0.2)).check()


def test_commands_are_paced_only_under_link_faults(tmp_path):
    assert not FlightSpec(out_dir=tmp_path).paces_commands()
    lossy = FlightSpec(out_dir=tmp_path, tables={"faults": {"mavlink_loss": 0.1}})
    assert lossy.paces_commands()
    assert FlightSpec(out_dir=tmp_path, tables={"faults": {"mavlink_delay_ms": 30.0}},
                      ).paces_commands()
    assert not FlightSpec(out_dir=tmp_path, tables={"faults": {"frame_drop": 0.1}},
                          ).paces_commands()
    assert not FlightSpec(out_dir=tmp_path, tables={"faults": {"mavlink_loss": 0.1}},
                          pace_commands=False).paces_commands()


def test_leaving_offboard_is_judged_from_heartbeats_after_engagement():
    from sim.demo.plan import OFFBOARD_MODES
    from sim.demo.telemetry import Telemetry

    o = Telemetry(say=lambda _text: None)
    o.mode, o.mode_seen_t, o.mode_log = "hold", 8.0, [(3.0, "takeoff"), (5.0, "hold")]
    # engaged at 9 s; the HEARTBEAT that showed OFFBOARD was lost: nothing seen since
    assert o.first_mode_since(9.0, exclude=OFFBOARD_MODES) is None
    o.mode, o.mode_seen_t = "offboard", 10.0
    o.mode_log.append((10.0, "offboard"))  # the next one shows it: fine
    assert o.first_mode_since(9.0, exclude=OFFBOARD_MODES) is None
    o.mode, o.mode_seen_t = "hold", 11.0
    o.mode_log.append((11.0, "hold"))  # then the autopilot really left offboard
    assert o.first_mode_since(9.0, exclude=OFFBOARD_MODES) == (11.0, "hold")
    # still in the old mode in a HEARTBEAT after the engagement: left (never entered)
    o.mode, o.mode_seen_t, o.mode_log = "hold", 9.5, [(5.0, "hold")]
    assert o.first_mode_since(9.0, exclude=OFFBOARD_MODES) == (9.5, "hold")


def test_summary_ignores_failsafes_after_the_scored_window():
    t = np.arange(0.0, 30.0, 0.01)
    pos = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    landing = "companion at 28.98 s: depth estimate 0.30 m outside [0.3, 30.0] m"
    log = CompanionLog(records=[], t_engaged=1.0, t_disengaged=None, engagements=1,
                       failsafes=[landing], frames=np.zeros((0, 3)),
                       failsafe_events=((28.98, landing),))
    assert summarize(_truth(t, pos), log, t_end=28.0)["failsafes"] == []
    assert summarize(_truth(t, pos), log, t_end=29.5)["failsafes"] == [landing]


def test_the_demo_fails_when_the_scores_say_not_converged():
    from types import SimpleNamespace

    from sim.demo.command import _verdict

    good = {"converged": True, "final_position_error_m": 0.01, "settling_time_s": 9.0,
            "failsafes": [], "ground_contact": False}
    assert _verdict(SimpleNamespace(ok=True, failure=None, summary=good)) is None
    assert _verdict(SimpleNamespace(ok=False, failure="the stand-in exited", summary=good)) == (
        "the stand-in exited")
    held = {**good, "converged": False, "failsafes": ["companion at 20.00 s: targets lost"]}
    text = _verdict(SimpleNamespace(ok=True, failure=None, summary=held))
    assert "not converged" in text and "targets lost" in text
    assert "not scored" in _verdict(SimpleNamespace(ok=True, failure=None, summary=None))


class _QuietPeer:
    """A PlanPeer without sockets or processes: the plan's timing only."""

    lockstep = True
    probe = None

    def __init__(self) -> None:
        from sim.demo.telemetry import Telemetry

        self.telemetry = Telemetry(say=self.say)
        self.said: list[str] = []

    def say(self, text: str) -> None:
        self.said.append(text)

    def command_started(self, requests_before=None) -> None:
        pass

    def pilot_mode(self, name: str) -> None:
        pass

    def kill_companion(self) -> None:
        pass

    def kill_standin(self) -> None:
        pass


def _plan(tmp_path, **spec_kw):
    from sim.demo.plan import Plan

    return Plan(FlightSpec(out_dir=tmp_path, **spec_kw), tmp_path / "c.sock", _QuietPeer())


def test_the_plan_acknowledges_ahead_only_where_it_cannot_act(tmp_path):
    """In lockstep the orchestrator acknowledges up to the next point of a fixed 0.2 s grid
    (sim.demo.plan.LOOK_AHEAD_S) while the plan only watches, so the stand-in need not
    wait for it every tick; never past a time the plan acts at, and while a command runs
    only if its retries are not paced by the wall clock."""
    from sim.demo.spec import PlanEvent

    tick = 0.02
    plan = _plan(tmp_path, servo_s=12.0, events=[PlanEvent(6.0, "pilot_mode", "hold")])
    assert plan.quiet_ticks(0.0, tick) == 10  # boot: up to 0.2 s
    assert plan.quiet_ticks(1.9, tick) == 5  # ... but it arms at 2.0 s
    plan.phase, plan.phase_t = "climb", 3.22
    assert plan.quiet_ticks(3.22, tick) == 9  # the grid point 3.4 s, whatever the entry
    plan.phase = "arm"
    assert plan.quiet_ticks(4.0, tick) == 0  # about to send a command
    plan.phase_t = 4.5  # ... or waiting to retry one at 4.5 s
    assert plan.quiet_ticks(4.0, tick) == 10 and plan.quiet_ticks(4.4, tick) == 5
    plan.phase, plan.engaged_at = "servo", 10.0
    assert plan.quiet_ticks(15.9, tick) == 5  # the event at 16.0 s
    plan.pending_events = []
    assert plan.quiet_ticks(21.9, tick) == 5  # the end of the servo phase at 22.0 s
    plan.phase, plan.call = "arm", object()  # a command under way: its effect at the grid
    assert plan.quiet_ticks(15.0, tick) == 10
    assert plan.quiet_ticks(15.0, tick, during_call=False) == 0  # paced: every tick


@contextlib.contextmanager
def _control_server(path, handlers):
    """A real ControlServer with `handlers` (op -> async fn(server, args)) on its own event
    loop in a thread, as the companion's is in its own process."""
    import asyncio
    import threading

    from companion.link.control_socket import ControlServer

    ready, state = threading.Event(), {}

    async def serve():
        server = ControlServer(path)
        for op, fn in handlers.items():
            server.register(op, functools.partial(fn, server))
        await server.start()
        state["stop"] = asyncio.Event()
        ready.set()
        await state["stop"].wait()
        await server.close()

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_until_complete, args=(serve(),), daemon=True)
    thread.start()
    assert ready.wait(10.0)
    try:
        yield loop
    finally:
        loop.call_soon_threadsafe(state["stop"].set)
        thread.join(10.0)


def test_the_probe_reads_the_companion_status_and_waits_bounded(tmp_path):
    """sim/demo/probe.py against a real ControlServer: the last step's time and the count
    of acting requests, and a wait that gives up."""
    import asyncio

    from sim.demo.probe import CompanionProbe

    state = {"last_step_t": 1.0}
    path = tmp_path / "c.sock"

    async def status(server, _args):
        return {"companion": {**state, "control_requests": server.requests_dispatched}}

    async def arm(_server, _args):
        return {}

    with _control_server(path, {"status": status, "arm": arm}) as loop:
        probe = CompanionProbe(path)
        try:
            assert probe.control_requests() == 0  # status requests are not counted
            assert probe.wait_stepped(1.0, 1.0)
            assert not probe.wait_stepped(1.02, 0.05) and probe.timeouts == 1
            state["last_step_t"] = 1.02
            assert probe.wait_stepped(1.02, 1.0)
            asyncio.run_coroutine_threadsafe(server_request(path, "arm"), loop).result(10.0)
            assert probe.wait_dispatched(0, 1.0) and probe.control_requests() == 1
        finally:
            probe.close()
    assert CompanionProbe(tmp_path / "nobody.sock").status() is None


async def server_request(path, op):
    from companion.link.control_socket import ControlClient

    async with ControlClient(path) as client:
        return await client.request(op)


def _call(command, path):
    from sim.demo.plan_commands import CompanionCall

    call = CompanionCall(command, path, t_sim=2.0)
    call.start()
    call.join(20.0)
    assert not call.is_alive()
    return call.outcome


def test_the_plans_commands_reach_the_companion_and_report_as_ibvs_does(tmp_path):
    """sim/demo/plan_commands.py: each plan command is one typed request to the companion;
    its outcome is the exit code and line `ibvs` gives (0 accepted and confirmed, 3 refused,
    4 not confirmed, 5 no companion)."""
    from companion.link.control_socket import ControlRefused
    from companion.link.mavlink_link import CMD_COMPONENT_ARM_DISARM, CommandResult
    from sim.demo import plan_commands as cmd

    path = tmp_path / "c.sock"
    seen = []

    async def arm(_server, args):
        seen.append(("arm", args))
        return CommandResult(CMD_COMPONENT_ARM_DISARM, 0, 1, 0.1, confirmed=True,
                             detail="armed").to_dict()

    async def takeoff(_server, args):
        seen.append(("takeoff", args))
        return CommandResult(22, 0, 1, 0.1, confirmed=False, detail="still on the ground"
                             ).to_dict()

    async def engage(_server, _args):
        raise ControlRefused("the targets are not in view")

    with _control_server(path, {"arm": arm, "takeoff": takeoff, "engage": engage}):
        armed = _call(cmd.arm(), path)
        climb = _call(cmd.takeoff(3.14159265), path)
        refused = _call(cmd.engage(), path)
    assert (armed.code, armed.line) == (0, "OK: COMPONENT_ARM_DISARM: ACCEPTED (armed)")
    assert climb.code == 4 and climb.line.startswith("TIMED OUT:")
    assert refused.code == 3 and "targets are not in view" in refused.line
    # the height as `ibvs takeoff --alt 3.14159` carries it
    assert seen == [("arm", {"force": False}), ("takeoff", {"alt_m": 3.14159})]
    assert cmd.takeoff(3.14159265).label == "takeoff --alt 3.14159"
    gone = _call(cmd.mode("land"), path)
    assert gone.code == 5 and gone.line.startswith("COMPANION:")
