"""The companion's MAVLink link as `[service]` describes it: URL, ids, the pinned autopilot
(ids and address) and signing (docs/SAFETY.md 4-6)."""

from __future__ import annotations

import socket

from companion.link.mavlink_link import MavlinkLink
from companion.link.signing import settings_from
from companion.link.udp import Address
from companion.service.config import ServiceConfig


def autopilot_address(text: str) -> Address | None:
    """`[service] autopilot_address` "HOST:PORT" (validated by the config) or None."""
    if not text:
        return None
    host, _, port = text.rpartition(":")
    return socket.gethostbyname(host), int(port)  # compared with datagrams' sources


def link_for(svc: ServiceConfig) -> MavlinkLink:
    """The link (not opened); ValueError (a `SigningError` among them) says what is wrong."""
    signing = settings_from(svc.signing_key_file, svc.signing_passphrase,
                            svc.signing_required, svc.signing_state_file)
    return MavlinkLink(svc.link_url, baud=svc.baud, source_system=svc.source_system,
                       source_component=svc.source_component,
                       autopilot_system=svc.autopilot_system_id,
                       autopilot_component=svc.autopilot_component_id,
                       autopilot_address=autopilot_address(svc.autopilot_address),
                       signing=signing if signing.enabled else None)
