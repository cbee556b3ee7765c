"""The stand-in's side of the lockstep protocol (docs/LOCKSTEP.md): peers joining and
leaving, their acknowledgements, the end-of-tick barrier and the messages a pipelined peer
sent that are held until the tick they answer has been applied.

Time advances in ticks; each tick ends with a tick marker to every peer and waits for every
joined peer's acknowledgement (a silent peer is dropped after `peer_timeout_s`). A pipelined
peer (`Join.PIPELINED`) runs one tick behind: the stand-in simulates tick k+1 while the peer
works on tick k, and what the peer sent in answer to tick k takes effect at t_{k+1}. The
messages themselves are `companion.wire.lockstep`'s.
"""

from __future__ import annotations

import select
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.wire import lockstep as wire
from sim.autopilot.mavconst import INFO, WARNING
from sim.config import LockstepConfig
from sim.plant import StepClock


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


class LockstepLinks(Protocol):
    """What the lockstep needs of the stand-in's links (sim.link_pump.LinkPump)."""

    def send_to_link(self, link_id: int, msg, exempt: bool = False) -> None: ...
    def send_batches(self) -> None: ...
    def poll_links(self) -> None: ...
    def process_now(self, msg, link_id: int) -> None: ...
    def drain_outbox(self) -> None: ...
    def send_heartbeats(self, exempt: bool = False) -> None: ...
    def udp_sockets(self) -> list: ...
    def has_tcp(self) -> bool: ...


class TickClock(Protocol):
    """The autopilot's clock and its STATUSTEXT queue (sim.autopilot.core.Autopilot)."""

    @property
    def time_boot_ms(self) -> int: ...
    @property
    def time_usec(self) -> int: ...
    def statustext(self, severity: int, text: str) -> None: ...


class TickRecords(Protocol):
    """The frame stream's end-of-tick records (sim.camera_feed.CameraFeed)."""

    last_published_seq: int

    def publish_tick(self, t_us: int, flush: bool) -> None: ...


def is_control(msg) -> bool:
    """A lockstep control message (a peer's join, leave or acknowledgement)."""
    return msg.get_type() == "NAMED_VALUE_INT" and wire.is_control(msg.name)


def _named_int(fields: wire.NamedValueInt) -> mavlink.MAVLink_named_value_int_message:
    return mavlink.MAVLink_named_value_int_message(fields.time_boot_ms, fields.name_bytes,
                                                   fields.value)


class Lockstep:
    """The peers of a lockstep run and the tick barrier."""

    def __init__(self, cfg: LockstepConfig, enabled: bool, clock: TickClock,
                 steps: StepClock, counters: Counter[str]) -> None:
        self.cfg = cfg
        self.enabled = enabled
        self.clock = clock
        self.steps = steps
        self.counters = counters
        self.links: LockstepLinks | None = None  # set once the links exist
        self.frames: TickRecords | None = None  # set when frames are published
        self.peers: dict[tuple[int, int, int], Peer] = {}
        self.pipelined_peers = 0  # how many joined peers run one tick behind
        self.in_barrier = False
        self._gone_peer_wait_s: Counter[str] = Counter()  # waits of peers that left

    # ---------------------------------------------------------------- control

    def control(self, msg, link_id: int) -> None:
        """A peer's join/leave or tick acknowledgement."""
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        request = wire.from_peer(msg.name, msg.time_boot_ms, msg.value)
        now_ms = self.clock.time_boot_ms
        if isinstance(request, wire.Join):
            if request is not wire.Join.LEAVE and self.enabled:
                if key not in self.peers:
                    # joined before time started: it owes the first tick (t = 0); joined
                    # during a tick's wait: it starts with the next tick
                    acked = -1 if self.steps.step_index == 0 and not self.in_barrier else now_ms
                    lag = request.lag_ticks
                    self.peers[key] = Peer(*key, acked_ms=acked,
                                           waiting_since_wall=time.monotonic(), lag_ticks=lag)
                    self._count_pipelined()
                    self.clock.statustext(INFO, f"Lockstep peer {key[1]}/{key[2]} joined"
                                          + (" (pipelined)" if lag else ""))
                answer = self.cfg.tick_ms
            else:
                peer = self.peers.get(key)
                if peer is not None:
                    self._forget_peer(peer)
                answer = wire.NOT_IN_LOCKSTEP
            self.links.send_to_link(link_id, _named_int(wire.join_answer(now_ms, answer)),
                                    exempt=True)
        elif isinstance(request, wire.TickAck):
            self.note_ack(msg, link_id)

    def note_ack(self, msg, link_id: int) -> None:
        peer = self.peers.get((link_id, msg.get_srcSystem(), msg.get_srcComponent()))
        if peer is not None:
            peer.acked_ms = max(peer.acked_ms, int(msg.time_boot_ms))

    def _count_pipelined(self) -> None:
        self.pipelined_peers = sum(1 for p in self.peers.values() if p.lag_ticks)

    # ------------------------------------------------------- pipelined peers

    def hold_for_peer(self, msg, link_id: int) -> bool:
        """A pipelined peer's message is held until its tick is applied; True if held.

        Its acknowledgement counts at once (the barrier waits for it); the message itself,
        like everything the peer sent before it, takes effect one tick after the tick it
        answers, whatever the moment it arrived: so the run repeats exactly."""
        try:
            peer = self.peers.get((link_id, msg.get_srcSystem(), msg.get_srcComponent()))
            if peer is None or not peer.lag_ticks:
                return False
            mtype = msg.get_type()
            named = mtype == "NAMED_VALUE_INT"
            if named and wire.is_lockstep(msg.name):
                return False  # joining and leaving act at once
            ack = None
            if mtype == "SET_ATTITUDE_TARGET" or (named and wire.is_tick(msg.name)):
                ack = int(msg.time_boot_ms)
                peer.acked_ms = max(peer.acked_ms, ack)
        except Exception:  # noqa: BLE001 - a malformed message is the handler's to count
            return False
        peer.held.append((msg, ack))
        return True

    def _release_held(self, now_ms: int) -> None:
        """Apply what each pipelined peer sent up to its acknowledgement of the tick
        `lag_ticks` before `now_ms`, in arrival order; keep what answers later ticks."""
        tick_ms = self.cfg.tick_ms
        for peer in list(self.peers.values()):
            if not peer.held:
                continue
            due_ms = wire.owed_ms(now_ms, peer.lag_ticks, tick_ms)
            cut = 0
            for i, (_msg, ack) in enumerate(peer.held):
                if ack is not None and ack <= due_ms:
                    cut = i + 1
            if cut:
                batch, peer.held = peer.held[:cut], peer.held[cut:]
                self._apply_held(batch, peer.link)

    def _apply_held(self, batch: list, link_id: int) -> None:
        for msg, _ack in batch:
            self.links.process_now(msg, link_id)

    def _forget_peer(self, peer: Peer) -> None:
        """A peer leaves (or is dropped): what it sent still takes effect, now."""
        self.peers.pop((peer.link, peer.sysid, peer.compid), None)
        self._count_pipelined()
        self._gone_peer_wait_s[f"{peer.sysid}/{peer.compid}"] += peer.waited_wall_s
        held, peer.held = peer.held, []
        self._apply_held(held, peer.link)

    # ---------------------------------------------------------------- pacing

    def steps_per_tick(self, dt_s: float) -> int:
        """Physics steps in one tick (a tick must be a whole number of them)."""
        steps = self.cfg.tick_ms / 1000.0 / dt_s
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"lockstep.tick_ms = {self.cfg.tick_ms} is not a whole "
                             f"number of physics steps of {dt_s * 1000:g} ms")
        return int(round(steps))

    def tick_boundary(self) -> None:
        """The start of a tick: with peers, end the last one at the barrier; without, just
        serve the links."""
        if self.peers:
            self.tick_barrier()
        else:
            self.links.poll_links()

    def tick_barrier(self) -> None:
        """End of a lockstep tick: markers out, then wait for every peer's acknowledgement."""
        links = self.links
        now_ms = self.clock.time_boot_ms
        if self.frames is not None:
            # The tick record follows the tick's frames on the frame stream. A peer waits for
            # it (or for the frame the marker names), so nothing here waits for delivery.
            self.frames.publish_tick(self.clock.time_usec, self.cfg.flush_frames)
        last_seq = self.frames.last_published_seq if self.frames is not None else wire.NO_FRAME
        marker = _named_int(wire.tick_marker(now_ms, last_seq))
        start = time.monotonic()
        self.in_barrier = True
        for peer in self.peers.values():
            peer.waiting_since_wall = start
            links.send_to_link(peer.link, marker, exempt=True)
        # one datagram per link (while it fits): the tick's telemetry, then its marker
        links.send_batches()
        fds = links.udp_sockets()
        timeout = self.cfg.peer_timeout_s
        tick_ms = self.cfg.tick_ms

        def waiting() -> list[Peer]:
            # a pipelined peer owes the tick before this one
            return [p for p in self.peers.values()
                    if p.acked_ms < wire.owed_ms(now_ms, p.lag_ticks, tick_ms)]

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
            if readable or links.has_tcp():
                links.poll_links()
        if self.pipelined_peers:
            self._release_held(now_ms)
            links.drain_outbox()
        self.in_barrier = False
        links.send_batches()  # e.g. the STATUSTEXT of a dropped peer

    def _drop_peer(self, peer: Peer) -> None:
        self._forget_peer(peer)
        self.counters["lockstep_peers_dropped"] += 1
        self.clock.statustext(WARNING, f"Lockstep peer {peer.sysid}/{peer.compid} dropped")
        self.links.drain_outbox()

    def wait_for_peers(self, stopped) -> None:
        """Before time starts: announce ourselves once a second until `wait_for_peers`
        peers joined (or `join_timeout_s`, or `stopped()`)."""
        want = self.cfg.wait_for_peers
        if not want:
            return
        links = self.links
        deadline = time.monotonic() + self.cfg.join_timeout_s
        next_hb = 0.0
        fds = links.udp_sockets()
        while len(self.peers) < want and time.monotonic() < deadline and not stopped():
            if time.monotonic() >= next_hb:
                links.send_heartbeats(exempt=True)
                next_hb = time.monotonic() + 1.0
            if fds:
                select.select(fds, [], [], 0.05)
            else:
                time.sleep(0.05)
            links.poll_links()
        if len(self.peers) < want:
            self.counters["lockstep_join_timeout"] += 1

    def peer_waits(self) -> Counter[str]:
        """Wall time spent waiting for each peer ("sysid/compid"), joined or gone."""
        waits = Counter(self._gone_peer_wait_s)
        for p in self.peers.values():
            waits[f"{p.sysid}/{p.compid}"] += p.waited_wall_s
        return waits
