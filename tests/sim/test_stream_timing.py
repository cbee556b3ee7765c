"""The streams' timing as a real autopilot's (sim/mavlink_io/stream_timing.py): seeded, in
order, the intervals' spread as configured, and a lockstep run with it repeats exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.mavlink_io.stream_timing import StreamDelays, StreamTiming
from tests.sim.test_lockstep import ScriptedPeer, _lockstep_run

ATTITUDE = 30


def _intervals_ms(timing: StreamTiming, seed: int = 0, n: int = 4000) -> np.ndarray:
    delays = StreamDelays(timing, seed, 0)
    release = [delays.release_s(ATTITUDE, k * 0.01) for k in range(n)]  # a 100 Hz stream
    return np.diff(release) * 1000.0


def test_off_by_default_and_exact_when_off():
    assert not StreamTiming().active
    assert np.allclose(_intervals_ms(StreamTiming()), 10.0)


def test_the_intervals_spread_as_configured():
    # half-normal delays of scale s: intervals' std sqrt(2 (1 - 2/pi)) s = 0.85 s; 4000
    # intervals of a fixed seed (no chance involved): within 5 %
    gaps = _intervals_ms(StreamTiming(jitter_ms=3.5))
    assert np.std(gaps) == pytest.approx(0.853 * 3.5, rel=0.05)
    assert np.mean(gaps) == pytest.approx(10.0, abs=0.05)  # the stream keeps its rate
    assert gaps.min() >= 0.0  # in order


@given(seed=st.integers(0, 2**31), p=st.floats(0.0, 0.2), jitter=st.floats(0.0, 20.0))
def test_in_order_never_early_and_seeded(seed, p, jitter):
    timing = StreamTiming(jitter_ms=jitter, stall_probability=p, stall_ms=300.0)
    a, b = StreamDelays(timing, seed, 0), StreamDelays(timing, seed, 0)
    last = -1.0
    for k in range(200):
        t = k * 0.004
        r = a.release_s(ATTITUDE + k % 3, t)
        assert r >= t and r >= last
        assert r == b.release_s(ATTITUDE + k % 3, t)  # the same seed, the same timing
        last = r


def test_a_stall_holds_every_message_after_it():
    delays = StreamDelays(StreamTiming(stall_probability=1.0, stall_ms=490.0), 0, 0)
    assert delays.release_s(ATTITUDE, 0.0) == pytest.approx(0.49)
    assert delays.release_s(ATTITUDE, 0.01) == pytest.approx(0.50)


class RecordingPeer(ScriptedPeer):
    """The scripted lockstep peer, noting at which tick each ATTITUDE arrived."""

    def __init__(self, port: int):
        super().__init__(port)
        self.attitudes: list[tuple[int, int]] = []  # (tick ms, time_boot_ms)

    def messages(self):
        msgs = super().messages()
        tick = self.ticks[-1] if self.ticks else -1
        self.attitudes += [(tick, m.time_boot_ms) for m in msgs if m.get_type() == "ATTITUDE"]
        return msgs


def _recorded(tmp_path, name: str, telemetry: dict) -> RecordingPeer:
    peers: list[RecordingPeer] = []

    def factory(port: int) -> RecordingPeer:
        peers.append(RecordingPeer(port))
        return peers[-1]

    _lockstep_run(tmp_path, name, tables_extra={"telemetry": telemetry}, peer_factory=factory)
    return peers[0]


def test_a_lockstep_run_with_stream_timing_repeats_exactly(tmp_path):
    timing = {"jitter_ms": 12.0, "stall_probability": 0.01, "stall_ms": 100.0}
    one, two = (_recorded(tmp_path, n, timing) for n in ("a", "b"))
    assert one.attitudes == two.attitudes and len(one.attitudes) > 200
    stamps = [s for _, s in one.attitudes]
    assert stamps == sorted(stamps)  # in order
    exact = _recorded(tmp_path, "exact", {})
    late = sum(tick > s for tick, s in one.attitudes)
    assert late > sum(tick > s for tick, s in exact.attitudes)  # later ticks: held
