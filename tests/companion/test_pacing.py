"""The companion's pacers (companion/service/pacing.py) and the lockstep wire they speak
(companion/wire/lockstep.py, docs/LOCKSTEP.md): only a lockstep companion takes lockstep
control messages, and only from the autopilot its link identified."""

from __future__ import annotations

import pytest

from companion.config import CONFIG_DIR
from companion.link.mavlink_link import AutopilotIdentity, MavlinkLink, mavlink
from companion.link.port import NamedInt
from companion.service.clock import LockstepClock
from companion.service.config import load_companion_config
from companion.service.pacing import LockstepPacer, RealTimePacer
from companion.service.service import CompanionService
from companion.wire import lockstep as wire

try:
    from tests.companion.fake_autopilot import FakePort
except ImportError:  # pragma: no cover - depends on pytest's import mode
    from fake_autopilot import FakePort

AUTOPILOT = (1, 1)
STRANGER = (7, 1)  # another vehicle (or a ground station) on the same link


class _Collect:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, data: bytes) -> None:
        self.data += data


def _named(src: tuple[int, int], fields: wire.NamedValueInt):
    """A NAMED_VALUE_INT from `src` (sysid, compid), as the link decodes it."""
    sink = _Collect()
    mavlink.MAVLink(sink, srcSystem=src[0], srcComponent=src[1]).named_value_int_send(
        fields.time_boot_ms, fields.name_bytes, fields.value)
    return mavlink.MAVLink(None).decode(bytearray(sink.data))


def _service(tmp_path, clock: str) -> tuple[CompanionService, MavlinkLink]:
    cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
    cfg = cfg.model_copy(update={"service": cfg.service.model_copy(update={
        "clock": clock, "log_dir": str(tmp_path)})})
    link = MavlinkLink("udpout:127.0.0.1:9")  # never opened: messages are fed directly
    link.identity = AutopilotIdentity(*AUTOPILOT, "px4", 2, 12)
    service = CompanionService(cfg, link=link, open_camera=False, control_socket=False)
    service.inputs.subscribe(link)
    return service, link


def pipelined_clock() -> LockstepClock:
    return LockstepClock(pipelined=True)


def wire_sample(fields: wire.NamedValueInt, from_autopilot: bool = True) -> NamedInt:
    return NamedInt(fields.time_boot_ms, fields.name, fields.value, from_autopilot)


def test_a_realtime_companion_ignores_lockstep_messages_from_anyone(tmp_path):
    service, link = _service(tmp_path, "realtime")
    assert isinstance(service.pacer, RealTimePacer)
    delay = service.control.actuation_delay_s
    for src in (STRANGER, AUTOPILOT):
        link.router.handle(_named(src, wire.tick_marker(5000, 3)))
        link.router.handle(_named(src, wire.join_answer(5000, 20)))
    assert service.pacer.ignored_control == 4
    assert not service.pacer.joined
    assert service.control.actuation_delay_s == delay
    assert not link.tick_gate


def test_a_lockstep_companion_takes_ticks_only_from_its_autopilot(tmp_path):
    service, link = _service(tmp_path, "lockstep")
    pacer = service.pacer
    assert isinstance(pacer, LockstepPacer) and pacer.pipelined
    clock = pacer.clock
    link.router.handle(_named(STRANGER, wire.tick_marker(5000, 3)))
    link.router.handle(_named(STRANGER, wire.join_answer(5000, 20)))
    assert pacer.ignored_control == 2
    assert clock.last_tick_ms is None and clock.now() == 0.0
    assert not pacer.joined
    link.router.handle(_named(AUTOPILOT, wire.tick_marker(20, wire.NO_FRAME)))
    assert clock.last_tick_ms == 20 and clock.now() == pytest.approx(0.02)
    link.router.handle(_named(AUTOPILOT, wire.join_answer(20, 20)))
    assert pacer.joined
    # pipelined: the stand-in flies our setpoints one tick later
    assert service.control.actuation_delay_s == pytest.approx(0.02)
    assert pacer.ignored_control == 2


def test_other_named_values_are_not_lockstep_control(tmp_path):
    service, link = _service(tmp_path, "lockstep")
    link.router.handle(_named(STRANGER, wire.NamedValueInt(100, "BATT", 1)))
    link.router.handle(_named(AUTOPILOT, wire.NamedValueInt(100, "BATT", 1)))
    assert service.pacer.ignored_control == 0 and service.pacer.clock.last_tick_ms is None


def test_lockstep_steps_are_stamped_and_acknowledged_with_the_tick():
    port = FakePort("px4")
    pacer = LockstepPacer(pipelined_clock())
    assert pacer.stamp_ms(1.234, port) == 1234
    pacer.acknowledge(port, 1.24, setpoint_sent=True)
    assert port.sent == []  # the setpoint stamped with the tick acknowledges it
    pacer.acknowledge(port, 1.24, setpoint_sent=False)
    assert port.sent == [("NAMED_VALUE_INT", (1240, wire.TICK, wire.ACK_VALUE))]
    pacer.step_done(port)
    assert port.gate_releases == 0  # no tick gate: nothing held
    port.tick_gate = True
    pacer.step_done(port)
    assert port.gate_releases == 1
    assert pacer.frame_time_us(1.24) == 1_240_000


def test_a_realtime_step_is_stamped_on_the_link_and_sends_no_acknowledgement():
    port = FakePort("px4")
    port.t_ms = 777
    pacer = RealTimePacer()
    assert pacer.stamp_ms(1.234, port) == 777
    pacer.acknowledge(port, 1.24, setpoint_sent=False)
    pacer.step_done(port)
    assert port.sent == [] and port.gate_releases == 0
    assert not pacer.frames_per_step and pacer.frame_time_us(1.24) is None


async def test_a_pipelined_join_opens_the_tick_gate_and_sends_its_value():
    port = FakePort("px4")
    pacer = LockstepPacer(pipelined_clock())
    events: list[str] = []
    pacer.on_named_int(wire_sample(wire.join_answer(0, 20)))  # the answer is in at once
    await pacer.join(port, events.append)
    assert port.tick_gate
    assert port.sent == [("NAMED_VALUE_INT", (0, wire.LOCKSTEP, int(wire.Join.PIPELINED)))]
    assert events == ["joined the stand-in's lockstep"]
    pacer.leave(port)
    assert port.sent[-1] == ("NAMED_VALUE_INT", (0, wire.LOCKSTEP, int(wire.Join.LEAVE)))


# ------------------------------------------------------------------------------- the wire

def test_the_wire_values_are_those_of_the_contract():
    """docs/LOCKSTEP.md: the names, the join values and their meaning."""
    assert (wire.TICK, wire.LOCKSTEP) == ("TICK", "LOCKSTEP")
    assert [int(j) for j in (wire.Join.LEAVE, wire.Join.CLASSIC, wire.Join.PIPELINED)] == [0, 1, 2]
    assert wire.Join.PIPELINED.lag_ticks == 1 and wire.Join.CLASSIC.lag_ticks == 0
    assert wire.Join.of(5) is wire.Join.CLASSIC and wire.Join.of(0) is wire.Join.LEAVE
    assert wire.owed_ms(400, 1, 20) == 380 and wire.owed_ms(400, 0, 20) == 400


def test_encoders_and_decoders_agree():
    marker = wire.tick_marker(40, 7)
    assert wire.from_standin(marker.name_bytes + b"\0\0", marker.time_boot_ms,
                             marker.value) == wire.TickMarker(40, 7)
    answer = wire.join_answer(0, 20)
    decoded = wire.from_standin(answer.name, answer.time_boot_ms, answer.value)
    assert decoded == wire.JoinAnswer(0, 20) and decoded.joined and decoded.tick_s == 0.02
    assert not wire.from_standin(wire.LOCKSTEP, 0, wire.NOT_IN_LOCKSTEP).joined
    ack = wire.tick_ack(wire.to_ms(0.06))
    assert wire.from_peer(ack.name, ack.time_boot_ms, ack.value) == wire.TickAck(60)
    join = wire.join(wire.Join.PIPELINED)
    assert wire.from_peer(join.name, join.time_boot_ms, join.value) is wire.Join.PIPELINED
    assert wire.from_peer("BATT", 0, 1) is None and wire.from_standin("BATT", 0, 1) is None
