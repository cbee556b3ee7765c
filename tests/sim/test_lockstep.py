"""Lockstep (docs/LOCKSTEP.md): a scripted peer gates the ticks; same seed -> same bytes.

The peer is a deterministic script over a raw UDP socket and pymavlink's parser: it joins,
answers every TICK marker with a SET_ATTITUDE_TARGET stamped with the tick's time, switches
to OFFBOARD and arms on fixed ticks, and finally goes silent, so the stand-in drops it and
the offboard-loss failsafe fires in simulated time.
"""

from __future__ import annotations

import random
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from standin_harness import RunningSim

from companion.wire import lockstep as wire

pytestmark = pytest.mark.timeout(120)

SILENT_FROM_MS = 3000
RUN_S = 4.5


def named(fields: wire.NamedValueInt) -> mavlink.MAVLink_named_value_int_message:
    return mavlink.MAVLink_named_value_int_message(fields.time_boot_ms, fields.name_bytes,
                                                   fields.value)


class ScriptedPeer:
    JOIN = wire.Join.CLASSIC

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.parser = mavlink.MAVLink(None)
        self.standin = None
        self.ticks: list[int] = []
        self.markers_seen = 0

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.standin)
        self.mav.seq = (self.mav.seq + 1) % 256

    def messages(self):
        try:
            data, addr = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        self.standin = addr
        return self.parser.parse_buffer(data) or []

    def run(self, wall_limit_s: float = 60.0) -> None:
        deadline = time.monotonic() + wall_limit_s
        joined = False
        while time.monotonic() < deadline:
            for msg in self.messages():
                mtype = msg.get_type()
                if mtype == "HEARTBEAT" and not joined:
                    self.send(named(wire.join(self.JOIN)))
                elif mtype == "NAMED_VALUE_INT" and wire.is_lockstep(msg.name):
                    assert msg.value == 20  # tick_ms
                    joined = True
                elif mtype == "NAMED_VALUE_INT" and wire.is_tick(msg.name):
                    self.markers_seen += 1
                    if not self.on_tick(msg.time_boot_ms):
                        return

    def on_tick(self, t_ms: int) -> bool:
        """The deterministic flight script; False ends the peer (goes silent)."""
        if t_ms >= SILENT_FROM_MS:
            return False
        self.ticks.append(t_ms)
        if t_ms == 1200:
            self.send(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        if t_ms == 1300:
            self.send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        thrust = 0.0 if t_ms < 1300 else (0.62 if t_ms < 2200 else 0.49)
        # the acknowledgement comes last
        self.send(mavlink.MAVLink_set_attitude_target_message(
            t_ms, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust))
        return True


class PipelinedPeer(ScriptedPeer):
    """The same script as a pipelined peer: the stand-in runs one tick ahead,
    and this peer answers each marker after a random wall-clock pause, so its answers reach
    the stand-in at ever different moments of the next tick."""

    JOIN = wire.Join.PIPELINED

    def __init__(self, port: int, jitter_seed: int):
        super().__init__(port)
        self.rng = random.Random(jitter_seed)
        self.max_markers_ahead = 0

    def on_tick(self, t_ms: int) -> bool:
        answered = self.ticks[-1] if self.ticks else -20
        self.max_markers_ahead = max(self.max_markers_ahead, (t_ms - answered) // 20)
        time.sleep(self.rng.uniform(0.0, 0.004))
        return super().on_tick(t_ms)


def _lockstep_run(tmp_path, name: str, faults: dict | None = None, peer_factory=None,
                  tables_extra: dict | None = None):
    log_dir = tmp_path / name
    rs = RunningSim("px4", lockstep=True, seed=42, log_dir=log_dir, max_sim_s=RUN_S,
                    tables={"lockstep": {"wait_for_peers": 1, "join_timeout_s": 20.0,
                                         "peer_timeout_s": 1.0}, "faults": faults or {},
                            **(tables_extra or {})})
    peer = ScriptedPeer(rs.api_port) if peer_factory is None else peer_factory(rs.api_port)
    rs.start()
    try:
        peer.run()
        rs._thread.join(timeout=60)
        assert not rs.alive, "the lockstep run did not finish"
    finally:
        rs.stop()
        peer.sock.close()
    return rs, peer, (log_dir / "truth.csv").read_bytes()


def test_lockstep_peer_gates_time_and_runs_repeat_byte_for_byte(tmp_path):
    rs1, peer1, log1 = _lockstep_run(tmp_path, "a")
    # every tick up to the silence was offered to the peer, in order, 20 ms apart
    assert peer1.ticks == list(range(0, SILENT_FROM_MS, 20))
    sim = rs1.sim
    assert sim.counters["lockstep_peers_dropped"] == 1
    assert sim.t_s == pytest.approx(RUN_S)
    rows = log1.decode().splitlines()
    header = rows[0].split(",")
    mode_col, armed_col, fs_col = (header.index(c) for c in ("mode", "armed", "failsafe"))
    z_col = header.index("z_m")
    modes_seen = [r.split(",")[mode_col] for r in rows[1:]]
    assert "offboard" in modes_seen
    # the peer went silent at 3.0 s: after COM_OF_LOSS_T the failsafe holds
    last = rows[-1].split(",")
    assert last[mode_col] == "hold" and last[fs_col] == "1" and last[armed_col] == "1"
    assert min(float(r.split(",")[z_col]) for r in rows[1:]) < -0.3  # it flew

    rs2, peer2, log2 = _lockstep_run(tmp_path, "b")
    assert peer2.ticks == peer1.ticks
    assert log1 == log2, "two lockstep runs with the same seed differ"


def _first_row(log: bytes, column: str, value: str) -> float:
    rows = log.decode().splitlines()
    col = rows[0].split(",").index(column)
    return next(float(r.split(",")[0]) for r in rows[1:] if r.split(",")[col] == value)


def test_pipelined_peer_runs_one_tick_behind_and_repeats_byte_for_byte(tmp_path):
    """docs/LOCKSTEP.md "Pipelined peers": the stand-in simulates tick k+1 while the peer
    works on tick k, so its answers take effect exactly one tick (20 ms) later than a
    classic peer's, whenever they arrive: two runs with different wall-clock timing of the
    answers give the same bytes."""
    _rs, _peer, classic = _lockstep_run(tmp_path, "classic")
    rs1, peer1, log1 = _lockstep_run(tmp_path, "p1", peer_factory=lambda p: PipelinedPeer(p, 1))
    rs2, peer2, log2 = _lockstep_run(tmp_path, "p2", peer_factory=lambda p: PipelinedPeer(p, 2))
    assert peer1.ticks == list(range(0, SILENT_FROM_MS, 20)) == peer2.ticks
    # never more than one marker beyond the one being answered
    assert peer1.max_markers_ahead <= 2 and peer2.max_markers_ahead <= 2
    assert log1 == log2, "two pipelined lockstep runs with the same seed differ"
    # the arm command and the thrust step sent at tick 1300 act one tick later
    assert _first_row(log1, "armed", "1") == pytest.approx(_first_row(classic, "armed", "1")
                                                           + 0.02)
    assert _first_row(log1, "sp_thrust", "0.620000") == pytest.approx(
        _first_row(classic, "sp_thrust", "0.620000") + 0.02)
    assert rs1.sim.counters["lockstep_peers_dropped"] == 1  # the silence still drops it


def test_lockstep_without_peers_runs_free_and_deterministic(tmp_path):
    logs = []
    for name in ("a", "b"):
        rs = RunningSim("px4", lockstep=True, seed=7, log_dir=tmp_path / name, max_sim_s=2.0,
                        frames={"enabled": True, "port": 0, "mjpeg_port": 0},
                        camera_realism={"enabled": False})  # the ideal camera: no losses
        rs.start()
        rs._thread.join(timeout=60)
        rs.stop()
        assert rs.sim.frames_published == 50  # 25 Hz camera for 2 s
        logs.append((tmp_path / name / "truth.csv").read_bytes())
    assert logs[0] == logs[1]


class FramePeer(ScriptedPeer):
    """A peer that also reads the camera: on each marker, the frame the marker names."""

    def __init__(self, port: int, frame_port: int):
        super().__init__(port)
        from companion.io.camera_sources import SimSource

        self.source = SimSource("127.0.0.1", frame_port)
        self.frames: list[tuple[int, int, int]] = []  # (tick ms, seq, exposure us)

    def run(self, wall_limit_s: float = 60.0) -> None:
        deadline = time.monotonic() + wall_limit_s
        joined = False
        while time.monotonic() < deadline:
            for msg in self.messages():
                mtype = msg.get_type()
                if mtype == "HEARTBEAT" and not joined:
                    self.send(named(wire.join(self.JOIN)))
                elif mtype == "NAMED_VALUE_INT" and wire.is_lockstep(msg.name):
                    joined = True
                elif mtype == "NAMED_VALUE_INT" and wire.is_tick(msg.name):
                    t_ms = msg.time_boot_ms
                    if t_ms >= 1000:
                        self.send(named(wire.join(wire.Join.LEAVE)))
                        return
                    frame = self.source.frame_at_tick(t_ms * 1000, timeout_s=5.0)
                    if frame is not None:
                        assert frame.seq == msg.value  # the marker names the tick's frame
                        self.frames.append((t_ms, frame.seq, frame.exposure_us))
                    self.send(named(wire.tick_ack(t_ms)))


def test_lockstep_frames_reach_the_peer_stamped_and_in_order():
    from standin_harness import free_port

    frame_port = free_port(socket.SOCK_STREAM)
    rs = RunningSim("px4", lockstep=True, seed=5, max_sim_s=1.2,
                    frames={"enabled": True, "port": frame_port, "mjpeg_port": 0},
                    # the ideal camera: exactly the latency (no jitter, late or lost frames)
                    camera_realism={"enabled": False},
                    tables={"lockstep": {"wait_for_peers": 1, "join_timeout_s": 20.0,
                                         "peer_timeout_s": 2.0}})
    peer = FramePeer(rs.api_port, frame_port)
    rs.start()
    try:
        peer.run()
        rs._thread.join(timeout=60)
    finally:
        rs.stop()
        peer.source.close()
        peer.sock.close()
    latency_us = int(rs.cfg.camera.latency_ms * 1000)
    assert len(peer.frames) >= 20  # 25 Hz for about 1 s, each seen exactly once
    seqs = [s for _, s, _ in peer.frames]
    assert seqs == sorted(set(seqs)) and seqs[0] == 0
    for t_ms, _seq, exposure_us in peer.frames:
        # a frame is delivered after its latency, on the tick that publishes it
        assert t_ms * 1000 - exposure_us >= latency_us - 1
        assert t_ms * 1000 - exposure_us < latency_us + 20_000 + 2500
    assert rs.sim.counters["lockstep_peers_dropped"] == 0  # it left cleanly


def test_lockstep_with_mavlink_loss_and_delay_still_repeats(tmp_path):
    faults = {"mavlink_loss": 0.1, "mavlink_delay_ms": 15.0, "mavlink_jitter_ms": 10.0}
    rs1, peer1, log1 = _lockstep_run(tmp_path, "a", faults)
    assert peer1.ticks == list(range(0, SILENT_FROM_MS, 20))  # no tick lost to the fault
    assert rs1.sim.counters["lockstep_peers_dropped"] == 1  # only the final silence
    # 10 % of the 150 setpoints were lost on the way in (and still acknowledged their tick)
    assert 110 < rs1.sim.ap.counters["setpoints"] < 145
    rs2, peer2, log2 = _lockstep_run(tmp_path, "b", faults)
    assert log1 == log2


def _join(sim, mode: wire.Join) -> None:
    """A join or leave from 1/191, as if received on the API link."""
    msg = named(wire.join(mode))
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=1, srcComponent=191)
    sim.receive(msg, 0)


def test_frames_are_published_one_tick_early_for_a_pipelined_peer():
    """A pipelined peer's answer to a frame acts one tick after it saw the frame, so the
    stand-in publishes frames one tick before exposure + latency: exposure to actuation
    stays the configured camera latency (never earlier than the exposure)."""
    from sim.config import load_sim_config, updated
    from sim.runner import Simulation

    cfg = updated(load_sim_config(), camera={"latency_ms": 40.0})
    sim = Simulation(cfg, lockstep=True, open_links=False, camera=False)
    try:
        assert sim.feed.frame_delay_s() == pytest.approx(0.040)
        _join(sim, wire.Join.PIPELINED)
        assert sim.sync.pipelined_peers == 1
        assert sim.feed.frame_delay_s() == pytest.approx(0.020)
        _join(sim, wire.Join.LEAVE)
        assert sim.sync.pipelined_peers == 0 and sim.feed.frame_delay_s() == pytest.approx(0.040)
    finally:
        sim.close()
    short = Simulation(updated(cfg, camera={"latency_ms": 5.0}), lockstep=True,
                       open_links=False, camera=False)
    try:
        _join(short, 2)
        assert short.feed.frame_delay_s() == 0.0
    finally:
        short.close()
