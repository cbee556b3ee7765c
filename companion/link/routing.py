"""Who the autopilot is, and where each received message goes.

- Identity: the first HEARTBEAT from the pinned ids (`[service] autopilot_system_id` /
  `autopilot_component_id`, 1/1 by default; system 0 = any system) whose `autopilot` is PX4
  (12) or ArduPilot (3), not a GCS or an onboard computer; the target ids come from the
  message source (pymavlink's `wait_heartbeat` leaves target_component 0: docs/WIRE.md
  §4.6 item 3). Any other system claiming to be an autopilot is logged once and ignored, never
  adopted; everything else is counted.
- Routing: the autopilot's messages go to the link's own readers (`handlers` by type), the
  cache and the subscribers; other sources' to the "@any" subscribers; undecoded frames
  are counted, cached and handed to the raw feed.
- Stamps and restarts (`companion.link.stamps`): a stamp that does not fit the autopilot's
  clock is refused and counted; a reboot is believed only on several stamps of one new clock
  with a HEARTBEAT among them. A HEARTBEAT after a gap, or after the link reopened, is a
  restart too. Either tells the restart subscribers why, and the link re-requests its streams.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from companion.link import modes
from companion.link.port import AutopilotIdentity, HeartbeatState
from companion.link.protocol import (
    AUTOPILOT_DIALECT_IDS,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    RawFrame,
)
from companion.link.results import LinkCounters
from companion.link.stamps import Stamp, StampCheck
from companion.link.streams import MessageCache
from companion.link.subscriptions import Subscriptions
from companion.link.urls import ParsedUrl

log = logging.getLogger("companion.link")

HEARTBEAT_GAP_S = 3.0  # the autopilot heard again after this much silence: re-request streams

BOOT_CLOCK_MAX_US = 1 << 42  # about 50 days: a larger time_usec is a UNIX time, not boot time

# What the link itself reads of the autopilot's messages (its handlers, `landed_state`):
# always decoded. Any other type is decoded only while someone subscribed to it (or to "*").
LINK_DECODES = frozenset({
    "HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "TIMESYNC", "SYSTEM_TIME", "ATTITUDE",
    "PARAM_VALUE", "EXTENDED_SYS_STATE", "AUTOPILOT_VERSION",
})

# handler(msg, local time): False = not complete yet (a chunk), not cached or dispatched
Handler = Callable[[Any, float], "bool | None"]


class Router:
    """Identifies the autopilot, detects its restarts, and routes every received message."""

    def __init__(self, *, counters: LinkCounters, now: Callable[[], float],
                 source_component: int, autopilot_system: int,
                 autopilot_component: int = MAV_COMP_ID_AUTOPILOT1,
                 subscriptions: Subscriptions, cache: MessageCache,
                 on_identified: Callable[[AutopilotIdentity], None],
                 on_restart: Callable[[str], None],
                 on_reboot: Callable[[], None],
                 heartbeat_gap_s: float = HEARTBEAT_GAP_S) -> None:
        """`on_restart(reason)` after the restart subscribers (the streams' restore);
        `on_reboot()` when a reboot voids the autopilot's clock."""
        self._counters = counters
        self._now = now
        self._source_component = source_component
        self.autopilot_system = autopilot_system
        self.autopilot_component = autopilot_component
        self._subs = subscriptions
        self._cache = cache
        self._on_identified = on_identified
        self._on_restart = on_restart
        self._on_reboot = on_reboot
        self.identity: AutopilotIdentity | None = None
        self.heartbeat: HeartbeatState | None = None
        self.handlers: dict[str, Handler] = {}
        self.heartbeat_gap_s = heartbeat_gap_s
        self.detect_reboots = True  # off for a lockstep simulation (its time is the tick's)
        self.stamps = StampCheck()
        self._claimants: set[tuple[int, int]] = set()  # other "autopilots" heard (logged)
        self._restart_callbacks: list[Callable[[str], None]] = []
        self._restore_on_heartbeat = False
        self.non_autopilot_heartbeats: dict[tuple[int, int], int] = {}
        self.other_autopilots: dict[tuple[int, int], int] = {}  # autopilots of other ids

    # ----------------------------------------------------------------- decoding
    def wants_decoded(self, name: str, src_system: int, src_component: int) -> bool:
        """Whether a frame of type `name` from that source must become a message object."""
        ident = self.identity
        if ident is None or (src_system, src_component) != (ident.system_id,
                                                            ident.component_id):
            return True  # identification and the "@any" subscribers take decoded messages
        return name in LINK_DECODES or self._subs.wants(name)

    def from_identified_autopilot(self, msg: Any) -> bool:
        ident = self.identity
        return ident is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (
            ident.system_id, ident.component_id)

    # ----------------------------------------------------------------- routing
    def handle(self, msg: Any) -> None:
        """One received message (or undecoded frame)."""
        if type(msg) is RawFrame:
            self._handle_raw(msg)
            return
        now = self._now()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:
                self._counters.bad_crc += 1
            else:
                self._counters.garbage += 1
            return
        if mtype.startswith("UNKNOWN"):
            self._counters.unknown_messages += 1
            return
        self._counters.received += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT" and self.identity is None:
            self._maybe_identify(msg, src)
        ident = self.identity
        if ident is None:
            return
        if src != (ident.system_id, ident.component_id):
            if src[0] != ident.system_id:
                self._counters.other_systems += 1
            elif src[1] != self._source_component:
                self._counters.other_components += 1
            if mtype == "HEARTBEAT":
                self._counters.ignored_heartbeats += 1
                self._note_claimant(msg, src)
            self._subs.dispatch_any_source(msg)
            return
        self._from_autopilot(mtype, msg, now)

    def _handle_raw(self, frame: RawFrame) -> None:
        """An undecoded frame from the autopilot: counted, cached, timed, logged raw."""
        now = self._now()
        self._counters.received += 1
        self._cache.note(frame.name, frame, now)
        self._subs.dispatch_raw(frame.data)

    def _looks_like_autopilot(self, msg: Any) -> bool:
        return (msg.autopilot in AUTOPILOT_DIALECT_IDS
                and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER))

    def claims_autopilot(self, msg: Any) -> bool:
        """Whether this HEARTBEAT identifies the autopilot: an autopilot's, of the pinned ids."""
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        return (src_component == self.autopilot_component and self._looks_like_autopilot(msg)
                and (self.autopilot_system == 0 or src_system == self.autopilot_system))

    def _maybe_identify(self, msg: Any, src: tuple[int, int]) -> None:
        if not self.claims_autopilot(msg):
            self.non_autopilot_heartbeats[src] = self.non_autopilot_heartbeats.get(src, 0) + 1
            self._counters.ignored_heartbeats += 1
            self._note_claimant(msg, src)
            return
        dialect = modes.dialect_from_autopilot(msg.autopilot)
        self.identity = AutopilotIdentity(src[0], src[1], dialect, msg.type, msg.autopilot)
        self._on_identified(self.identity)
        log.info("autopilot found: system %d component %d, %s, MAV_TYPE %d", src[0], src[1],
                 dialect, msg.type)

    def _note_claimant(self, msg: Any, src: tuple[int, int]) -> None:
        """Another system claiming to be an autopilot: logged once, counted, never adopted."""
        if not self._looks_like_autopilot(msg):
            return
        self.other_autopilots[src] = self.other_autopilots.get(src, 0) + 1
        self._counters.other_autopilots += 1
        if src not in self._claimants:
            self._claimants.add(src)
            log.warning("ignoring a HEARTBEAT of an autopilot as %d/%d: the link talks to "
                        "%s/%d only ([service] autopilot_system_id, autopilot_component_id)",
                        src[0], src[1], self.autopilot_system or "any", self.autopilot_component)

    def _from_autopilot(self, mtype: str, msg: Any, now: float) -> None:
        if self.detect_reboots:
            if mtype == "HEARTBEAT":
                if self.stamps.heartbeat(now):
                    self._rebooted("a HEARTBEAT and several messages on a new clock")
            elif not self._stamp_fits(mtype, msg, now):
                return
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        else:
            handler = self.handlers.get(mtype)
            if handler is not None and handler(msg, now) is False:
                return
        self._cache.note(mtype, msg, now)
        self._subs.dispatch(mtype, msg)

    def _stamp_fits(self, mtype: str, msg: Any, now: float) -> bool:
        """Whether the message's stamp (if it has one) fits the autopilot's clock; a stamp
        that completes a reboot's evidence fits its new clock."""
        autopilot_s = _stamp_s(mtype, msg)
        if autopilot_s is None:
            return True
        verdict = self.stamps.stamped(autopilot_s, now)
        if verdict is Stamp.ACCEPT:
            return True
        if verdict is Stamp.REBOOT:
            self._rebooted(f"{mtype} and several messages on a new clock, with a HEARTBEAT")
            return True
        if verdict is Stamp.FUTURE:
            self._counters.stamps_ahead += 1
        else:
            self._counters.stamps_behind += 1
        return False

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        ident = self.identity
        assert ident is not None
        previous = self.heartbeat
        if self._restore_on_heartbeat:
            self._restore_on_heartbeat = False
            self.restarted("the link was reopened")
        elif previous is not None and now - previous.received_s > self.heartbeat_gap_s:
            self.restarted(f"the autopilot is heard again after {now - previous.received_s:.1f}"
                           " s without a HEARTBEAT")
        self.heartbeat = HeartbeatState(
            custom_mode=int(msg.custom_mode), base_mode=int(msg.base_mode),
            system_status=int(msg.system_status),
            mode=modes.from_custom_mode(ident.dialect, msg.custom_mode), received_s=now)

    # ----------------------------------------------------------------- restarts
    def _rebooted(self, evidence: str) -> None:
        log.warning("the autopilot rebooted (%s)", evidence)
        self._counters.reboots += 1
        self._on_reboot()
        self.restarted(f"the autopilot rebooted ({evidence})")

    def link_reopened(self) -> None:
        """The next HEARTBEAT may be a rebooted autopilot's: treat it as a restart."""
        self._restore_on_heartbeat = True

    def on_autopilot_restart(self, callback: Callable[[str], None]) -> Callable[[], None]:
        """Call `callback(reason)` when the autopilot rebooted or is heard again after a
        HEARTBEAT gap or a reopen. Returns an unsubscribe function."""
        self._restart_callbacks.append(callback)

        def unsubscribe() -> None:
            if callback in self._restart_callbacks:
                self._restart_callbacks.remove(callback)
        return unsubscribe

    def restarted(self, reason: str) -> None:
        self._subs.notify(self._restart_callbacks, reason, "autopilot-restart")
        self._on_restart(reason)

    # ----------------------------------------------------------------- diagnosis
    def no_autopilot_message(self, url: str, parsed: ParsedUrl, timeout_s: float) -> str:
        """Why no autopilot was found, in words: what was heard instead."""
        text = f"no autopilot HEARTBEAT on {url} within {timeout_s:g} s."
        counters = self._counters
        if self.non_autopilot_heartbeats:
            heard = ", ".join(f"{s}/{c} ({n}x)"
                              for (s, c), n in self.non_autopilot_heartbeats.items())
            text += f" Heard heartbeats only from non-autopilots (system/component): {heard}."
            if self.autopilot_system:
                text += f" Looking for autopilot system id {self.autopilot_system}."
        if self.other_autopilots:
            heard = ", ".join(f"{s}/{c}" for s, c in self.other_autopilots)
            text += (f" An autopilot answered as {heard}, but the link talks only to "
                     f"{self.autopilot_system or 'any'}/{self.autopilot_component}: set "
                     "[service] autopilot_system_id / autopilot_component_id if that is "
                     "yours.")
        elif counters.garbage or counters.bad_crc:
            text += (f" Bytes arrived but were not valid MAVLink ({counters.garbage} "
                     f"garbage, {counters.bad_crc} bad CRC): wrong baud rate, or the port "
                     "does not speak MAVLink 2?")
        elif parsed.kind == "udpin":
            text += (f" Nothing arrived on UDP port {parsed.port}: is the autopilot (or "
                     f"`ibvs sim`) running and sending to this port?")
        elif parsed.is_serial:
            text += (" Nothing arrived: check the cable (TX to RX), the baud rate, and that "
                     "the flight controller port runs MAVLink (PX4 MAV_x_CONFIG, ArduPilot "
                     "SERIALx_PROTOCOL = 2).")
        else:
            text += " Nothing arrived: is the autopilot running and reachable?"
        return text


def _stamp_s(mtype: str, msg: Any) -> float | None:
    """The autopilot's boot-clock time of a stamped message, s (None: not stamped so)."""
    boot_ms = getattr(msg, "time_boot_ms", None)  # the types stamped on the boot clock
    if boot_ms is not None:
        return int(boot_ms) / 1000.0
    if mtype == "HIGHRES_IMU" and msg.time_usec < BOOT_CLOCK_MAX_US:
        return msg.time_usec / 1e6
    return None
