"""Who the autopilot is, and where each received message goes.

- Identity: the first HEARTBEAT from component 1 whose `autopilot` is PX4 (12) or ArduPilot
  (3), not a GCS or an onboard computer, and of the configured system id if one is set; the
  target ids come from the message source (pymavlink's `wait_heartbeat` leaves
  target_component 0: docs/WIRE.md §4.6 item 3). Everything else is counted.
- Routing: the autopilot's messages go to the link's own readers (`handlers` by type), the
  cache and the subscribers; other sources' to the "@any" subscribers; undecoded frames
  are counted, cached and handed to the raw feed.
- Restarts: a message type's time_boot_ms going back by more than a second is a reboot
  (compared per type: out-of-order UDP and types stamped at different moments never look
  like one); a HEARTBEAT after a gap, or after the link reopened, is a restart too. Either
  tells the restart subscribers why, and the link re-requests its streams.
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
from companion.link.streams import MessageCache
from companion.link.subscriptions import Subscriptions
from companion.link.timesync import REBOOT_TIME_STEP_MS
from companion.link.urls import ParsedUrl

log = logging.getLogger("companion.link")

HEARTBEAT_GAP_S = 3.0  # the autopilot heard again after this much silence: re-request streams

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
        self._boot_ms_by_type: dict[str, int] = {}
        self._restart_callbacks: list[Callable[[str], None]] = []
        self._restore_on_heartbeat = False
        self.non_autopilot_heartbeats: dict[tuple[int, int], int] = {}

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
            self._subs.dispatch_any_source(msg)
            return
        self._from_autopilot(mtype, msg, now)

    def _handle_raw(self, frame: RawFrame) -> None:
        """An undecoded frame from the autopilot: counted, cached, timed, logged raw."""
        now = self._now()
        self._counters.received += 1
        self._cache.note(frame.name, frame, now)
        self._subs.dispatch_raw(frame.data)

    def _maybe_identify(self, msg: Any, src: tuple[int, int]) -> None:
        is_autopilot = (
            src[1] == MAV_COMP_ID_AUTOPILOT1
            and msg.autopilot in AUTOPILOT_DIALECT_IDS
            and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)
            and (self.autopilot_system == 0 or src[0] == self.autopilot_system)
        )
        if not is_autopilot:
            self.non_autopilot_heartbeats[src] = self.non_autopilot_heartbeats.get(src, 0) + 1
            self._counters.ignored_heartbeats += 1
            return
        dialect = modes.dialect_from_autopilot(msg.autopilot)
        self.identity = AutopilotIdentity(src[0], src[1], dialect, msg.type, msg.autopilot)
        self._on_identified(self.identity)
        log.info("autopilot found: system %d component %d, %s, MAV_TYPE %d", src[0], src[1],
                 dialect, msg.type)

    def _from_autopilot(self, mtype: str, msg: Any, now: float) -> None:
        boot_ms = getattr(msg, "time_boot_ms", None)  # the types stamped on the boot clock
        if boot_ms is not None:
            self._check_reboot(mtype, int(boot_ms))
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        else:
            handler = self.handlers.get(mtype)
            if handler is not None and handler(msg, now) is False:
                return
        self._cache.note(mtype, msg, now)
        self._subs.dispatch(mtype, msg)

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
    def _check_reboot(self, mtype: str, boot_ms: int) -> None:
        if not self.detect_reboots:
            return
        last = self._boot_ms_by_type.get(mtype)
        self._boot_ms_by_type[mtype] = boot_ms
        if last is None or boot_ms + REBOOT_TIME_STEP_MS >= last:
            return
        log.warning("autopilot time went backwards (%s %d -> %d ms): it rebooted", mtype,
                    last, boot_ms)
        self._counters.reboots += 1
        self._on_reboot()
        self._boot_ms_by_type = {mtype: boot_ms}
        self.restarted(f"the autopilot rebooted ({mtype} time went from {last} to "
                       f"{boot_ms} ms)")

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
