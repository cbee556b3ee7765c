"""The stand-in's main loop: physics at a fixed step, autopilot, telemetry, camera, log.

One thread, one clock. Simulated time advances in physics steps (2.5 ms at 400 Hz); per
step: apply received messages, autopilot mode logic, flight controller, physics, then
telemetry due on each link, camera frames due, a ground-truth row. Two ways to pace it:

- real time (`speed` = 1, or X times real time): the loop sleeps in `select()` on the link
  sockets until the wall clock catches up, so messages are handled as they arrive;
- lockstep (docs/LOCKSTEP.md): no wall clock at all; time advances in ticks and each tick
  waits for every joined peer's acknowledgement (a silent peer is dropped after 5 s).

Everything random is seeded from `seed` (physics, IMU, wind, camera noise, frame drops,
MAVLink faults), so lockstep runs with the same seed and the same peers repeat exactly.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.link import modes
from sim.camera_feed import CameraFeed
from sim.config import SimConfig
from sim.link_pump import API_LINK, GCS_LINK, TCP_LINK, LinkPump
from sim.lockstep import Lockstep
from sim.pacing import RealTimePacer
from sim.plant import Plant
from sim.truth_log import CentroidLog, TruthLog


@dataclass
class RunSummary:
    sim_time_s: float
    wall_time_s: float
    steps: int
    frames: int
    counters: dict = field(default_factory=dict)
    # lockstep: wall time spent waiting for each peer ("sysid/compid"), joined or gone
    peer_wait_wall_s: dict = field(default_factory=dict)

    @property
    def speedup(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


class Simulation:
    """The stand-in: the vehicle (physics + autopilot), its links, camera feed, lockstep and
    ground-truth log, stepped together in one loop."""

    def __init__(self, cfg: SimConfig, *, seed: int = 0, lockstep: bool = False,
                 speed: float = 1.0, log_dir: str | Path | None = None,
                 camera: bool | None = None, open_links: bool = True) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.cfg = cfg
        self.seed = int(seed)
        self.lockstep = bool(lockstep)
        self.speed = float(speed)
        self.counters: Counter[str] = Counter()
        seeds = np.random.SeedSequence(self.seed).spawn(4)
        self.plant = Plant(cfg, np.random.default_rng(seeds[0]), self.lockstep)
        self.clock = self.plant.clock
        self.dt_s = self.clock.dt_s
        self.ap = self.plant.ap
        self.sysid = cfg.autopilot.sysid
        self.sync = Lockstep(cfg.lockstep, self.lockstep, self.ap, self.clock, self.counters)
        self._steps_per_tick = self.sync.steps_per_tick(self.dt_s)
        self._hb_every = max(1, round(1.0 / self.dt_s))
        self._stop = False

        self.pump = LinkPump(cfg, self.ap, self.sync, self.clock, self.counters,
                             seed=self.seed, keep_outbox=not open_links)
        self.sync.links = self.pump
        self.feed = CameraFeed(cfg, self.sync, self.counters,
                               np.random.default_rng(seeds[1]))
        self.sync.frames = self.feed
        self.truth_log: TruthLog | None = None
        self.centroid_log: CentroidLog | None = None
        if open_links:
            self.pump.open()
        self.pump.attach()
        want_camera = cfg.frames.enabled if camera is None else camera
        if want_camera and cfg.camera.model != "sphere":
            try:
                self.feed.open(seeds[2], serve=open_links, lockstep=self.lockstep)
            except Exception:
                self.close()  # release the links' ports before reporting
                raise
        self.pacer = RealTimePacer(self.dt_s, self.speed, self.pump, self.counters)

        if log_dir is not None and cfg.log.enabled:
            self.log_dir = Path(log_dir)
            self.truth_log = TruthLog(self.log_dir / "truth.csv")
            self.centroid_log = CentroidLog(self.log_dir / "centroids.csv")
            self.feed.centroid_log = self.centroid_log
        self._log_every = cfg.log.truth_every_steps
        # CPU seconds by part of the loop ("plant", "links", "camera", "log", "lockstep"),
        # collected while set (`ibvs bench`); None: not measured, no clock read per step
        self.part_cpu_s: Counter[str] | None = None

    # ------------------------------------------------------------------ the parts

    @property
    def mc(self):
        """The JSBSim multicopter."""
        return self.plant.mc

    @property
    def fc(self):
        """The autopilot's inner loops."""
        return self.plant.fc

    @property
    def truth(self):
        return self.plant.truth

    @property
    def links(self):
        return self.pump.links

    @property
    def signing_key(self) -> bytes | None:
        return self.pump.signing_key

    @property
    def frames_published(self) -> int:
        return self.feed.frames_published

    @property
    def last_frame(self):
        """(seq, exposure time us, image) of the last published frame."""
        return self.feed.last_frame

    @property
    def frame_server(self):
        return self.feed.frame_server

    @property
    def step_index(self) -> int:
        return self.clock.step_index

    @property
    def t_s(self) -> float:
        return self.clock.t_s

    def close(self) -> None:
        """Release every socket, server and file (safe on a half-built Simulation)."""
        self.pump.close()
        self.feed.close()
        if self.truth_log is not None:
            self.truth_log.close()
        if self.centroid_log is not None:
            self.centroid_log.close()

    def stop(self) -> None:
        """Ask a running `run()` to return at the next step (thread-safe enough: a flag)."""
        self._stop = True

    # ------------------------------------------------------------------ messages

    def set_signing_key(self, key: bytes | None) -> None:
        """Start (32-byte key) or stop (None) signing on every link (docs/WIRE.md §5.3)."""
        self.pump.set_signing_key(key)

    def inject(self, msg, link: int = API_LINK, src: tuple[int, int] = (255, 190)) -> list:
        """Hand the autopilot a message as if it had arrived on `link` from `src`.

        For scripted scenarios and tests without sockets; returns what the autopilot
        answered (COMMAND_ACK, PARAM_VALUE, STATUSTEXT...).
        """
        return self.pump.inject(msg, link, src)

    def receive(self, msg, link: int) -> None:
        """A message as if it had just been read from `link` (lockstep rules apply)."""
        self.pump.process(msg, link)

    def sent_texts(self) -> list[str]:
        """STATUSTEXTs the autopilot produced (scripted runs without links)."""
        return self.pump.sent_texts()

    # ------------------------------------------------------------------ one step

    def step(self) -> None:
        """Advance one physics step (messages must have been applied before)."""
        if self.part_cpu_s is not None:
            self._step_timed(self.part_cpu_s)
            return
        self.plant.step()
        t = self.clock.t_s
        self._links_after_step()
        self._camera_after_step(t)
        self._log_after_step(t)

    def _links_after_step(self) -> None:
        if self.clock.step_index % self._hb_every == 0:
            self.pump.send_heartbeats()
        self.pump.after_step()

    def _camera_after_step(self, t: float) -> None:
        # a frame due (exposure or release of a latent one): most steps have none
        if self.feed.due(self.ap.time_usec):
            self.feed.step(t, self.plant.truth)

    def _log_after_step(self, t: float) -> None:
        if self.truth_log is not None and self.clock.step_index % self._log_every == 0:
            self.truth_log.write(t, self.plant.truth, self.ap)

    def _step_timed(self, cpu: Counter[str]) -> None:
        """`step`, with the thread's CPU time of each part added to `cpu`."""
        clock = time.thread_time
        t0 = clock()
        self.plant.step()
        t1 = clock()
        t = self.clock.t_s
        self._links_after_step()
        t2 = clock()
        self._camera_after_step(t)
        t3 = clock()
        self._log_after_step(t)
        t4 = clock()
        cpu["plant"] += t1 - t0
        cpu["links"] += t2 - t1
        cpu["camera"] += t3 - t2
        cpu["log"] += t4 - t3

    # ------------------------------------------------------------------ the loop

    def run(self, duration_s: float | None = None) -> RunSummary:
        """Run until `duration_s` of simulated time (None: until stop()/Ctrl-C).

        While running, each link collects what it sends and writes it as a few datagrams
        (as PX4 does once per loop iteration): at the end of each lockstep tick, before its
        marker, and in real time after each physics step; answers to received messages go
        out as soon as they are handled.
        """
        self.pump.begin_batches()
        try:
            return self._run(duration_s)
        finally:
            self.pump.end_batches()

    def _run(self, duration_s: float | None) -> RunSummary:
        wall0 = time.monotonic()
        clock = self.clock
        end_step = None if duration_s is None else clock.step_index + int(
            round(duration_s / self.dt_s))
        self._stop = False
        if self.lockstep:
            self.sync.wait_for_peers(lambda: self._stop)
        self.pump.send_heartbeats()
        self.pacer.start(clock.step_index)
        while not self._stop and (end_step is None or clock.step_index < end_step):
            if self.lockstep:
                if clock.step_index % self._steps_per_tick == 0:
                    self._tick_boundary()
            else:
                self.pacer.wait(clock.step_index)
            self.step()
            if not self.lockstep:
                self.pump.send_batches()  # the end of a real-time loop iteration
        if self.truth_log is not None:
            self.truth_log.flush()
        if self.centroid_log is not None:
            self.centroid_log.flush()
        return self.summary(time.monotonic() - wall0)

    def _tick_boundary(self) -> None:
        if self.part_cpu_s is None:
            self.sync.tick_boundary()
            return
        t0 = time.thread_time()
        self.sync.tick_boundary()
        self.part_cpu_s["lockstep"] += time.thread_time() - t0

    def summary(self, wall_s: float) -> RunSummary:
        counters = Counter(self.counters)
        counters.update({f"ap_{k}": v for k, v in self.ap.counters.items()})
        for link in self.links.values():
            counters.update({f"{link.name}_{k}": v for k, v in link.counters.items()})
        waits = self.sync.peer_waits()
        return RunSummary(self.t_s, wall_s, self.step_index, self.frames_published,
                          dict(counters), {k: round(v, 3) for k, v in waits.items()})

    def connect_help(self) -> list[str]:
        """Lines telling a person where to connect."""
        lc = self.cfg.links
        lines = [f"stand-in: {self.cfg.autopilot.dialect} dialect, sysid {self.sysid}, "
                 f"{'lockstep' if self.lockstep else f'{self.speed:g}x real time'}, "
                 f"seed {self.seed}"]
        if API_LINK in self.links:
            lines.append(f"  API link: sends to udp 127.0.0.1:{lc.api.remote_port}, listens on "
                         f"{self.links[API_LINK].bound_port}   (companion/MAVSDK: "
                         f"udpin://0.0.0.0:{lc.api.remote_port})")
        if GCS_LINK in self.links:
            lines.append(f"  GCS link: sends to udp 127.0.0.1:{lc.gcs.remote_port}, listens on "
                         f"{self.links[GCS_LINK].bound_port}   (QGroundControl; mavproxy.py "
                         f"--master=udpin:127.0.0.1:{lc.gcs.remote_port})")
        if TCP_LINK in self.links:
            lines.append(f"  TCP: tcp:127.0.0.1:{self.links[TCP_LINK].bound_port}")
        if self.frame_server is not None:
            lines.append(f"  camera frames: {self.frame_server.url}")
        if self.feed.mjpeg is not None:
            lines.append(f"  live view: http://127.0.0.1:{self.cfg.frames.mjpeg_port}/")
        if self.truth_log is not None:
            lines.append(f"  ground truth: {self.truth_log.path}")
        if self.lockstep:
            want = self.cfg.lockstep.wait_for_peers
            lines.append(f"  lockstep: ticks of {self.cfg.lockstep.tick_ms} ms; " + (
                f"time starts when {want} peer(s) joined (docs/LOCKSTEP.md)" if want else
                "time runs at full speed until a peer joins (--lockstep-peers N to wait)"))
        lines.append(f"  initial mode: {self.ap.mode.label} "
                     f"({modes.ATTITUDE_CONTROL_MODE[self.ap.dialect]} for attitude control)")
        return lines
