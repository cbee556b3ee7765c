"""The stand-in's camera feed: exposures at the camera rate, rendered from the ground truth,
held for the camera latency and then published (raw-frame server, MJPEG live view), with the
frame-drop, occlusion and dead-camera faults (docs/STANDIN.md)."""

from __future__ import annotations

from collections import Counter
from typing import Protocol

import numpy as np

from sim.config import SimConfig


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
        self.queue: list[tuple[float, int, int, np.ndarray]] = []  # rendered, not published
        self._frame_period_us = int(round(1e6 / cfg.camera.rate_hz))
        self._next_exposure_us = 0

    def open(self, seed_seq: np.random.SeedSequence, serve: bool, lockstep: bool) -> None:
        """Build the renderer(s); with `serve`, start the frame server and live view."""
        from sim.camera.renderer import CameraRenderer

        cam_rng = np.random.default_rng(seed_seq)
        noise = self.cfg.frames.noise_std
        self.renderer = CameraRenderer(self.cfg.camera, self.cfg.targets, cam_rng, noise)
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
            self.occluded_renderer = CameraRenderer(
                self.cfg.camera, targets, np.random.default_rng(seed_seq.spawn(1)[0]), noise)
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

    def close(self) -> None:
        """Stop the frame server and the live view (if they were started)."""
        servers, self.frame_server, self.mjpeg = (self.frame_server, self.mjpeg), None, None
        for server in servers:
            if server is not None:
                server.close()

    def due(self, now_us: int) -> bool:
        """Whether a frame is due now (an exposure or the release of a latent one)."""
        return self.renderer is not None and (now_us >= self._next_exposure_us
                                              or bool(self.queue))

    def step(self, t_s: float, truth) -> None:
        """Expose a frame if one is due, publish those whose latency has passed."""
        t_us = int(round(t_s * 1e6))
        if t_us >= self._next_exposure_us:
            self._next_exposure_us += self._frame_period_us
            seq = self._frame_seq
            self._frame_seq += 1
            f = self.cfg.faults
            if f.camera_stop_s is not None and t_s >= f.camera_stop_s:
                self.counters["frames_camera_stopped_fault"] += 1
            elif f.frame_drop > 0 and self._frame_rng.random() < f.frame_drop:
                self.counters["frames_dropped_fault"] += 1
            else:
                renderer = self.renderer
                if self.occluded_renderer is not None and (
                        f.occlude_start_s <= t_s < f.occlude_end_s):
                    renderer = self.occluded_renderer
                    self.counters["frames_occluded_fault"] += 1
                image = renderer.render(truth.position_ned, truth.quat_wxyz)
                release = t_s + self.frame_delay_s()
                self.queue.append((release, seq, t_us, image))
        while self.queue and self.queue[0][0] <= t_s + 1e-9:
            _, seq, exp_us, image = self.queue.pop(0)
            self.frames_published += 1
            self.last_published_seq = seq
            if self.frame_server is not None:
                self.frame_server.publish(image, exp_us, seq)
            if self.mjpeg is not None:
                self.mjpeg.publish(image)
            self.last_frame = (seq, exp_us, image)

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
