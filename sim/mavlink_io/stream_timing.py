"""When each streamed telemetry message leaves a link (pure, seeded): a real autopilot's
streams do not leave on the exact schedule of their stamps. ArduCopter SITL sent its 100 Hz
streams with 3.0 ms std of the intervals, PX4 SIH with 12 ms and stalls of up to 0.49 s on a
loaded host (docs/STANDIN.md). Off by default; with `[telemetry] jitter_ms` or stalls set,
each streamed message is held after it was built (its stamp stays its sample time):

- a half-normal delay of scale `jitter_ms` (the intervals' std is then about 0.85 x it);
- with probability `stall_probability` per message, the link stalls: that message and every
  one after it wait `stall_ms`;
- in order: a message never leaves before one streamed earlier on its link.

Every draw is a keyed hash of (seed, link, message id, sample time), as the MAVLink faults'
(sim/mavlink_io/links.py): in lockstep a run repeats exactly, and one message's draw never
shifts another's.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from statistics import NormalDist

_NORMAL = NormalDist()


@dataclass(frozen=True)
class StreamTiming:
    jitter_ms: float = 0.0
    stall_probability: float = 0.0
    stall_ms: float = 0.0

    @property
    def active(self) -> bool:
        return self.jitter_ms > 0 or (self.stall_probability > 0 and self.stall_ms > 0)


class StreamDelays:
    """One link's release times for its streamed messages."""

    def __init__(self, timing: StreamTiming, seed: int, link_id: int) -> None:
        self.timing = timing
        self._key = hashlib.blake2b(f"stream-timing/{seed}/{link_id}".encode(),
                                    digest_size=32).digest()
        self._last_release_s = -math.inf

    def _uniforms(self, msgid: int, t_s: float) -> tuple[float, float]:
        data = msgid.to_bytes(4, "little") + int(round(t_s * 1e6)).to_bytes(8, "little",
                                                                             signed=True)
        digest = hashlib.blake2b(data, digest_size=16, key=self._key).digest()
        return ((int.from_bytes(digest[:8], "little") + 0.5) / 2.0 ** 64,
                int.from_bytes(digest[8:], "little") / 2.0 ** 64)

    def release_s(self, msgid: int, t_s: float) -> float:
        """When the message `msgid` built at simulated time `t_s` leaves (>= t_s)."""
        timing = self.timing
        u_delay, u_stall = self._uniforms(msgid, t_s)
        delay_s = timing.jitter_ms * 1e-3 * _NORMAL.inv_cdf(0.5 + 0.5 * u_delay)
        release = t_s + delay_s
        if u_stall < timing.stall_probability:
            release = max(release, t_s + timing.stall_ms * 1e-3)
        release = max(release, self._last_release_s)
        self._last_release_s = release
        return release
