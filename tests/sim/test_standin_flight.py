"""The stand-in flying in its own physics, scripted without sockets (Simulation.inject).

Takeoff/hold/land, offboard attitude in PX4 semantics, GUIDED_NOGPS thrust semantics in the
ArduPilot dialect, and every fault on demand the stand-in owns (MAVLink loss/delay, frame
drops, camera latency, occlusion, pre-arm failure, heavier vehicle). Lockstep time, fixed
seeds: the results do not depend on the machine's load.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot.geometry import quat_from_euler
from sim.config import load_sim_config, updated
from sim.mavlink_io.links import Link, LinkFaults
from sim.runner import Simulation

pytestmark = pytest.mark.timeout(120)


def make_sim(dialect: str = "px4", camera: bool = False, seed: int = 0, **sections):
    cfg = updated(load_sim_config(), autopilot={"dialect": dialect})
    for name, changes in sections.items():
        cfg = updated(cfg, **{name: changes})
    return Simulation(cfg, seed=seed, lockstep=True, camera=camera, open_links=False)


def cmd(sim, command: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    out = sim.inject(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
    (ack,) = [m for m in out if m.get_type() == "COMMAND_ACK"]
    return ack.result


def stream(sim, seconds: float, q, thrust: float, mask: int = 7, dt: float = 0.02) -> None:
    """SET_ATTITUDE_TARGET at 50 Hz for `seconds` of simulated time."""
    for _ in range(int(round(seconds / dt))):
        sim.inject(mavlink.MAVLink_set_attitude_target_message(
            sim.ap.time_boot_ms, 1, 1, mask, [float(v) for v in q], 0.0, 0.0, 0.0, thrust),
            src=(1, 191))
        sim.run(dt)


def run_until(sim, predicate, max_s: float, dt: float = 0.05) -> bool:
    for _ in range(int(max_s / dt)):
        if predicate():
            return True
        sim.run(dt)
    return predicate()


LEVEL = (1.0, 0.0, 0.0, 0.0)


def test_takeoff_hold_land_disarm_px4():
    sim = make_sim()
    assert cmd(sim, 400, 1) == 0
    assert cmd(sim, 22, *[math.nan] * 7) == 0
    assert run_until(sim, lambda: sim.ap.mode.name == "hold", 8.0)
    assert sim.truth.position_ned[2] == pytest.approx(-2.5, abs=0.2)  # MIS_TAKEOFF_ALT
    sim.run(4.0)
    p = sim.truth.position_ned
    assert np.hypot(p[0] - 2.0, p[1] - 1.5) < 0.15 and p[2] == pytest.approx(-2.5, abs=0.15)
    assert cmd(sim, 21, 0, 0, 0, math.nan) == 0
    assert run_until(sim, lambda: not sim.ap.armed, 12.0)
    assert sim.truth.on_ground and abs(sim.truth.position_ned[2]) < 0.05
    assert sim.ap.mode.name == "hold"  # PX4 returns to Hold after the auto-disarm
    texts = sim.sent_texts()
    assert "Landing detected" in texts and "Disarmed by landing" in texts


def _px4_offboard_airborne(sim, thrust: float) -> None:
    stream(sim, 1.2, LEVEL, 0.0)  # the stream must exist > 1 s before the switch
    assert cmd(sim, 176, 1, 6, 0) == 0
    assert cmd(sim, 400, 1) == 0
    stream(sim, 2.0, LEVEL, thrust)


def test_px4_offboard_attitude_moves_the_vehicle_the_right_way():
    sim = make_sim()
    hover = sim.mc.true_hover_thrust()
    _px4_offboard_airborne(sim, hover + 0.1)
    assert sim.ap.mode.name == "offboard" and not sim.truth.on_ground
    tilt = math.radians(8)
    hold = hover / math.cos(tilt)
    stream(sim, 1.5, quat_from_euler(tilt, 0.0, 0.0), hold)  # roll right -> go east (+y)
    v = sim.truth.velocity_ned
    assert v[1] > 0.5 and abs(v[0]) < 0.3
    stream(sim, 1.5, quat_from_euler(0.0, -tilt, 0.0), hold)  # nose down -> go north
    assert sim.truth.velocity_ned[0] > 0.5
    roll_err = sim.truth.quat_wxyz - quat_from_euler(0.0, -tilt, 0.0)
    assert np.max(np.abs(roll_err)) < 0.02


def test_ardupilot_guided_nogps_thrust_is_climb_rate():
    sim = make_sim("ardupilot")
    assert cmd(sim, 176, 1, 20) == 0
    assert cmd(sim, 400, 1) == 0
    stream(sim, 3.0, LEVEL, 0.8)  # 0.8 -> climb at 0.6 * WPNAV_SPEED_UP = 1.5 m/s
    assert -sim.truth.velocity_ned[2] == pytest.approx(1.5, abs=0.2)
    stream(sim, 1.0, LEVEL, 0.5)  # 0.5 = hold altitude
    z0 = sim.truth.position_ned[2]
    stream(sim, 3.0, LEVEL, 0.5)
    assert sim.truth.position_ned[2] == pytest.approx(z0, abs=0.15)
    stream(sim, 2.0, LEVEL, 0.3)  # descend at 0.4 * WPNAV_SPEED_DN = 0.6 m/s
    assert sim.truth.velocity_ned[2] == pytest.approx(0.6, abs=0.15)


def test_ardupilot_guid_options_thrust_mode_and_timeout():
    sim = make_sim("ardupilot", autopilot={"dialect": "ardupilot",
                                           "params": {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 1.0}})
    assert cmd(sim, 176, 1, 20) == 0
    assert cmd(sim, 400, 1) == 0
    stream(sim, 2.0, LEVEL, 0.6)  # raw throttle above hover: climbs
    assert sim.truth.velocity_ned[2] < -0.3
    stream(sim, 0.5, quat_from_euler(0.15, 0.0, 0.0), 0.55)
    sim.run(2.0)  # no target for 2 s > GUID_TIMEOUT: level, hold altitude
    w, x, y, z = sim.truth.quat_wxyz
    assert abs(2 * (w * x + y * z)) < 0.02  # rolled back to level
    assert abs(sim.truth.velocity_ned[2]) < 0.3
    assert sim.ap.mode.name == "guided_nogps"


def test_heavier_vehicle_keeps_the_nominal_hover_parameter():
    sim = make_sim(physics={"mass_scale": 1.3})
    assert sim.ap.params.get("MPC_THR_HOVER") == pytest.approx(0.5)
    assert sim.mc.true_hover_thrust() > 0.6
    _px4_offboard_airborne(sim, 0.5)  # the nominal hover cannot lift it
    assert sim.truth.on_ground


def test_prearm_failure_fault():
    sim = make_sim(faults={"prearm_failure": "Resolve system health failures first"})
    assert cmd(sim, 400, 1) == 1  # TEMPORARILY_REJECTED
    assert any(t.startswith("Arming denied: Resolve") for t in sim.sent_texts())


def test_camera_rate_latency_drops_and_occlusion():
    sim = make_sim(camera=True, seed=3,
                   faults={"frame_drop": 0.3, "occlude_blobs": ["red"],
                           "occlude_start_s": 1.0, "occlude_end_s": 2.0},
                   camera_realism={"enabled": False})  # the ideal camera: no losses of its own
    sim.run(4.0)
    dropped = sim.counters["frames_dropped_fault"]
    # 25 Hz for 4 s, both ends included
    assert dropped + sim.frames_published + len(sim.feed.queue) == 101
    assert 15 <= dropped <= 45  # 30 % of 100 frames, seeded
    assert 0 < sim.counters["frames_occluded_fault"] <= 25
    seq, exposure_us, image = sim.last_frame
    latency_s = sim.cfg.camera.latency_ms / 1000
    assert sim.t_s - exposure_us / 1e6 >= latency_s - 1e-9  # published after its latency
    assert image.shape == (480, 640, 3)


class _Recorder(Link):
    def __init__(self, faults):
        super().__init__(0, "test", "onboard", 1, 1, faults, seed=5)
        self.wire: list[tuple[float, bytes]] = []
        self.now = 0.0

    def _transmit(self, buf: bytes) -> None:
        self.wire.append((self.now, buf))


def test_mavlink_loss_and_delay_faults_are_seeded():
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3)
    runs = []
    for _ in range(2):
        link = _Recorder(LinkFaults(loss=0.2, delay_ms=50.0, jitter_ms=10.0))
        for i in range(1000):
            link.now = i * 0.01
            link.send(hb, link.now)
            link.flush(link.now)
        link.now = 20.0
        link.flush(20.0)
        runs.append(link.wire)
        sent = link.counters["tx_messages"]
        lost = link.counters["tx_dropped_fault"]
        assert sent == 1000 and 150 < lost < 250
        assert len(link.wire) == sent - lost
    assert runs[0] == runs[1]  # same seed, same losses and delays
    # the delay is in simulated time: 50 ms plus up to 10 ms of jitter
    link = _Recorder(LinkFaults(delay_ms=50.0, jitter_ms=10.0))
    link.send(hb, 0.0)
    link.flush(0.0499)
    assert link.wire == []
    link.flush(0.0601)
    assert len(link.wire) == 1


def test_loss_verdicts_do_not_shift_when_a_peer_adds_frames_at_wall_clock_moments():
    """Each frame's fate is its own (a keyed hash of seed, link, direction, time and the frame
    without its sequence number): the companion's wall-clock HEARTBEATs, landing at a
    different tick in every run, used to take draws from a shared generator and change which
    of the other frames were lost."""
    att = [mavlink.MAVLink_attitude_message(i * 10, 0.01 * i, 0.0, 0.0, 0.0, 0.0, 0.0)
           for i in range(500)]
    hb = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)

    def survivors(extra_every: int | None) -> list[bytes]:
        link = _Recorder(LinkFaults(loss=0.3))
        for i, msg in enumerate(att):
            link.now = i * 0.01
            if extra_every and i % extra_every == 0:
                link.send(hb, link.now)  # shifts the sequence numbers of all that follows
            link.send(msg, link.now)
        parsed = mavlink.MAVLink(None).parse_buffer(b"".join(buf for _t, buf in link.wire))
        return [m.get_payload() for m in parsed if m.get_type() == "ATTITUDE"]

    plain, with_heartbeats = survivors(None), survivors(7)
    assert plain == with_heartbeats
    assert 0.6 * 500 < len(plain) < 0.8 * 500  # 30 % lost, give or take


def test_wire_faults_for_client_tests():
    sim = make_sim(faults={"no_ack_commands": [400], "forced_results": {"176": 4},
                           "ack_wrong_target": True, "offboard_min_stream_s": 3.0})
    out = sim.inject(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert sim.ap.armed and not [m for m in out if m.get_type() == "COMMAND_ACK"]
    sim.inject(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    out = sim.inject(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 6, 0, 0, 0, 0))
    (ack,) = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert ack.result == 4 and (ack.target_system, ack.target_component) == (99, 99)
    assert sim.ap.mode.name == "hold"  # forced result: not executed
    stream(sim, 1.5, LEVEL, 0.0)
    assert not sim.ap.stream_fresh()  # needs 3 s of stream with this fault
    stream(sim, 1.6, LEVEL, 0.0)
    assert sim.ap.stream_fresh()


def test_heartbeat_gap_suppressed_messages_and_mavlink1_only():
    sim = make_sim(faults={"heartbeat_gap_start_s": 1.0, "heartbeat_gap_end_s": 4.0})
    sim.run(5.0)
    assert sim.counters["heartbeats_suppressed_fault"] == 3  # t = 1, 2, 3 s
    link = _Recorder(LinkFaults())
    link.configure_output(["HOME_POSITION"], mavlink1_only=True)
    link.send(mavlink.MAVLink_home_position_message(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
              0.0)
    link.send(mavlink.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3), 0.0)
    link.send(mavlink.MAVLink_setup_signing_message(1, 1, [0] * 32, 0), 0.0)  # id 256
    assert len(link.wire) == 1 and link.wire[0][1][0] == 0xFE  # v1 magic
    assert link.counters["tx_suppressed_fault"] == 1
    assert link.counters["tx_not_in_mavlink1"] == 1


def test_return_to_launch_climbs_flies_home_and_lands():
    sim = make_sim(autopilot={"dialect": "px4", "params": {"RTL_RETURN_ALT": 4.0}})
    assert cmd(sim, 400, 1) == 0
    assert cmd(sim, 22, *[math.nan] * 7) == 0
    assert run_until(sim, lambda: sim.ap.mode.name == "hold", 8.0)
    sim.ap.home_ned = np.array([0.5, 0.5, 0.0])  # pretend home is elsewhere
    assert cmd(sim, 20) == 0
    assert run_until(sim, lambda: sim.truth.position_ned[2] < -3.7, 8.0)  # climb first
    assert run_until(sim, lambda: not sim.ap.armed, 40.0)
    p = sim.truth.position_ned
    assert np.hypot(p[0] - 0.5, p[1] - 0.5) < 0.35 and sim.truth.on_ground


def test_bench_standin_reports_its_figures():
    from sim.bench import bench_standin

    figures = bench_standin(sim_seconds=1.0, repeats=1)
    # the camera really rendered at 25 Hz: 25 exposures in the second, the last arriving
    # 40 +- 3 ms after its exposure (the realistic camera's jitter may carry it past the end)
    # and one in 50 late or one in 200 lost (seeded)
    assert 23 <= figures["frames"] <= 25
    assert figures["realtime_factor_with_camera_25hz"] > 0
    assert figures["realtime_factor_without_camera"] > 0
    for case in ("with_camera_25hz", "ideal_camera_25hz", "without_camera"):
        total = figures[f"cpu_ms_per_sim_s_hovering_{case}"]
        parts = figures[f"cpu_ms_per_sim_s_hovering_{case}_parts"]
        assert set(parts) >= {"plant", "links", "camera", "log", "lockstep"}
        assert min(parts.values()) >= 0
        # the loop's thread is part of the process: its parts (each rounded to 0.1 ms)
        # add up to no more than the process's CPU time of the same run
        assert sum(parts.values()) <= total + 0.05 * len(parts) + 0.05


def test_px4_offboard_velocity_and_position_targets():
    sim = make_sim()

    def target(mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
        return mavlink.MAVLink_set_position_target_local_ned_message(
            sim.ap.time_boot_ms, 1, 1, 1, mask, *pos, *vel, 0, 0, 0, 0.0, 0.0)

    assert cmd(sim, 400, 1) == 0
    assert cmd(sim, 22, *[math.nan] * 7) == 0
    assert run_until(sim, lambda: sim.ap.mode.name == "hold", 8.0)
    velocity_only = 0b111 | 0b111000000 | 2048  # ignore position, acceleration, yaw rate
    for _ in range(60):  # 1.2 s of velocity targets at 50 Hz, then switch
        sim.inject(target(velocity_only, vel=(0.5, 0.0, 0.0)), src=(1, 191))
        sim.run(0.02)
    assert cmd(sim, 176, 1, 6, 0) == 0
    for _ in range(100):
        sim.inject(target(velocity_only, vel=(0.5, 0.0, 0.0)), src=(1, 191))
        sim.run(0.02)
    assert sim.truth.velocity_ned[0] == pytest.approx(0.5, abs=0.15)
    position_only = 0b111000 | 0b111000000 | 2048
    for _ in range(300):
        sim.inject(target(position_only, pos=(1.0, 1.0, -2.0)), src=(1, 191))
        sim.run(0.02)
    assert np.allclose(sim.truth.position_ned, [1.0, 1.0, -2.0], atol=0.15)
