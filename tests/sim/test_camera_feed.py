"""The stand-in's camera feed with `[camera_realism]` (docs/CAMERA.md "Timing"): frames stamped
at their exposure's middle on the camera grid, arriving after the latency with jitter, late
or lost, always in order and never before their last row was read; centroids.csv per frame;
seeded runs repeat byte for byte; realism off is the ideal renderer's frames exactly."""

from __future__ import annotations

import numpy as np

from sim.camera.renderer import CameraRenderer
from sim.config import load_sim_config, updated
from sim.runner import Simulation
from sim.truth_log import CentroidLog

FALLING = {"spawn_ned_m": [0.1, 0.1, -2.0]}  # dropped from 2 m: the discs in view, moving


def _sim(tmp_path, seed: int = 0, **realism) -> Simulation:
    cfg = updated(load_sim_config(), camera_realism=realism, scenario=FALLING)
    return Simulation(cfg, seed=seed, lockstep=True, camera=True, open_links=False,
                      log_dir=tmp_path)


class _TimedLog(CentroidLog):
    """The centroid log, also noting the simulated time each frame was published at."""

    def __init__(self, path, sim: Simulation) -> None:
        super().__init__(path)
        self.sim = sim
        self.published: list[tuple[float, int, int]] = []  # (time s, seq, exposure us)

    def write(self, seq, exposure_us, truths) -> None:
        self.published.append((self.sim.t_s, seq, exposure_us))
        super().write(seq, exposure_us, truths)


def test_frames_arrive_in_order_after_their_readout_with_jitter_late_and_lost(tmp_path):
    sim = _sim(tmp_path, seed=4, late_frame_probability=0.3, late_frame_ms=30.0,
               drop_probability=0.1, latency_jitter_ms=5.0)
    log = _TimedLog(tmp_path / "timed.csv", sim)
    sim.feed.centroid_log = log
    try:
        sim.run(4.0)
    finally:
        sim.close()
    cfg = sim.cfg
    realism = cfg.camera_realism
    period_us = round(1e6 / cfg.camera.rate_hz)
    readout_s = realism.exposure_ms / 2000 + realism.line_time_us * 1e-6 * (
        cfg.camera.height_px - 1) / 2
    delay_s = sim.feed.frame_delay_s()  # latency (no pipelined peer here)
    times = [t for t, _, _ in log.published]
    seqs = [s for _, s, _ in log.published]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert times == sorted(times)  # in order, even behind a late frame
    for t, seq, exposure_us in log.published:
        assert exposure_us == seq * period_us  # the exposure's middle, on the camera grid
        age = t - exposure_us / 1e6
        assert age >= readout_s - 1e-9  # never before its last row was read
        assert age >= delay_s - realism.latency_jitter_ms / 1000 - 1e-9
    c = sim.counters
    assert c["frames_late"] > 0 and c["frames_lost_usb"] > 0
    exposed = 4.0 * cfg.camera.rate_hz
    # every exposure opened is published, lost, or still on its way (the last few)
    on_the_way = len(sim.feed.queue) + len(sim.feed._pending)
    assert abs(len(seqs) + c["frames_lost_usb"] + on_the_way - exposed) <= 1
    lost = c["frames_lost_usb"] / exposed
    assert 0.03 < lost < 0.2  # 10 % drawn over 100 frames (seeded)
    late_ages = [t - e / 1e6 for t, _, e in log.published]
    assert max(late_ages) >= delay_s + 0.030 - 0.005 - 1e-9  # a late one arrived late


def test_centroid_log_has_a_row_per_disc_per_published_frame(tmp_path):
    sim = _sim(tmp_path)
    try:
        sim.run(1.0)
    finally:
        sim.close()
    lines = (tmp_path / "centroids.csv").read_text().splitlines()
    assert lines[0] == "seq,exposure_us,target,u_px,v_px,radius_px,visible_fraction"
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) == 4 * sim.frames_published
    seen = [r for r in rows if r[3]]
    assert seen, "the discs are in view while falling from 2 m"
    for r in seen:
        assert 0 <= float(r[3]) < 640 and 0 <= float(r[4]) < 480
        assert float(r[5]) > 5 and 0 < float(r[6]) <= 1


def test_seeded_realistic_runs_repeat_byte_for_byte(tmp_path):
    runs = []
    for name in ("a", "b", "c"):
        sim = _sim(tmp_path / name, seed=1 if name != "c" else 2)
        try:
            sim.run(1.0)
            runs.append(((tmp_path / name / "centroids.csv").read_bytes(),
                         sim.last_frame[2].copy()))
        finally:
            sim.close()
    assert runs[0][0] == runs[1][0] and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][1], runs[2][1])


def test_realism_off_publishes_the_ideal_renderers_frames(tmp_path):
    """With `enabled = false` the feed renders exactly as the ideal camera does: the same
    images from the same seed at the same grid times (seeded tests keep their frames)."""
    seed = 3
    cfg = updated(load_sim_config(), camera_realism={"enabled": False}, scenario=FALLING)
    sim = Simulation(cfg, seed=seed, lockstep=True, camera=True, open_links=False)
    reference = CameraRenderer(cfg.camera, cfg.targets, np.random.default_rng(
        np.random.SeedSequence(seed).spawn(4)[2]), cfg.frames.noise_std)
    compared = 0
    last_seq = -1
    try:
        for _ in range(200):  # 0.5 s: 13 exposures
            sim.step()
            if sim.feed.queue and sim.feed.queue[-1][1] != last_seq:
                _, last_seq, exposure_us, image, _ = sim.feed.queue[-1]
                # the ideal camera exposes at the first physics step on or after the grid
                assert 0 <= exposure_us - last_seq * 40_000 <= 2500
                want = reference.render(sim.truth.position_ned, sim.truth.quat_wxyz)
                assert np.array_equal(image, want)
                compared += 1
    finally:
        sim.close()
    assert compared >= 12
