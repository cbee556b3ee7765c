"""The stand-in's MAVLink links and what flows through them: received messages routed to
the autopilot (signing, protocol version, forwarding between links, lockstep control),
its outbox, heartbeats and the telemetry streams due after each physics step.

PX4 SITL's port layout: the API link (the companion, MAVSDK), the GCS link (QGroundControl,
MAVProxy) and, for ArduPilot, a TCP port. While a run is under way each link collects what
it sends and writes it as a few datagrams per batch (`send_batches`).
"""

from __future__ import annotations

import select
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.dialect import Dialect
from sim.autopilot.core import Autopilot
from sim.autopilot.handlers import setup_signing_refusal
from sim.autopilot.outbox import Outgoing
from sim.config import SimConfig
from sim.lockstep import Lockstep, is_control
from sim.mavlink_io.framing import Signing
from sim.mavlink_io.links import LinkFaults, TcpLink, UdpLink, is_for
from sim.mavlink_io.stream_timing import StreamDelays, StreamTiming
from sim.plant import StepClock

API_LINK, GCS_LINK, TCP_LINK = 0, 1, 2
# Unsigned frames still accepted while signatures are required (docs/WIRE.md §5.3):
# PX4: RADIO_STATUS, ADSB_VEHICLE, COLLISION; ArduPilot: RADIO_STATUS, RADIO.
_PX4_UNSIGNED_OK = frozenset({109, 246, 247})
_AP_UNSIGNED_OK = frozenset({109, 166})


class LinkPump:
    """The links, and every message in or out of them."""

    def __init__(self, cfg: SimConfig, ap: Autopilot, lockstep: Lockstep, clock: StepClock,
                 counters: Counter[str], *, seed: int, keep_outbox: bool) -> None:
        self.cfg = cfg
        self.ap = ap
        self.lockstep = lockstep
        self.counters = counters
        self.seed = seed
        self.sysid = cfg.autopilot.sysid
        self.clock = clock  # the simulated time messages are sent at
        self.links: dict[int, UdpLink | TcpLink] = {}
        self.signing_key: bytes | None = None
        self.keep_outbox = keep_outbox  # scripted runs keep what the autopilot sent
        self.outbox_log: list[Outgoing] = []
        self._hb_faults = (cfg.faults.heartbeat_gap_start_s, cfg.faults.heartbeat_gap_end_s)
        tel = cfg.telemetry
        self._timing = StreamTiming(tel.jitter_ms, tel.stall_probability, tel.stall_ms)
        self._stream_delays: dict[int, StreamDelays] = {}  # per link, with the timing on

    # ------------------------------------------------------------------ setting up

    def open(self) -> None:
        """Bind the configured links (released again if one of them fails)."""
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
            if self.cfg.autopilot.dialect == Dialect.ARDUPILOT and lc.tcp_port:
                self.links[TCP_LINK] = TcpLink(
                    TCP_LINK, "tcp", "normal", (lc.bind_host, lc.tcp_port), sysid=self.sysid,
                    compid=Autopilot.COMPID, faults=faults, seed=self.seed)
                self.links[TCP_LINK].configure_output(f.suppress_messages, f.mavlink1_only)
        except OSError:
            self.close()
            raise
        if self._timing.active:
            self._stream_delays = {link_id: StreamDelays(self._timing, self.seed, link_id)
                                   for link_id in self.links}

    def attach(self) -> None:
        """Register the links with the autopilot; follow MAV_PROTO_VER and signing."""
        for link_id, link in self.links.items():
            self.ap.add_link(link_id, link.profile)
        self._apply_proto_ver()
        self.ap.params.listeners.append(self._on_param_change)
        self.set_signing_key(self.cfg.signing.key())

    def close(self) -> None:
        for link in self.links.values():
            link.close()
        self.links.clear()

    def udp_sockets(self) -> list[UdpLink]:
        return [link for link in self.links.values() if isinstance(link, UdpLink)]

    def has_tcp(self) -> bool:
        return any(isinstance(link, TcpLink) for link in self.links.values())

    # ------------------------------------------------------------------ incoming

    def poll_links(self) -> None:
        # idle UDP sockets: one select() for all instead of recvfrom()s raising EAGAIN
        udp = self.udp_sockets()
        ready = select.select(udp, (), (), 0)[0] if udp else ()
        for link_id, link in list(self.links.items()):
            if isinstance(link, UdpLink) and link not in ready:
                continue
            for msg, _addr in link.poll():
                self.process(msg, link_id)
        self.drain_outbox()
        self.send_batches()  # answers go out now, not at the end of the next tick

    def process(self, msg, link_id: int) -> None:
        """A received message: held for a pipelined lockstep peer, or handled now."""
        if self.lockstep.pipelined_peers and self.lockstep.hold_for_peer(msg, link_id):
            return
        self.process_now(msg, link_id)

    def process_now(self, msg, link_id: int) -> None:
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
            refusal = setup_signing_refusal(self.ap, msg, self.signing_key is not None)
            if refusal is not None:
                self.counters[refusal] += 1
                return
            key = bytes(msg.secret_key)
            self.set_signing_key(None if not any(key) else key)
            self.counters["setup_signing"] += 1
            return
        if is_control(msg):
            self.lockstep.control(msg, link_id)  # never subject to the loss fault
            return
        if mtype == "SET_ATTITUDE_TARGET" and self.lockstep.peers:
            self.lockstep.note_ack(msg, link_id)  # a setpoint lost below still acknowledges
        link = self.links.get(link_id)
        if link is not None and link.incoming_lost(msg, self.clock.t_s):
            return
        handle, forward = is_for(msg, self.sysid, Autopilot.COMPID)
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == Autopilot.COMPID:
            self.counters["spoofed_own_id"] += 1  # someone using our own ids: ignore
            return
        if forward and self.cfg.links.forwarding and len(self.links) > 1:
            buf = msg.get_msgbuf()
            for other_id, other in self.links.items():
                if other_id != link_id:
                    other.send_raw(bytes(buf), self.clock.t_s)
            self.counters["forwarded"] += 1
        if handle:
            self.ap.handle(msg, link_id)
        else:
            self.counters["not_addressed_to_us"] += 1  # another system's: forwarded only

    def inject(self, msg, link: int = API_LINK, src: tuple[int, int] = (255, 190)) -> list:
        """Hand the autopilot a message as if it had arrived on `link` from `src`; returns
        what the autopilot answered (COMMAND_ACK, PARAM_VALUE, STATUSTEXT...)."""
        msg._header = mavlink.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
        self.ap.handle(msg, link)
        out = self.ap.take_outbox()
        self.outbox_log.extend(out)
        for o in out:
            targets = self.links.values() if o.link is None else (
                [self.links[o.link]] if o.link in self.links else [])
            for lk in targets:
                lk.send(o.msg, self.clock.t_s)
        return [o.msg for o in out]

    # ------------------------------------------------------------------ outgoing

    def drain_outbox(self) -> None:
        outbox = self.ap.take_outbox()
        if self.keep_outbox:
            self.outbox_log.extend(outbox)
        for out in outbox:
            if out.link is None:
                for link in self.links.values():
                    link.send(out.msg, self.clock.t_s)
            elif out.link in self.links:
                self.links[out.link].send(out.msg, self.clock.t_s)

    def send_batches(self) -> None:
        """Write every link's collected frames (a few datagrams per link)."""
        for link in self.links.values():
            link.send_batch()

    def send_to_link(self, link_id: int, msg, exempt: bool = False) -> None:
        link = self.links.get(link_id)
        if link is not None:
            link.send(msg, self.clock.t_s, exempt=exempt)

    def send_heartbeats(self, exempt: bool = False) -> None:
        """HEARTBEAT on every link; `exempt` (peer discovery before time starts) bypasses
        the MAVLink faults, whose delays could not elapse while time stands still."""
        gap_start, gap_end = self._hb_faults
        if gap_start <= self.clock.t_s < gap_end:
            self.counters["heartbeats_suppressed_fault"] += 1
            return
        hb = self.ap.heartbeat()
        for link in self.links.values():
            link.send(hb, self.clock.t_s, exempt=exempt)

    def after_step(self) -> None:
        """The telemetry due on each link, delayed frames whose time came, the outbox."""
        ap = self.ap
        t = self.clock.t_s
        now_us = ap.time_usec
        tables = ap.links
        for link_id, link in self.links.items():
            # most steps have no stream due on a link: skip building the (empty) list
            if now_us >= tables[link_id].earliest_us:
                delays = self._stream_delays.get(link_id)
                for msg in ap.telemetry_due(link_id):
                    if delays is None:
                        link.send(msg, t)
                    else:
                        link.send_at(msg, delays.release_s(msg.get_msgId(), t))
            if link.has_delayed:
                link.flush(t)
        if ap.has_outbox:
            self.drain_outbox()

    def sent_texts(self) -> list[str]:
        """STATUSTEXTs the autopilot produced (scripted runs without links)."""
        return [o.msg.text for o in self.outbox_log if o.msg.get_type() == "STATUSTEXT"]

    def begin_batches(self) -> None:
        for link in self.links.values():
            link.begin_batch()

    def end_batches(self) -> None:
        for link in self.links.values():
            link.end_batch()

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
        """Start (32-byte key) or stop (None) signing on every link (docs/WIRE.md §5.3)."""
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        self.signing_key = key
        signing = Signing(key, self._accepts_unsigned) if key is not None else None
        for link in self.links.values():
            link.set_signing(signing)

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
