"""The stand-in's camera feed: exposures at the camera rate, rendered from the ground truth,
held for the camera latency and then published (raw-frame server, MJPEG live view), with the
frame-drop, occlusion and dead-camera faults (docs/STANDIN.md).

With `[camera_realism]` on (docs/CAMERA.md), exposure k's middle (of the middle row) is at
k / rate_hz, and that is the frame's `exposure_us`; the feed records the true pose at every
physics step from a little before the exposure's first row starts until its last row ends,
then renders it from those poses (`sim.camera.realistic_renderer`). It arrives after
camera.latency_ms from the exposure's middle, plus a uniform jitter, sometimes late by
late_frame_ms, or is lost on the way (drop_probability). Frames arrive in order: one that
would overtake a late predecessor waits for it (as frames queue behind a stalled USB
transfer), and none arrives before its last row was read. Every published frame's disc
centroid truth goes to the centroid log (`sim.truth_log.CentroidLog`) when there is one.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Protocol

import numpy as np

from sim.camera.disc_exposure import DiscTruth
from sim.camera.pose_track import PoseTrack
from sim.config import SimConfig
from sim.physics.state import POS, QUAT
from sim.truth_log import CentroidLog

# Pose recording starts this long before an exposure's first row (one physics step and more).
_RECORD_MARGIN_US = 5000


class PipelinedPeers(Protocol):
    """How many lockstep peers run one tick behind (sim.lockstep.Lockstep)."""

    pipelined_peers: int


class CameraFeed:
    """Renders and publishes frames; `step` is called after every physics step."""

    def __init__(self, cfg: SimConfig, lockstep: PipelinedPeers, counters: Counter[str],
                 frame_rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.lockstep = lockstep
        self.counters = counters
        self._frame_rng = frame_rng
        self.renderer = None
        self.occluded_renderer = None
        self.frame_server = None
        self.mjpeg = None
        self.frames_published = 0
        self.last_published_seq = -1  # what the lockstep TICK marker names
        self.last_frame: tuple[int, int, np.ndarray] | None = None
        self._frame_seq = 0
        # rendered, not published: (release s, seq, exposure us, image, disc truths)
        self.queue: list[tuple[float, int, int, np.ndarray, list[DiscTruth] | None]] = []
        self._frame_period_us = int(round(1e6 / cfg.camera.rate_hz))
        self._next_exposure_us = 0
        self.centroid_log: CentroidLog | None = None
        self._names = [b.name for b in cfg.targets.blobs]
        realism = cfg.camera_realism
        self.realism = realism if realism.enabled else None
        self.track = PoseTrack()
        self._pending: list[tuple[int, int, object]] = []  # (seq, middle us, renderer)
        self._timing_rng: np.random.Generator | None = None
        self._last_release_s = -math.inf
        self._lead_us = self._tail_us = 0
        if self.realism is not None:
            half_us = realism.exposure_ms * 500.0 + realism.line_time_us * (
                cfg.camera.height_px - 1) / 2.0
            self._tail_us = int(math.ceil(half_us))
            self._lead_us = self._tail_us + _RECORD_MARGIN_US

    def open(self, seed_seq: np.random.SeedSequence, serve: bool, lockstep: bool) -> None:
        """Build the renderer(s); with `serve`, start the frame server and live view."""
        cam_rng = np.random.default_rng(seed_seq)
        self.renderer = self._renderer(self.cfg.targets, cam_rng)
        f = self.cfg.faults
        if f.occlude_blobs:
            unknown = set(f.occlude_blobs) - {b.name for b in self.cfg.targets.blobs}
            if unknown:
                raise ValueError(f"faults.occlude_blobs: no such blob(s) {sorted(unknown)}")
            visible = [b for b in self.cfg.targets.blobs if b.name not in f.occlude_blobs]
            if not visible:
                # every blob hidden: a layout needs one disc, so put it far out of any view
                far = self.cfg.targets.blobs[0].model_copy(update={"x_m": 1e5, "y_m": 1e5})
                visible = [far]
            targets = self.cfg.targets.model_copy(update={"blobs": visible})
            self.occluded_renderer = self._renderer(
                targets, np.random.default_rng(seed_seq.spawn(1)[0]))
        if self.realism is not None:  # its own stream, whatever else was spawned
            self._timing_rng = np.random.default_rng(np.random.SeedSequence(
                seed_seq.entropy, spawn_key=(*seed_seq.spawn_key, 0x7469)))
        if serve and self.cfg.frames.port:
            from sim.camera.frame_server import FrameServer

            frames = self.cfg.frames
            self.frame_server = FrameServer("127.0.0.1", frames.port, lockstep=lockstep,
                                            encoding=frames.encoding,
                                            jpeg_quality=frames.jpeg_quality).start()
        if serve and self.cfg.frames.mjpeg_port:
            from companion.io.mjpeg import MjpegServer

            self.mjpeg = MjpegServer("127.0.0.1", self.cfg.frames.mjpeg_port,
                                     title="stand-in camera").start()

    def _renderer(self, targets, rng: np.random.Generator):
        if self.realism is None:
            from sim.camera.renderer import CameraRenderer

            return CameraRenderer(self.cfg.camera, targets, rng, self.cfg.frames.noise_std)
        from sim.camera.realistic_renderer import RealisticRenderer

        return RealisticRenderer(self.cfg.camera, targets, self.realism, rng)

    def close(self) -> None:
        """Stop the frame server and the live view (if they were started)."""
        servers, self.frame_server, self.mjpeg = (self.frame_server, self.mjpeg), None, None
        for server in servers:
            if server is not None:
                server.close()

    def due(self, now_us: int) -> bool:
        """Whether the feed has work now: an exposure (or its pose recording) or the release
        of a latent frame."""
        return self.renderer is not None and (
            now_us >= self._next_exposure_us - self._lead_us or bool(self.queue)
            or bool(self._pending))

    def step(self, t_s: float, truth) -> None:
        """Expose a frame if one is due, publish those whose latency has passed."""
        t_us = int(round(t_s * 1e6))
        if self.realism is None:
            self._expose_ideal(t_s, t_us, truth)
        else:
            self._expose_realistic(t_s, t_us, truth)
        while self.queue and self.queue[0][0] <= t_s + 1e-9:
            _, seq, exp_us, image, truths = self.queue.pop(0)
            self.frames_published += 1
            self.last_published_seq = seq
            if self.frame_server is not None:
                self.frame_server.publish(image, exp_us, seq)
            if self.mjpeg is not None:
                self.mjpeg.publish(image)
            if self.centroid_log is not None and truths is not None:
                self.centroid_log.write(seq, exp_us, self._all_discs(truths))
            self.last_frame = (seq, exp_us, image)

    def _faulted(self, t_s: float) -> bool:
        """Whether the exposure starting now is lost to a fault (counted)."""
        f = self.cfg.faults
        if f.camera_stop_s is not None and t_s >= f.camera_stop_s:
            self.counters["frames_camera_stopped_fault"] += 1
            return True
        if f.frame_drop > 0 and self._frame_rng.random() < f.frame_drop:
            self.counters["frames_dropped_fault"] += 1
            return True
        return False

    def _renderer_at(self, t_s: float):
        f = self.cfg.faults
        if self.occluded_renderer is not None and f.occlude_start_s <= t_s < f.occlude_end_s:
            self.counters["frames_occluded_fault"] += 1
            return self.occluded_renderer
        return self.renderer

    def _expose_ideal(self, t_s: float, t_us: int, truth) -> None:
        """The ideal camera: an instantaneous exposure at the grid time."""
        if t_us < self._next_exposure_us:
            return
        self._next_exposure_us += self._frame_period_us
        seq = self._frame_seq
        self._frame_seq += 1
        if self._faulted(t_s):
            return
        renderer = self._renderer_at(t_s)
        image = renderer.render(truth.position_ned, truth.quat_wxyz)
        truths = None
        if self.centroid_log is not None:
            truths = [DiscTruth(v.name, v.centroid_px, math.sqrt(v.full_area_px / math.pi),
                                v.area_px / v.full_area_px if v.full_area_px > 0 else 0.0)
                      for v in renderer.last_projections]
        self.queue.append((t_s + self.frame_delay_s(), seq, t_us, image, truths))

    def _expose_realistic(self, t_s: float, t_us: int, truth) -> None:
        """Record the pose; open exposures as their recording starts, render those whose
        last row has been read, and queue them with their delivery delay."""
        f = truth.floats  # plain floats (POS, VEL, QUAT, ...): no arrays per physics step
        self.track.add(t_s, f[POS], f[QUAT])
        while t_us >= self._next_exposure_us - self._lead_us:
            mid_us = self._next_exposure_us
            self._next_exposure_us += self._frame_period_us
            seq = self._frame_seq
            self._frame_seq += 1
            if not self._faulted(mid_us / 1e6):
                self._pending.append((seq, mid_us, self._renderer_at(mid_us / 1e6)))
        while self._pending and t_us >= self._pending[0][1] + self._tail_us:
            seq, mid_us, renderer = self._pending.pop(0)
            frame = renderer.render(self.track, mid_us / 1e6)
            release = self._arrival_s(mid_us / 1e6)
            if release is None:
                continue
            self.counters["frame_subexposures"] += frame.subframes
            # never before the last row was read (now), never before its predecessor
            release = max(release, t_s, self._last_release_s)
            self._last_release_s = release
            self.queue.append((release, seq, mid_us, frame.image, frame.truths))

    def _arrival_s(self, mid_s: float) -> float | None:
        """When a frame exposed around mid_s arrives (jitter, late), None when it is lost."""
        cfg = self.realism
        rng = self._timing_rng
        assert cfg is not None and rng is not None
        draws = rng.random(3)  # always three: one frame's fate never shifts another's
        if draws[0] < cfg.drop_probability:
            self.counters["frames_lost_usb"] += 1
            return None
        delay_s = self.frame_delay_s() + cfg.latency_jitter_ms / 1000.0 * (2 * draws[1] - 1)
        if draws[2] < cfg.late_frame_probability:
            self.counters["frames_late"] += 1
            delay_s += cfg.late_frame_ms / 1000.0
        return mid_s + max(delay_s, 0.0)

    def _all_discs(self, truths: list[DiscTruth]) -> list[DiscTruth]:
        """Every configured disc, in order; those the renderer did not draw (occluded) unseen."""
        by_name = {t.name: t for t in truths}
        return [by_name.get(name, DiscTruth(name, None, 0.0, 0.0)) for name in self._names]

    def frame_delay_s(self) -> float:
        """From exposure to publication: the camera's latency, less one tick when a peer is
        pipelined, since that peer's answer takes effect one tick after it saw the frame;
        so exposure to actuation stays the configured latency (never published before the
        exposure, though)."""
        latency_s = self.cfg.camera.latency_ms / 1000.0
        if self.lockstep.pipelined_peers:
            return max(0.0, latency_s - self.cfg.lockstep.tick_ms / 1000.0)
        return latency_s

    def publish_tick(self, t_us: int, flush: bool) -> None:
        """The end-of-tick record on the frame stream (lockstep), after the tick's frames;
        with `flush`, wait (bounded) until clients hold every byte."""
        if self.frame_server is None:
            return
        self.frame_server.publish_tick(t_us)
        if flush:
            self.frame_server.flush(1.0)
