"""The link's status as plain data (`ibvs status`, the control socket's `link_status`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.link.protocol import LANDED_STATE_NAMES, message_name

if TYPE_CHECKING:
    from companion.link.mavlink_link import MavlinkLink


def link_snapshot(link: MavlinkLink) -> dict[str, Any]:
    hb = link.heartbeat
    ident = link.identity
    landed = link.landed_state()
    clock = link.autopilot_clock.estimate()
    signing = link.transport.signing
    address = link.admission.address
    return {
        "url": link.url,
        "autopilot": None if ident is None else {
            "system_id": ident.system_id, "component_id": ident.component_id,
            "dialect": ident.dialect, "mav_type": ident.mav_type},
        "autopilot_address": None if address is None else f"{address[0]}:{address[1]}",
        "heartbeat": None if hb is None else {
            "mode": hb.mode_name, "mode_label": hb.mode_label, "armed": hb.armed,
            "system_status": hb.system_status_name, "custom_mode": hb.custom_mode,
            "age_s": round(link.now() - hb.received_s, 3)},
        "landed_state": LANDED_STATE_NAMES.get(landed or 0) if landed is not None else None,
        "rates_hz": {t: round(link.rate_hz(t), 1) for t in link.message_types()},
        "counters": link.counters.as_dict(),
        "clock_offset_s": None if clock is None else round(clock.offset_s, 6),
        "link_lost": link.closed_reason,
        "signing": None if not signing.enabled else {
            "required": signing.settings.required, **signing.counts()},
        "streams_requested_hz": {message_name(i): r
                                 for i, r in link.streams.requested.items()},
    }
