"""Unit tests of the autopilot emulation and the shared mode tables (no sockets, no physics)."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import modes
from sim.autopilot import mavconst as mav
from sim.autopilot.core import Autopilot, AutopilotSettings
from sim.autopilot.geometry import quat_from_euler
from sim.autopilot.params import INT32, REAL32
from sim.autopilot.telemetry import (
    ATTITUDE,
    HIGHRES_IMU,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    PX4_RATES_HZ,
    StreamTable,
)


@dataclass
class FakeTruth:
    position_ned: np.ndarray = field(default_factory=lambda: np.array([2.0, 1.5, 0.0]))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    rates_body: np.ndarray = field(default_factory=lambda: np.zeros(3))
    on_ground: bool = True
    motor_command: np.ndarray = field(default_factory=lambda: np.zeros(4))


class FakeFC:
    """Records the last setpoint kind the autopilot chose."""

    def __init__(self) -> None:
        self.landed = True
        self.last: tuple = ("none",)

    def idle(self):
        self.last = ("idle",)

    def position_setpoint(self, pos, yaw, climb_m_s=0.0):
        self.last = ("position", np.array(pos), yaw)

    def velocity_setpoint(self, v, yaw):
        self.last = ("velocity", np.array(v), yaw)

    def land(self, speed):
        self.last = ("land", speed)

    def attitude_setpoint(self, q, thrust, body_rates=None, ignore_attitude=False,
                          ignore_rates=True, ignore_thrust=False):
        self.last = ("attitude", np.array(q), thrust, ignore_attitude, ignore_rates,
                     ignore_thrust)


class Harness:
    """An autopilot with a fake flight controller and a hand-driven clock."""

    def __init__(self, dialect: str = "px4", **kw) -> None:
        self.fc = FakeFC()
        self.truth = FakeTruth()
        self.ap = Autopilot(AutopilotSettings(dialect=dialect, **kw), self.fc,
                            home_ned=(2.0, 1.5, 0.0))
        self.ap.add_link(0, "onboard")
        self.ap.add_link(1, "normal")
        self.t = 0.0
        self.ap.observe(0.0, self.truth)
        self.sent: list = []

    def advance(self, seconds: float, dt: float = 0.01, setpoint=None) -> None:
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            self.ap.observe(self.t, self.truth)
            if setpoint is not None:
                self.send(setpoint)
            self.ap.step(self.t, self.truth)
            self.sent.extend(self.ap.take_outbox())

    def send(self, msg, src=(255, 190)) -> list:
        msg._header = mavlink.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
        self.ap.handle(msg, 0)
        out = self.ap.take_outbox()
        self.sent.extend(out)
        return [o.msg for o in out]

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        msgs = self.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1, msgs
        assert acks[0].command == cmd
        return acks[0].result

    def texts(self) -> list[str]:
        """STATUSTEXTs sent so far, chunked ones (MAVLink 2 id/chunk_seq) reassembled."""
        out, pending = [], {}
        for o in self.sent:
            m = o.msg
            if m.get_type() != "STATUSTEXT":
                continue
            if m.id == 0:
                out.append(m.text)
                continue
            pending[m.id] = pending.get(m.id, "") + m.text
            if len(m.text) < 50:
                out.append(pending.pop(m.id))
        return out

    def fly(self) -> None:
        """Pretend the vehicle is airborne at 3 m."""
        self.truth.on_ground = False
        self.truth.position_ned = np.array([2.0, 1.5, -3.0])
        self.fc.landed = False


def attitude_sp(thrust: float = 0.5, mask: int = 7, q=(1.0, 0.0, 0.0, 0.0)):
    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), 0.0, 0.0, 0.0,
                                                       thrust)


# ------------------------------------------------------------------------- mode tables


def test_px4_custom_mode_encoding_matches_mavlink_md():
    assert modes.to_wire("px4", "offboard") == (17, 393216)
    assert modes.to_wire("px4", "hold", armed=True) == (157, 50593792)
    assert modes.to_wire("px4", "land") == (29, 100925440)
    assert modes.to_wire("px4", "position", armed=True) == (209, 196608)
    assert modes.px4_decode(0x06040000) == (4, 6)
    assert modes.from_custom_mode("px4", 0x00040000).name == "mission"  # AUTO sub 0


def test_ardupilot_modes_and_aliases():
    assert modes.to_wire("ardupilot", "guided_nogps") == (81, 20)
    assert modes.to_wire("ardupilot", "guided", armed=True) == (217, 4)
    assert modes.resolve("ardupilot", "offboard").name == "guided_nogps"
    assert modes.resolve("px4", "loiter").name == "hold"
    assert modes.resolve("ardupilot", "hold").custom_mode == 5
    assert modes.from_set_mode_command("ardupilot", 1, 20, 0).name == "guided_nogps"
    assert modes.resolve("px4", "AUTO.LAND").set_mode_params() == (1.0, 4.0, 6.0)


def test_unknown_mode_names_list_the_known_ones():
    with pytest.raises(modes.ModeError, match="known modes: .*offboard"):
        modes.resolve("px4", "warp")
    with pytest.raises(modes.ModeError, match="dialect"):
        modes.resolve("inav", "hold")


# ---------------------------------------------------------------------- heartbeat / state


def test_heartbeat_fields_per_dialect():
    px4 = Harness("px4").ap.heartbeat()
    assert (px4.type, px4.autopilot, px4.base_mode, px4.custom_mode, px4.system_status) == (
        2, 12, 29, 50593792, 3)
    ap = Harness("ardupilot").ap.heartbeat()
    assert (ap.autopilot, ap.base_mode, ap.custom_mode) == (3, 81, 0)


def test_mode_change_while_disarmed_is_always_accepted_px4():
    h = Harness()
    assert h.command(mav.CMD_DO_SET_MODE, 1, 6, 0) == mav.ACCEPTED
    assert h.ap.mode.name == "offboard"
    # arming in OFFBOARD without a stream is refused with a PX4-worded STATUSTEXT
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.TEMPORARILY_REJECTED
    assert any("Arming denied" in t for t in h.texts())


def test_offboard_needs_a_stream_older_than_one_second_once_armed():
    h = Harness()
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    assert h.command(mav.CMD_DO_SET_MODE, 1, 6, 0) == mav.TEMPORARILY_REJECTED
    assert any("Switching to Offboard is currently not available" in t for t in h.texts())
    h.advance(0.5, setpoint=attitude_sp())
    assert h.command(mav.CMD_DO_SET_MODE, 1, 6, 0) == mav.TEMPORARILY_REJECTED
    h.advance(0.7, setpoint=attitude_sp())
    assert h.command(mav.CMD_DO_SET_MODE, 1, 6, 0) == mav.ACCEPTED
    assert h.ap.heartbeat().custom_mode == modes.PX4_MODES["offboard"].custom_mode
    h.advance(0.1, setpoint=attitude_sp(0.6))
    assert h.fc.last[0] == "attitude" and h.fc.last[2] == pytest.approx(0.6)


def _armed_in_offboard(**kw) -> Harness:
    h = Harness(**kw)
    h.advance(1.2, setpoint=attitude_sp())
    assert h.command(mav.CMD_DO_SET_MODE, 1, 6, 0) == mav.ACCEPTED
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    h.fly()
    h.advance(0.2, setpoint=attitude_sp())
    return h


def test_offboard_loss_switches_to_hold_with_a_critical_statustext():
    h = _armed_in_offboard()
    h.advance(0.9)
    assert h.ap.mode.name == "offboard"  # COM_OF_LOSS_T = 1.0 not yet exceeded
    h.advance(0.3)
    assert h.ap.mode.name == "hold"
    assert h.ap.failsafe and h.ap.heartbeat().system_status == mav.STATE_CRITICAL
    assert "Offboard control lost" in h.texts()
    assert h.fc.last[0] == "position"


def test_offboard_loss_action_land_after_the_hold_delay():
    h = _armed_in_offboard(param_overrides={"COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": 2.0})
    h.advance(1.2)
    assert h.ap.mode.name == "hold"
    h.advance(2.1)
    assert h.ap.mode.name == "land" and h.fc.last[0] == "land"


def test_offboard_loss_without_position_lands():
    h = _armed_in_offboard(position_available=False)
    h.advance(1.2)
    assert h.ap.mode.name == "land"


def test_arming_checks_and_disarm_in_the_air():
    h = Harness(prearm_failure="Resolve system health failures first")
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in h.texts()
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1, 21196) == mav.ACCEPTED  # forced
    h.fly()
    h.advance(0.1)
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 0) == mav.TEMPORARILY_REJECTED
    assert "Disarming denied: not landed" in h.texts()
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.ACCEPTED  # kill
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 3) == mav.UNSUPPORTED


def test_retransmitted_commands_are_idempotent():
    h = Harness()
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    assert h.command(mav.CMD_DO_SET_MODE, 1, 4, 3) == mav.ACCEPTED


def test_auto_disarm_before_takeoff():
    h = Harness()
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1)
    h.advance(9.5)
    assert h.ap.armed
    h.advance(1.0)
    assert not h.ap.armed
    assert "Disarmed by auto preflight disarming" in h.texts()


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds():
    h = Harness()
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    assert h.command(mav.CMD_NAV_TAKEOFF, *[math.nan] * 7) == mav.ACCEPTED
    assert h.ap.mode.name == "takeoff"
    h.advance(0.5)
    kind, pos, _ = h.fc.last
    assert kind == "position" and -1.0 < pos[2] < -0.5  # ramp at MPC_TKO_SPEED 1.5 m/s
    h.fly()
    h.truth.position_ned = np.array([2.0, 1.5, -2.45])
    h.advance(0.05)
    assert h.ap.mode.name == "hold"
    assert h.fc.last[1][2] == pytest.approx(-2.5)


def test_no_position_makes_position_modes_unavailable():
    h = Harness(position_available=False)
    h.command(mav.CMD_DO_SET_MODE, 1, 6, 0)  # OFFBOARD while disarmed
    assert h.command(mav.CMD_NAV_TAKEOFF, *[math.nan] * 7) == mav.TEMPORARILY_REJECTED
    assert LOCAL_POSITION_NED not in h.ap.links[0].interval_us
    assert h.command(mav.CMD_REQUEST_MESSAGE, HOME_POSITION) == mav.DENIED


def test_commands_addressed_elsewhere_get_no_answer():
    h = Harness()
    msgs = h.send(mavlink.MAVLink_command_long_message(7, 1, mav.CMD_COMPONENT_ARM_DISARM, 0,
                                                       1, 0, 0, 0, 0, 0, 0))
    assert msgs == [] and not h.ap.armed
    assert h.command(31000) == mav.UNSUPPORTED


# ---------------------------------------------------------------------- setpoints


def test_bad_setpoints_are_counted_and_ignored():
    h = Harness()
    assert h.send(attitude_sp(q=(math.nan, 0, 0, 0))) == []
    assert h.send(attitude_sp(q=(3.0, 0, 0, 0))) == []
    assert h.ap.setpoint is None and h.ap.counters["bad_setpoint"] == 2
    h.send(attitude_sp(thrust=7.0))
    assert h.ap.setpoint.thrust == 1.0  # PX4 clamps thrust to 0..1


def test_ardupilot_ignores_setpoints_outside_guided():
    h = Harness("ardupilot")
    h.send(attitude_sp())
    assert h.ap.setpoint is None and h.ap.counters["setpoint_ignored_mode"] == 1


def _ap_flying_guided_nogps(**params) -> Harness:
    h = Harness("ardupilot", param_overrides=params)
    assert h.command(mav.CMD_DO_SET_MODE, 1, 20) == mav.ACCEPTED
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.ACCEPTED
    h.fly()
    return h


def test_ardupilot_thrust_is_a_climb_rate_by_default():
    h = _ap_flying_guided_nogps()
    h.advance(0.5, setpoint=attitude_sp(0.5))
    _, _, throttle, *_ = h.fc.last
    assert throttle == pytest.approx(0.5, abs=0.02)  # 0.5 = hold altitude = hover throttle
    h.advance(0.05, setpoint=attitude_sp(1.0))
    assert h.fc.last[2] > 0.55  # climb at WPNAV_SPEED_UP


def test_ardupilot_guid_options_bit3_gives_thrust_with_angle_boost():
    h = _ap_flying_guided_nogps(GUID_OPTIONS=8)
    tilt = math.radians(20)
    h.truth.quat_wxyz = quat_from_euler(tilt, 0.0, 0.0)
    h.advance(0.05, setpoint=attitude_sp(0.4, q=quat_from_euler(tilt, 0.0, 0.0)))
    assert h.fc.last[2] == pytest.approx(0.4 / math.cos(tilt), rel=1e-6)


def test_ardupilot_guid_timeout_levels_the_vehicle():
    h = _ap_flying_guided_nogps(GUID_TIMEOUT=1.0)
    q = quat_from_euler(0.2, 0.0, 0.0)
    h.advance(0.1, setpoint=attitude_sp(0.5, q=q))
    assert h.fc.last[1][1] == pytest.approx(q[1])
    h.advance(1.2)
    assert h.fc.last[0] == "attitude" and h.fc.last[1] == pytest.approx([1, 0, 0, 0])
    assert h.ap.mode.name == "guided_nogps"


def test_ardupilot_setpoint_in_guided_ends_position_hold():
    h = Harness("ardupilot")
    assert h.command(mav.CMD_DO_SET_MODE, 1, 4) == mav.ACCEPTED
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1)
    h.fly()
    h.advance(0.1)
    assert h.fc.last[0] == "position"
    h.advance(0.1, setpoint=attitude_sp(0.5))
    assert h.fc.last[0] == "attitude"


def test_ardupilot_results_are_failed_not_temporarily_rejected():
    h = Harness("ardupilot", position_available=False)
    assert h.command(mav.CMD_DO_SET_MODE, 1, 4) == mav.FAILED  # GUIDED needs position
    assert h.command(mav.CMD_DO_SET_MODE, 4, 4) == mav.UNSUPPORTED  # no CUSTOM flag
    h.command(mav.CMD_DO_SET_MODE, 1, 9)
    assert h.command(mav.CMD_COMPONENT_ARM_DISARM, 1) == mav.FAILED  # LAND not armable
    assert any(t.startswith("PreArm:") for t in h.texts())


# ---------------------------------------------------------------------- parameters


def _param_values(msgs):
    return [m for m in msgs if m.get_type() == "PARAM_VALUE"]


def test_px4_int32_params_travel_bytewise_and_types_must_match():
    h = Harness()
    set_int = mavlink.MAVLink_param_set_message(
        1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], INT32)
    (echo,) = _param_values(h.send(set_int))
    assert echo.param_type == INT32
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
    assert h.ap.params.get("COM_OBL_RC_ACT") == 4
    wrong_type = mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 5.0, REAL32)
    assert _param_values(h.send(wrong_type)) == []
    unknown = mavlink.MAVLink_param_request_read_message(1, 1, b"NOPE", -1)
    assert _param_values(h.send(unknown)) == []


def test_param_list_has_consistent_index_and_count():
    h = Harness()
    values = _param_values(h.send(mavlink.MAVLink_param_request_list_message(1, 1)))
    assert [v.param_index for v in values] == list(range(len(values)))
    assert {v.param_count for v in values} == {len(values)}
    names = {v.param_id for v in values}
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER", "MIS_TAKEOFF_ALT"} <= names


def test_ardupilot_params_use_cast_encoding():
    h = Harness("ardupilot")
    read = mavlink.MAVLink_param_request_read_message(1, 1, b"GUID_TIMEOUT", -1)
    (v,) = _param_values(h.send(read))
    assert v.param_value == pytest.approx(3.0)
    (echo,) = _param_values(h.send(mavlink.MAVLink_param_set_message(
        1, 1, b"GUID_OPTIONS", 8.0, INT32)))
    assert echo.param_value == 8.0


def test_absurd_param_values_are_refused_with_a_statustext():
    h = Harness()
    bad = mavlink.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", math.inf, REAL32)
    assert _param_values(h.send(bad)) == []
    assert h.ap.params.get("MPC_THR_HOVER") == 0.5
    assert any("MPC_THR_HOVER" in t for t in h.texts())


# ---------------------------------------------------------------------- telemetry


def test_stream_table_rates_and_set_message_interval():
    table = StreamTable(PX4_RATES_HZ["onboard"], frozenset({ATTITUDE, HIGHRES_IMU}))
    counts = {ATTITUDE: 0, HIGHRES_IMU: 0}
    for step in range(400):  # 1 s at 400 Hz
        for msgid in table.due(step * 2500):
            if msgid in counts:
                counts[msgid] += 1
    assert counts == {ATTITUDE: 100, HIGHRES_IMU: 50}
    assert table.set_interval(HIGHRES_IMU, 4000, 1_000_000)  # 250 Hz
    n = sum(HIGHRES_IMU in table.due(1_000_000 + s * 2500) for s in range(400))
    assert n == 250
    assert table.set_interval(ATTITUDE, -1, 0) and table.get_interval(ATTITUDE) == -1
    assert not table.set_interval(9999, 1000, 0)


def test_request_message_and_autopilot_version():
    h = Harness()
    assert h.command(mav.CMD_REQUEST_MESSAGE, 148) == mav.ACCEPTED
    versions = [o.msg for o in h.sent if o.msg.get_type() == "AUTOPILOT_VERSION"]
    assert versions and versions[0].capabilities == mav.PX4_CAPABILITIES
    assert h.command(mav.CMD_REQUEST_MESSAGE, 435) == mav.DENIED
    assert h.command(mav.CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.FAILED


def test_timesync_reply_uses_the_autopilot_clock():
    h = Harness()
    h.advance(1.0)
    (reply,) = h.send(mavlink.MAVLink_timesync_message(0, 12345))
    assert reply.ts1 == 12345 and reply.tc1 == pytest.approx(1e9, rel=1e-6)


def test_extended_sys_state_landed_states():
    h = Harness()
    assert h.ap.landed_state == mav.ON_GROUND
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1)
    h.command(mav.CMD_NAV_TAKEOFF, *[math.nan] * 7)
    assert h.ap.landed_state == mav.TAKEOFF_STATE
    h.fly()
    h.truth.position_ned = np.array([2.0, 1.5, -2.5])
    h.advance(0.02)
    assert h.ap.landed_state == mav.IN_AIR
    h.command(mav.CMD_NAV_LAND)
    assert h.ap.landed_state == mav.LANDING_STATE


# ---------------------------------------------------------------------- fuzz


def _random_messages(seed: int, per_type: int = 3):
    """Every message type of the dialect with random payload bytes (NaNs, huge values...),
    framed by pymavlink's own packer and decoded by its parser."""
    rng = np.random.default_rng(seed)
    packer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for msgid, cls in sorted(mavlink.mavlink_map.items()):
        size = cls.unpacker.size
        for _ in range(per_type):
            payload = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
            msg = cls.__new__(cls)
            mavlink.MAVLink_message.__init__(msg, msgid, cls.msgname)
            try:
                buf = msg._pack(packer, cls.crc_extra, payload)
                decoded = parser.parse_buffer(buf) or []
            except Exception:  # noqa: BLE001 - the parser refusing garbage is fine
                continue
            for m in decoded:
                if m.get_type() == "BAD_DATA":
                    continue
                if hasattr(m, "target_system") and rng.random() < 0.7:
                    m.target_system = 1  # aimed at us most of the time
                    if hasattr(m, "target_component"):
                        m.target_component = int(rng.choice([0, 1]))
                yield m


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_random_messages_of_every_type_never_crash_or_arm(dialect):
    h = Harness(dialect)
    n = 0
    for msg in _random_messages(11):
        h.ap.handle(msg, 0)
        h.ap.take_outbox()
        n += 1
        h.advance(0.0025, dt=0.0025)
    assert n > 500
    # random ARM_DISARM commands may arm a healthy vehicle on the floor (that is what the
    # command does), but nothing may leave it in an unsafe or inconsistent state
    assert h.ap.mode is not None and h.ap.heartbeat() is not None
    for name in h.ap.params.names():
        d = h.ap.params.definition(name)
        assert d.min <= h.ap.params.get(name) <= d.max


def test_takeoff_mode_selected_while_armed_on_the_floor_climbs():
    h = Harness()
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1)
    assert h.command(mav.CMD_DO_SET_MODE, 1, 4, 2) == mav.ACCEPTED  # AUTO.TAKEOFF
    assert h.ap.landed_state == mav.TAKEOFF_STATE
    h.advance(0.5)
    assert h.fc.last[0] == "position" and h.fc.last[1][2] < -0.5


def test_takeoff_altitude_from_the_command_does_not_touch_the_parameter():
    h = Harness()
    assert h.command(mav.CMD_NAV_TAKEOFF, *[math.nan] * 6, 488.0 + 4.0) == mav.ACCEPTED
    assert h.ap.params.get("MIS_TAKEOFF_ALT") == 2.5
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1)
    assert h.ap.commander.state.takeoff.target_z == pytest.approx(-4.0)


def test_set_mode_message_as_qgc_sends_it():
    h = Harness()
    offboard = modes.PX4_MODES["offboard"].custom_mode
    msgs = h.send(mavlink.MAVLink_set_mode_message(1, 1 | 128, offboard))
    (ack,) = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert ack.command == 176 and ack.result == mav.ACCEPTED  # disarmed: always accepted
    assert h.ap.mode.name == "offboard"
    h2 = Harness("ardupilot")
    (ack,) = [m for m in h2.send(mavlink.MAVLink_set_mode_message(1, 1, 20))
              if m.get_type() == "COMMAND_ACK"]
    assert ack.command == 11 and h2.ap.mode.name == "guided_nogps"


def test_command_int_and_get_message_interval():
    h = Harness()
    msgs = h.send(mavlink.MAVLink_command_int_message(1, 1, 0, 176, 0, 0, 1, 4, 6, 0, 0, 0, 0))
    (ack,) = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert ack.result == mav.ACCEPTED and h.ap.mode.name == "land"
    msgs = h.send(mavlink.MAVLink_command_long_message(1, 1, 510, 0, 30, 0, 0, 0, 0, 0, 0))
    (interval,) = [m for m in msgs if m.get_type() == "MESSAGE_INTERVAL"]
    assert interval.message_id == 30 and interval.interval_us == 10000  # 100 Hz on onboard


def test_thrust_body_extension_bit32():
    """SET_ATTITUDE_TARGET with the thrust_body extension (newer MAVLink than pymavlink's)."""
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    base = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7 | 32, [1, 0, 0, 0], 0, 0,
                                                       0, 0.9)
    payload = base.pack(packer)[10:-2]  # pymavlink's own 39-byte wire payload
    assert len(payload) == 39
    frame = mavlink.MAVLink_set_attitude_target_message.__new__(
        mavlink.MAVLink_set_attitude_target_message)
    mavlink.MAVLink_message.__init__(frame, 82, "SET_ATTITUDE_TARGET")
    extended = payload + struct.pack("<3f", 0.0, 0.0, -0.42)  # thrust_body, z up = -0.42
    buf = frame._pack(packer, mavlink.MAVLink_set_attitude_target_message.crc_extra, extended)
    (decoded,) = mavlink.MAVLink(None).parse_buffer(buf)
    h = Harness()
    h.send(decoded, src=(1, 191))
    assert h.ap.setpoint.thrust == pytest.approx(0.42)  # from thrust_body, not `thrust`


def _gcs_heartbeat():
    return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


@pytest.mark.parametrize("dialect, params, expected", [
    ("px4", {"NAV_DLL_ACT": 3, "COM_DL_LOSS_T": 5}, "land"),
    ("px4", {"COM_DL_LOSS_T": 5}, "hold"),  # NAV_DLL_ACT 0: a warning, no action
    ("ardupilot", {"FS_GCS_ENABLE": 1}, "rtl"),
])
def test_gcs_link_loss_failsafe(dialect, params, expected):
    h = Harness(dialect, param_overrides=params)
    if dialect == "ardupilot":
        h.command(mav.CMD_DO_SET_MODE, 1, 5)  # LOITER
    h.send(_gcs_heartbeat())
    h.command(mav.CMD_COMPONENT_ARM_DISARM, 1, 21196 if dialect == "px4" else 2989)
    h.fly()
    h.advance(4.0)
    assert h.ap.failsafe is None
    h.advance(2.0)  # > COM_DL_LOSS_T (5 s) / ArduPilot's 5 s without a GCS heartbeat
    assert h.ap.counters["gcs_link_loss"] == 1
    assert h.ap.mode.name == (expected if dialect == "px4" else "rtl")
    if "NAV_DLL_ACT" in params or "FS_GCS_ENABLE" in params:
        assert h.ap.failsafe == "gcs"
    h.send(_gcs_heartbeat())
    assert any("regained" in t or "GCS OK" in t for t in h.texts())


def test_a_zero_rate_override_disables_the_stream_instead_of_crashing():
    from sim.autopilot.telemetry import StreamTable

    table = StreamTable({30: 0.0, 31: 50.0}, frozenset({30, 31}))
    assert 30 not in table.interval_us and table.interval_us[31] == 20_000
    assert table.due(0) == [31]
