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
import select
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import modes
from sim.autopilot.core import Autopilot, AutopilotSettings
from sim.autopilot.mavconst import WARNING
from sim.config import SimConfig
from sim.mavlink_io.links import LinkFaults, Signing, TcpLink, UdpLink, is_for
from sim.truth_log import TruthLog

API_LINK, GCS_LINK, TCP_LINK = 0, 1, 2
# Lockstep control messages are between the stand-in and its peers: never forwarded.
_LOCKSTEP_NAMES = ("LOCKSTEP", "TICK")
# The join's value: 1 a classic peer (answers each tick before time goes on), 2 a pipelined
# one (the stand-in runs one tick ahead of it; docs/LOCKSTEP.md "Pipelined peers").
JOIN_CLASSIC, JOIN_PIPELINED = 1, 2
# Unsigned frames still accepted while signatures are required (MAVLINK.md 5.3):
# PX4: RADIO_STATUS, ADSB_VEHICLE, COLLISION; ArduPilot: RADIO_STATUS, RADIO.
_PX4_UNSIGNED_OK = frozenset({109, 246, 247})
_AP_UNSIGNED_OK = frozenset({109, 166})


@dataclass
class Peer:
    """A lockstep peer. `lag_ticks` 1 (pipelined): the stand-in runs one tick ahead of it, and
    what it sends in answer to tick k is held and applied at t_{k+1} (docs/LOCKSTEP.md)."""

    link: int
    sysid: int
    compid: int
    acked_ms: int = -1
    waiting_since_wall: float = 0.0
    lag_ticks: int = 0
    waited_wall_s: float = 0.0  # wall time the stand-in spent waiting for this peer
    # pipelined: (message, acknowledged tick time or None) in arrival order, not yet applied
    held: list = field(default_factory=list)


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


def _rate_overrides(cfg: SimConfig) -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = {}
    for profile in ("onboard", "normal"):
        table = getattr(cfg.telemetry, profile)
        rates = {}
        for name, hz in table.items():
            msgid = getattr(mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
            if msgid is None:
                raise ValueError(f"telemetry.{profile}: unknown MAVLink message {name!r}")
            rates[int(msgid)] = float(hz)
        out[profile] = rates
    return out


class Simulation:
    """The stand-in: physics, autopilot, links, camera and ground-truth log in one loop."""

    def __init__(self, cfg: SimConfig, *, seed: int = 0, lockstep: bool = False,
                 speed: float = 1.0, log_dir: str | Path | None = None,
                 camera: bool | None = None, open_links: bool = True) -> None:
        from sim.flight import FlightController
        from sim.physics import Multicopter

        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.cfg = cfg
        self.seed = int(seed)
        self.lockstep = bool(lockstep)
        self.speed = float(speed)
        seeds = np.random.SeedSequence(self.seed).spawn(4)
        spawn = tuple(float(v) for v in cfg.scenario.spawn_ned_m)
        self.mc = Multicopter(cfg.vehicle, cfg.physics, np.random.default_rng(seeds[0]),
                              spawn_ned=spawn,
                              spawn_yaw_rad=math.radians(cfg.scenario.spawn_yaw_deg))
        self.dt_s = self.mc.dt_s
        self.fc = FlightController(cfg.vehicle, cfg.limits, cfg.flight_control, self.dt_s)
        ap_cfg = cfg.autopilot
        settings = AutopilotSettings(
            dialect=ap_cfg.dialect, sysid=ap_cfg.sysid,
            position_available=ap_cfg.position_available,
            hover_thrust=cfg.vehicle.hover_thrust, mav_type=ap_cfg.mav_type,
            param_overrides=dict(ap_cfg.params), ap_streams=ap_cfg.ap_streams,
            prearm_failure=cfg.faults.prearm_failure or None,
            home_lat_deg=cfg.physics.home_lat_deg, home_lon_deg=cfg.physics.home_lon_deg,
            home_alt_m=cfg.physics.home_alt_m, rate_overrides_hz=_rate_overrides(cfg),
            no_ack_commands=frozenset(cfg.faults.no_ack_commands),
            forced_results={int(k): v for k, v in cfg.faults.forced_results.items()},
            ack_wrong_target=cfg.faults.ack_wrong_target,
            offboard_min_stream_s=cfg.faults.offboard_min_stream_s,
            silent_ftp=cfg.faults.silent_ftp)
        self.ap = Autopilot(settings, self.fc, home_ned=spawn)
        self.ap.imu_source = self.mc.imu
        self.ap.lockstep_clock = self.lockstep
        self.sysid = ap_cfg.sysid
        self.truth = self.mc.truth()
        self.ap.observe(0.0, self.truth, None)
        self.step_index = 0
        self.counters: Counter[str] = Counter()
        self._steps_per_tick = self._tick_steps()
        self._hb_every = max(1, round(1.0 / self.dt_s))
        self._stop = False
        self._in_barrier = False
        self.keep_outbox = not open_links  # scripted runs keep what the autopilot sent
        self._outbox_log: list = []

        # links
        self.links: dict[int, UdpLink | TcpLink] = {}
        if open_links:
            self._open_links()
        for link_id, link in self.links.items():
            self.ap.add_link(link_id, link.profile)
        self._apply_proto_ver()
        self.ap.params.listeners.append(self._on_param_change)
        self.signing_key: bytes | None = None
        self.set_signing_key(cfg.signing.key())

        # camera
        self._frame_rng = np.random.default_rng(seeds[1])
        self.renderer = None
        self.occluded_renderer = None
        self.frame_server = None
        self.mjpeg = None
        self.frames_published = 0
        self.last_published_seq = -1  # what the lockstep TICK marker names
        self._frame_seq = 0
        self._frame_queue: list[tuple[float, int, int, np.ndarray]] = []
        self._frame_period_us = int(round(1e6 / cfg.camera.rate_hz))
        self._next_exposure_us = 0
        want_camera = cfg.frames.enabled if camera is None else camera
        if want_camera and cfg.camera.model != "sphere":
            try:
                self._open_camera(seeds[2], serve=open_links)
            except Exception:
                self.close()  # release the links' ports before reporting
                raise

        # lockstep
        self.peers: dict[tuple[int, int, int], Peer] = {}
        self._pipelined_peers = 0  # how many joined peers run one tick behind
        self._gone_peer_wait_s: Counter[str] = Counter()  # waits of peers that left

        # ground truth
        self.truth_log = None
        if log_dir is not None and cfg.log.enabled:
            self.log_dir = Path(log_dir)
            self.truth_log = TruthLog(self.log_dir / "truth.csv")
        self._log_every = cfg.log.truth_every_steps

    # ------------------------------------------------------------------ setting up

    def _tick_steps(self) -> int:
        steps = self.cfg.lockstep.tick_ms / 1000.0 / self.dt_s
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"lockstep.tick_ms = {self.cfg.lockstep.tick_ms} is not a whole "
                             f"number of physics steps of {self.dt_s * 1000:g} ms")
        return int(round(steps))

    def _open_links(self) -> None:
        lc = self.cfg.links
        f = self.cfg.faults
        faults = LinkFaults(f.mavlink_loss, f.mavlink_delay_ms, f.mavlink_jitter_ms)
        try:
            for link_id, name, c in ((API_LINK, "api", lc.api), (GCS_LINK, "gcs", lc.gcs)):
                if not c.enabled:
                    continue
                self.links[link_id] = UdpLink(
                    link_id, name, c.profile, (lc.bind_host, c.bind_port),
                    (c.remote_host, c.remote_port) if c.remote_port else None,
                    sysid=self.sysid, compid=Autopilot.COMPID, peer_timeout_s=lc.peer_timeout_s,
                    faults=faults, seed=self.seed)
                self.links[link_id].configure_output(f.suppress_messages, f.mavlink1_only)
            if self.cfg.autopilot.dialect == "ardupilot" and lc.tcp_port:
                self.links[TCP_LINK] = TcpLink(
                    TCP_LINK, "tcp", "normal", (lc.bind_host, lc.tcp_port), sysid=self.sysid,
                    compid=Autopilot.COMPID, faults=faults, seed=self.seed)
                self.links[TCP_LINK].configure_output(f.suppress_messages, f.mavlink1_only)
        except OSError:
            self.close()
            raise

    def _open_camera(self, seed_seq, serve: bool) -> None:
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

            self.frame_server = FrameServer("127.0.0.1", self.cfg.frames.port,
                                            lockstep=self.lockstep).start()
        if serve and self.cfg.frames.mjpeg_port:
            self.mjpeg = _open_mjpeg(self.cfg.frames.mjpeg_port)

    def close(self) -> None:
        """Release every socket, server and file (safe on a half-built Simulation)."""
        for link in getattr(self, "links", {}).values():
            link.close()
        if getattr(self, "links", None):
            self.links.clear()
        if getattr(self, "frame_server", None) is not None:
            self.frame_server.close()
            self.frame_server = None
        if getattr(self, "mjpeg", None) is not None:
            _close(self.mjpeg)
            self.mjpeg = None
        if getattr(self, "truth_log", None) is not None:
            self.truth_log.close()

    def stop(self) -> None:
        """Ask a running `run()` to return at the next step (thread-safe enough: a flag)."""
        self._stop = True

    # ------------------------------------------------------------------ messages

    @property
    def t_s(self) -> float:
        return self.step_index * self.dt_s

    def _poll_links(self) -> None:
        # idle UDP sockets: one select() for all instead of recvfrom()s raising EAGAIN
        udp = [link for link in self.links.values() if isinstance(link, UdpLink)]
        ready = select.select(udp, (), (), 0)[0] if udp else ()
        for link_id, link in list(self.links.items()):
            if isinstance(link, UdpLink) and link not in ready:
                continue
            for msg, _addr in link.poll():
                self._process(msg, link_id)
        self._drain_outbox()
        self._send_batches()  # answers go out now, not at the end of the next tick

    def _send_batches(self) -> None:
        """Write every link's collected frames (a few datagrams per link, see run())."""
        for link in self.links.values():
            link.send_batch()

    def _process(self, msg, link_id: int) -> None:
        if self._pipelined_peers and self._hold_for_peer(msg, link_id):
            return
        self._process_guarded(msg, link_id)

    def _process_guarded(self, msg, link_id: int) -> None:
        try:
            self._process_one(msg, link_id)
        except Exception as exc:  # noqa: BLE001 - bad input must never stop the stand-in
            self.counters["handler_errors"] += 1
            self.counters[f"handler_error_{type(exc).__name__}"] += 1

    def _process_one(self, msg, link_id: int) -> None:
        self.counters["rx"] += 1
        mtype = msg.get_type()
        self._note_protocol(msg, link_id)
        if self._unsigned_refused(msg):
            self.counters["rejected_unsigned"] += 1
            return
        if mtype == "SETUP_SIGNING":
            if msg.target_system in (0, self.sysid) and msg.target_component in (0, 1):
                key = bytes(msg.secret_key)
                self.set_signing_key(None if not any(key) else key)
                self.counters["setup_signing"] += 1
            return
        if mtype == "NAMED_VALUE_INT" and _name(msg) in _LOCKSTEP_NAMES:
            self._lockstep_control(msg, link_id)  # never subject to the loss fault
            return
        if mtype == "SET_ATTITUDE_TARGET" and self.peers:
            self._note_ack(msg, link_id)  # a setpoint lost below still acknowledges
        link = self.links.get(link_id)
        if link is not None and link.incoming_lost(msg, self.t_s):
            return
        handle, forward = is_for(msg, self.sysid, Autopilot.COMPID)
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == Autopilot.COMPID:
            self.counters["spoofed_own_id"] += 1  # someone using our own ids: ignore
            return
        if forward and self.cfg.links.forwarding and len(self.links) > 1:
            buf = msg.get_msgbuf()
            for other_id, other in self.links.items():
                if other_id != link_id:
                    other.send_raw(bytes(buf), self.t_s)
            self.counters["forwarded"] += 1
        if handle:
            self.ap.handle(msg, link_id)
        else:
            self.counters["not_addressed_to_us"] += 1  # another system's: forwarded only

    def inject(self, msg, link: int = API_LINK, src: tuple[int, int] = (255, 190)) -> list:
        """Hand the autopilot a message as if it had arrived on `link` from `src`.

        For scripted scenarios and tests without sockets; returns what the autopilot
        answered (COMMAND_ACK, PARAM_VALUE, STATUSTEXT...).
        """
        msg._header = mavlink.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
        self.ap.handle(msg, link)
        out = self.ap.take_outbox()
        self._outbox_log.extend(out)
        for o in out:
            targets = self.links.values() if o.link is None else (
                [self.links[o.link]] if o.link in self.links else [])
            for lk in targets:
                lk.send(o.msg, self.t_s)
        return [o.msg for o in out]

    def _drain_outbox(self) -> None:
        outbox = self.ap.take_outbox()
        if self.keep_outbox:
            self._outbox_log.extend(outbox)
        for out in outbox:
            if out.link is None:
                for link in self.links.values():
                    link.send(out.msg, self.t_s)
            elif out.link in self.links:
                self.links[out.link].send(out.msg, self.t_s)

    # ------------------------------------------------------------ protocol version

    def _proto_ver(self) -> int:
        """PX4 MAV_PROTO_VER: 0 v1 until a v2 frame arrives, 1 v1 only, 2 v2 (ArduPilot)."""
        return int(self.ap.params.get("MAV_PROTO_VER")) if self.ap.px4 else 2

    def _apply_proto_ver(self) -> None:
        proto = self._proto_ver()
        for link in self.links.values():
            link.set_mavlink1(self.cfg.faults.mavlink1_only or proto in (0, 1))

    def _on_param_change(self, name: str, _value: float) -> None:
        if name == "MAV_PROTO_VER":
            self._apply_proto_ver()

    def _note_protocol(self, msg, link_id: int) -> None:
        """MAV_PROTO_VER 0: a link switches to MAVLink 2 at the first v2 frame it receives."""
        link = self.links.get(link_id)
        if link is None or not link.mavlink1 or self.cfg.faults.mavlink1_only:
            return
        buf = msg.get_msgbuf()
        if self._proto_ver() == 0 and buf and buf[0] == 0xFD:
            link.set_mavlink1(False)
            self.counters[f"{link.name}_switched_to_mavlink2"] += 1

    # ------------------------------------------------------------------ signing

    def set_signing_key(self, key: bytes | None) -> None:
        """Start (32-byte key) or stop (None) signing on every link (MAVLINK.md 5.3)."""
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        self.signing_key = key
        signing = Signing(key, self._accepts_unsigned) if key is not None else None
        for link_id, link in self.links.items():
            link.set_signing(signing)
            del link_id

    def _accepts_unsigned(self, msg_id: int) -> bool:
        if self.ap.px4:
            return int(self.ap.params.get("MAV_SIGN_CFG")) == 0 or msg_id in _PX4_UNSIGNED_OK
        return msg_id in _AP_UNSIGNED_OK

    def _unsigned_refused(self, msg) -> bool:
        """PX4: MAV_SIGN_CFG set but no key: nothing unsigned is accepted on UDP."""
        if self.signing_key is not None or not self.ap.px4:
            return False
        if int(self.ap.params.get("MAV_SIGN_CFG")) == 0:
            return False
        return msg.get_msgId() not in _PX4_UNSIGNED_OK

    def sent_texts(self) -> list[str]:
        """STATUSTEXTs the autopilot produced (scripted runs without links)."""
        return [o.msg.text for o in self._outbox_log if o.msg.get_type() == "STATUSTEXT"]

    def _send_to_link(self, link_id: int, msg, exempt: bool = False) -> None:
        link = self.links.get(link_id)
        if link is not None:
            link.send(msg, self.t_s, exempt=exempt)

    # ------------------------------------------------------------------ lockstep

    def _lockstep_control(self, msg, link_id: int) -> None:
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        name = _name(msg)
        now_ms = self.ap.time_boot_ms
        if name == "LOCKSTEP":
            if msg.value and self.lockstep:
                if key not in self.peers:
                    # joined before time started: it owes the first tick (t = 0); joined
                    # during a tick's wait: it starts with the next tick
                    acked = -1 if self.step_index == 0 and not self._in_barrier else now_ms
                    lag = 1 if int(msg.value) == JOIN_PIPELINED else 0
                    self.peers[key] = Peer(*key, acked_ms=acked,
                                           waiting_since_wall=time.monotonic(), lag_ticks=lag)
                    self._count_pipelined()
                    self.ap.statustext(6, f"Lockstep peer {key[1]}/{key[2]} joined"
                                       + (" (pipelined)" if lag else ""))
                answer = self.cfg.lockstep.tick_ms
            else:
                peer = self.peers.get(key)
                if peer is not None:
                    self._forget_peer(peer)
                answer = 0
            self._send_to_link(link_id, mavlink.MAVLink_named_value_int_message(
                now_ms, b"LOCKSTEP", answer), exempt=True)
        elif name == "TICK":
            self._note_ack(msg, link_id)

    def _note_ack(self, msg, link_id: int) -> None:
        peer = self.peers.get((link_id, msg.get_srcSystem(), msg.get_srcComponent()))
        if peer is not None:
            peer.acked_ms = max(peer.acked_ms, int(msg.time_boot_ms))

    def _count_pipelined(self) -> None:
        self._pipelined_peers = sum(1 for p in self.peers.values() if p.lag_ticks)

    def _hold_for_peer(self, msg, link_id: int) -> bool:
        """A pipelined peer's message is held until its tick is applied; True if held.

        Its acknowledgement counts at once (the barrier waits for it); the message itself,
        like everything the peer sent before it, takes effect one tick after the tick it
        answers, whatever the moment it arrived: so the run repeats exactly."""
        try:
            peer = self.peers.get((link_id, msg.get_srcSystem(), msg.get_srcComponent()))
            if peer is None or not peer.lag_ticks:
                return False
            mtype = msg.get_type()
            if mtype == "NAMED_VALUE_INT" and _name(msg) == "LOCKSTEP":
                return False  # joining and leaving act at once
            ack = None
            if mtype == "SET_ATTITUDE_TARGET" or (mtype == "NAMED_VALUE_INT"
                                                  and _name(msg) == "TICK"):
                ack = int(msg.time_boot_ms)
                peer.acked_ms = max(peer.acked_ms, ack)
        except Exception:  # noqa: BLE001 - a malformed message is the handler's to count
            return False
        peer.held.append((msg, ack))
        return True

    def _release_held(self, now_ms: int) -> None:
        """Apply what each pipelined peer sent up to its acknowledgement of the tick
        `lag_ticks` before `now_ms`, in arrival order; keep what answers later ticks."""
        tick_ms = self.cfg.lockstep.tick_ms
        for peer in list(self.peers.values()):
            if not peer.held:
                continue
            due_ms = now_ms - peer.lag_ticks * tick_ms
            cut = 0
            for i, (_msg, ack) in enumerate(peer.held):
                if ack is not None and ack <= due_ms:
                    cut = i + 1
            if cut:
                batch, peer.held = peer.held[:cut], peer.held[cut:]
                self._apply_held(batch, peer.link)

    def _apply_held(self, batch: list, link_id: int) -> None:
        for msg, _ack in batch:
            self._process_guarded(msg, link_id)

    def _forget_peer(self, peer: Peer) -> None:
        """A peer leaves (or is dropped): what it sent still takes effect, now."""
        self.peers.pop((peer.link, peer.sysid, peer.compid), None)
        self._count_pipelined()
        self._gone_peer_wait_s[f"{peer.sysid}/{peer.compid}"] += peer.waited_wall_s
        held, peer.held = peer.held, []
        self._apply_held(held, peer.link)

    def _tick_barrier(self) -> None:
        """End of a lockstep tick: markers out, then wait for every peer's acknowledgement."""
        now_ms = self.ap.time_boot_ms
        if self.frame_server is not None:
            # The tick record follows the tick's frames on the frame stream. A peer waits for
            # it (or for the frame the marker names), so nothing here waits for delivery.
            self.frame_server.publish_tick(self.ap.time_usec)
            if self.cfg.lockstep.flush_frames:
                self.frame_server.flush(1.0)  # bounded: until clients hold every byte
        marker = mavlink.MAVLink_named_value_int_message(now_ms, b"TICK",
                                                          self.last_published_seq)
        start = time.monotonic()
        self._in_barrier = True
        for peer in self.peers.values():
            peer.waiting_since_wall = start
            self._send_to_link(peer.link, marker, exempt=True)
        # one datagram per link (while it fits): the tick's telemetry, then its marker
        self._send_batches()
        fds = [link for link in self.links.values() if isinstance(link, UdpLink)]
        timeout = self.cfg.lockstep.peer_timeout_s
        tick_ms = self.cfg.lockstep.tick_ms

        def waiting() -> list[Peer]:
            # a pipelined peer owes the tick before this one
            return [p for p in self.peers.values()
                    if p.acked_ms < now_ms - p.lag_ticks * tick_ms]

        last = start
        while True:
            late = waiting()
            if not late:
                break
            now = time.monotonic()
            for p in late:
                # wall time spent waiting, charged to whoever was still owed (`ibvs sim`
                # prints it: which peer sets the pace of a lockstep run)
                p.waited_wall_s += now - last
                if now - p.waiting_since_wall > timeout:
                    self._drop_peer(p)
            last = now
            if not waiting():
                break
            readable, _, _ = select.select(fds, [], [], 0.05) if fds else ([], [], [])
            if readable or any(isinstance(link, TcpLink) for link in self.links.values()):
                self._poll_links()
        if self._pipelined_peers:
            self._release_held(now_ms)
            self._drain_outbox()
        self._in_barrier = False
        self._send_batches()  # e.g. the STATUSTEXT of a dropped peer

    def _drop_peer(self, peer: Peer) -> None:
        self._forget_peer(peer)
        self.counters["lockstep_peers_dropped"] += 1
        self.ap.statustext(WARNING, f"Lockstep peer {peer.sysid}/{peer.compid} dropped")
        self._drain_outbox()

    def _wait_for_peers(self) -> None:
        want = self.cfg.lockstep.wait_for_peers
        if not want:
            return
        deadline = time.monotonic() + self.cfg.lockstep.join_timeout_s
        next_hb = 0.0
        fds = [link for link in self.links.values() if isinstance(link, UdpLink)]
        while len(self.peers) < want and time.monotonic() < deadline and not self._stop:
            if time.monotonic() >= next_hb:
                self._send_heartbeats(exempt=True)
                next_hb = time.monotonic() + 1.0
            if fds:
                select.select(fds, [], [], 0.05)
            else:
                time.sleep(0.05)
            self._poll_links()
        if len(self.peers) < want:
            self.counters["lockstep_join_timeout"] += 1

    # ------------------------------------------------------------------ one step

    def _send_heartbeats(self, exempt: bool = False) -> None:
        """HEARTBEAT on every link; `exempt` (peer discovery before time starts) bypasses
        the MAVLink faults, whose delays could not elapse while time stands still."""
        f = self.cfg.faults
        if f.heartbeat_gap_start_s <= self.t_s < f.heartbeat_gap_end_s:
            self.counters["heartbeats_suppressed_fault"] += 1
            return
        hb = self.ap.heartbeat()
        for link in self.links.values():
            link.send(hb, self.t_s, exempt=exempt)

    def step(self) -> None:
        """Advance one physics step (messages must have been applied before)."""
        t = self.t_s
        ap = self.ap
        ap.step(t, self.truth)
        self.mc.step(self.fc.motor_commands(self.truth))
        self.step_index += 1
        self.truth = self.mc.truth()
        t = self.t_s
        ap.observe(t, self.truth)
        if self.step_index % self._hb_every == 0:
            self._send_heartbeats()
        now_us = ap.time_usec
        tables = ap.links
        for link_id, link in self.links.items():
            # most steps have no stream due on a link: skip building the (empty) list
            if now_us >= tables[link_id].earliest_us:
                for msg in ap.telemetry_due(link_id):
                    link.send(msg, t)
            if link.has_delayed:
                link.flush(t)
        if ap.has_outbox:
            self._drain_outbox()
        # a frame due (exposure or release of a latent one): most steps have none
        if self.renderer is not None and (now_us >= self._next_exposure_us
                                          or self._frame_queue):
            self._camera(t)
        if self.truth_log is not None and self.step_index % self._log_every == 0:
            self.truth_log.write(t, self.truth, ap)

    def _camera(self, t_s: float) -> None:
        t_us = int(round(t_s * 1e6))
        if t_us >= self._next_exposure_us:
            self._next_exposure_us += self._frame_period_us
            seq = self._frame_seq
            self._frame_seq += 1
            f = self.cfg.faults
            if f.frame_drop > 0 and self._frame_rng.random() < f.frame_drop:
                self.counters["frames_dropped_fault"] += 1
            else:
                renderer = self.renderer
                if self.occluded_renderer is not None and (
                        f.occlude_start_s <= t_s < f.occlude_end_s):
                    renderer = self.occluded_renderer
                    self.counters["frames_occluded_fault"] += 1
                image = renderer.render(self.truth.position_ned, self.truth.quat_wxyz)
                release = t_s + self._frame_delay_s()
                self._frame_queue.append((release, seq, t_us, image))
        while self._frame_queue and self._frame_queue[0][0] <= t_s + 1e-9:
            _, seq, exp_us, image = self._frame_queue.pop(0)
            self.frames_published += 1
            self.last_published_seq = seq
            if self.frame_server is not None:
                self.frame_server.publish(image, exp_us, seq)
            if self.mjpeg is not None:
                _mjpeg_push(self.mjpeg, image)
            self.last_frame = (seq, exp_us, image)

    def _frame_delay_s(self) -> float:
        """From exposure to publication: the camera's latency, less one tick when a peer is
        pipelined, since that peer's answer takes effect one tick after it saw the frame;
        so exposure to actuation stays the configured latency (never published before the
        exposure, though)."""
        latency_s = self.cfg.camera.latency_ms / 1000.0
        if self._pipelined_peers:
            return max(0.0, latency_s - self.cfg.lockstep.tick_ms / 1000.0)
        return latency_s

    # ------------------------------------------------------------------ the loop

    def run(self, duration_s: float | None = None) -> RunSummary:
        """Run until `duration_s` of simulated time (None: until stop()/Ctrl-C).

        While running, each link collects what it sends and writes it as a few datagrams
        (as PX4 does once per loop iteration): at the end of each lockstep tick, before its
        marker, and in real time after each physics step; answers to received messages go
        out as soon as they are handled.
        """
        for link in self.links.values():
            link.begin_batch()
        try:
            return self._run(duration_s)
        finally:
            for link in self.links.values():
                link.end_batch()

    def _run(self, duration_s: float | None) -> RunSummary:
        wall0 = time.monotonic()
        end_step = None if duration_s is None else self.step_index + int(
            round(duration_s / self.dt_s))
        self._stop = False
        if self.lockstep:
            self._wait_for_peers()
        self._send_heartbeats()
        pace_wall0, pace_step0 = time.monotonic(), self.step_index
        fds = [link for link in self.links.values() if isinstance(link, UdpLink)]
        has_tcp = any(isinstance(link, TcpLink) for link in self.links.values())
        while not self._stop and (end_step is None or self.step_index < end_step):
            if self.lockstep:
                if self.step_index % self._steps_per_tick == 0:
                    if self.peers:
                        self._tick_barrier()
                    else:
                        self._poll_links()
            else:
                # real time: wait (in select, so messages are served) until the wall clock
                # reaches this step's time
                target = pace_wall0 + (self.step_index - pace_step0) * self.dt_s / self.speed
                while True:
                    left = target - time.monotonic()
                    if left <= 0:
                        break
                    if fds:
                        ready, _, _ = select.select(fds, [], [], left)
                        if ready:
                            self._poll_links()
                    else:
                        time.sleep(left)
                if -left > 0.5:  # far behind (host overloaded): re-anchor, do not sprint
                    self.counters["pacing_resets"] += 1
                    pace_wall0, pace_step0 = time.monotonic(), self.step_index
                if has_tcp or not fds or self.step_index % 4 == 0:
                    self._poll_links()  # TCP has no select() here; UDP is also polled
            self.step()
            if not self.lockstep:
                self._send_batches()  # the end of a real-time loop iteration
        if self.truth_log is not None:
            self.truth_log.flush()
        return self.summary(time.monotonic() - wall0)

    def summary(self, wall_s: float) -> RunSummary:
        counters = Counter(self.counters)
        counters.update({f"ap_{k}": v for k, v in self.ap.counters.items()})
        for link in self.links.values():
            counters.update({f"{link.name}_{k}": v for k, v in link.counters.items()})
        waits = Counter(self._gone_peer_wait_s)
        for p in self.peers.values():
            waits[f"{p.sysid}/{p.compid}"] += p.waited_wall_s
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
        if self.mjpeg is not None:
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


def _name(msg) -> str:
    raw = msg.name
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def _open_mjpeg(port: int):
    """The stand-in camera's live view for people (companion.io.mjpeg, shared code)."""
    from companion.io.mjpeg import MjpegServer

    return MjpegServer("127.0.0.1", port, title="stand-in camera").start()


def _mjpeg_push(server, image) -> None:
    server.publish(image)


def _close(server) -> None:
    server.close()
