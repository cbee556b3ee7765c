"""Which received messages may enter the link at all (before routing, the tick gate, any
handler): the autopilot's ids only from the autopilot's address, values that can be true,
signatures that check. Each refusal is counted (`LinkCounters`), and logged once per kind.

The autopilot's address (UDP) is the one given (`udpout`, `[service] autopilot_address`) or
the source of the first HEARTBEAT that identifies the autopilot, which on a signed link has a
good signature. Once pinned it never moves: a message carrying the autopilot's ids from any
other address is a stranger's, and the link writes to that address only
(`companion.link.udp`). Other systems' messages pass on to the router, which counts them and
never takes them for the autopilot's.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from companion.link.protocol import RawFrame
from companion.link.results import LinkCounters
from companion.link.udp import Address
from companion.link.validation import invalid_reason

log = logging.getLogger("companion.link")

# claims_autopilot(msg): would this HEARTBEAT identify the autopilot (Router's criteria)?
ClaimsAutopilot = Callable[[Any], bool]
AutopilotIds = Callable[[], "tuple[int, int] | None"]


def _source(msg: Any) -> tuple[int, int]:
    if type(msg) is RawFrame:
        data = msg.data
        return (data[5], data[6]) if data[0] == 0xFD else (data[3], data[4])
    return msg.get_srcSystem(), msg.get_srcComponent()


class Admission:
    """The gate in front of the router."""

    def __init__(self, counters: LinkCounters, *, autopilot_ids: AutopilotIds,
                 claims_autopilot: ClaimsAutopilot, pinned: Address | None,
                 on_pinned: Callable[[Address], None]) -> None:
        """`autopilot_ids()`: the identified autopilot's (system, component), else None;
        `pinned`: the autopilot's address if known in advance; `on_pinned(addr)` when it is
        learnt."""
        self._counters = counters
        self._autopilot_ids = autopilot_ids
        self._claims_autopilot = claims_autopilot
        self.address: Address | None = pinned
        self._on_pinned = on_pinned
        self._logged: set[str] = set()

    def admit(self, msgs: list[Any], source: Address | None) -> list[Any]:
        """The messages of one read (one datagram on UDP, from `source`) that may enter."""
        ids = self._autopilot_ids()
        out: list[Any] = []
        for msg in msgs:
            if type(msg) is not RawFrame:
                mtype = msg.get_type()
                if mtype == "BAD_DATA":
                    if "signature" in str(getattr(msg, "reason", "")):
                        self._counters.bad_signature += 1
                        self._once("signature", "refused a frame without a good signature "
                                   f"(from {source})")
                        continue
                    out.append(msg)  # the router counts garbage and bad CRCs
                    continue
                if source is not None and self.address is None and ids is None \
                        and mtype == "HEARTBEAT" and self._claims_autopilot(msg):
                    self.address = source
                    self._on_pinned(source)
            if source is not None and self.address is not None and source != self.address \
                    and ids is not None and _source(msg) == ids:
                self._counters.foreign_autopilot_ids += 1
                self._once("foreign", f"refused messages carrying the autopilot's ids "
                           f"{ids[0]}/{ids[1]} from {source[0]}:{source[1]}; the autopilot "
                           f"is at {self.address[0]}:{self.address[1]}")
                continue
            if type(msg) is not RawFrame:
                reason = invalid_reason(msg)
                if reason is not None:
                    self._counters.invalid_values += 1
                    self._once(f"invalid {msg.get_type()}",
                               f"refused {msg.get_type()}: {reason}")
                    continue
            out.append(msg)
        return out

    def _once(self, kind: str, text: str) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("link: %s (logged once; counted in the link status)", text)
