"""The demo's own MAVLink link to a real SITL: the flight plan's peer (sim/demo/plan.py's
`PlanPeer`), in real time.

It feeds `Telemetry` with the autopilot's HEARTBEAT, landed state and STATUSTEXTs and with the
simulator's true position (sim/sitl/true_state.py), never the autopilot's estimate; plays the
pilot (a mode switch from this link, not through the companion, timed by its COMMAND_ACK);
and on ArduCopter centres the RC sticks, which SITL without a transmitter holds at throttle
1000 (docs/SITL.md §5.3).
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sim.demo.processes import Process
from sim.demo.spec import FlightSpec
from sim.demo.telemetry import Telemetry
from sim.sitl.launch import Autopilot, SitlSetup
from sim.sitl.true_state import TruePoseTracker, from_hil_state_quaternion, from_sim_state

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported

PEER_IDS = (255, 190)  # a ground station's ids
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_SET_MESSAGE_INTERVAL = 511
# (message id, Hz) asked on our link; ATTITUDE stamps ArduPilot's SIM_STATE
STREAMS = {Autopilot.ARDUPILOT_SITL: ((108, 20.0), (30, 20.0), (32, 2.0), (245, 2.0),
                                      (65, 2.0)),
           Autopilot.PX4_SITL: ((115, 20.0), (32, 2.0), (245, 2.0))}
STICKS_CENTRED = (1500, 1500, 1500, 1500)  # roll, pitch, throttle, yaw (AETR order)
RC_RESEND_S = 1.0


@dataclass(frozen=True)
class PilotSwitch:
    """A mode switch the pilot made: when it was sent and accepted (the autopilot's clock)."""

    mode: str
    sent_t: float
    accepted_t: float | None = None
    result: int | None = None


class SitlPeer:
    """Our link to the SITL: telemetry for the plan, the pilot's part, the RC sticks."""

    lockstep = False
    probe = None

    def __init__(self, spec: FlightSpec, sitl: SitlSetup, say: Callable[[str], None]) -> None:
        from pymavlink import mavutil

        self.spec = spec
        self.sitl = sitl
        self.say = say
        self.conn = mavutil.mavlink_connection(sitl.demo_url, source_system=PEER_IDS[0],
                                               source_component=PEER_IDS[1])
        self.telemetry = Telemetry(say, autopilot_ids=(sitl.system_id, 1),
                                   estimate_positions=False)
        spawn = spec.start_ned_m
        self.tracker = TruePoseTracker((spawn[0], spawn[1]))
        self.companion: Process | None = None
        self.sitl_process: Process | None = None
        self.pilot_switches: list[PilotSwitch] = []
        self.last_rx_wall = time.monotonic()
        self.heard = False  # anything from the SITL yet
        self._clock: tuple[float, float] | None = None  # (boot time, wall) of the newest stamp
        self._newest_boot_s: float | None = None
        self._truth_wall: float | None = None
        self._next_request = 0.0
        self._next_heartbeat = 0.0
        self._rc_channels: tuple[int, ...] | None = None
        self._next_rc = 0.0
        self._rc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    # --- the autopilot's clock
    def now(self) -> float:
        """The autopilot's boot time now: the newest stamp, advanced on the wall clock (a
        SITL runs at real-time speed)."""
        if self._clock is None:
            return self.telemetry.t
        boot, wall = self._clock
        return boot + time.monotonic() - wall

    def _stamp(self, t_s: float) -> None:
        self._clock = (t_s, time.monotonic())

    # --- the link
    def poll(self, timeout_s: float) -> None:
        """Read what arrived (waiting up to `timeout_s`), keep the streams and sticks."""
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        while msg is not None:
            self.last_rx_wall = time.monotonic()
            self.heard = True
            self._absorb(msg)
            msg = self.conn.recv_match(blocking=False)
        self._housekeeping(time.monotonic())

    def _absorb(self, msg: Any) -> None:
        mtype = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.telemetry.autopilot_ids:
            return
        sample = None
        if mtype == "ATTITUDE":
            self._newest_boot_s = msg.time_boot_ms / 1000.0
            self._stamp(self._newest_boot_s)
        elif mtype == "SIM_STATE" and self._newest_boot_s is not None:
            sample = from_sim_state(msg, self._newest_boot_s)
        elif mtype == "HIL_STATE_QUATERNION":
            sample = from_hil_state_quaternion(msg)
        elif mtype == "RC_CHANNELS":
            self._rc_channels = (msg.chan1_raw, msg.chan2_raw, msg.chan3_raw, msg.chan4_raw,
                                 msg.chan5_raw, msg.chan6_raw, msg.chan7_raw, msg.chan8_raw)
        elif mtype == "COMMAND_ACK" and msg.command == MAV_CMD_DO_SET_MODE:
            self._pilot_acked(msg.result)
        if sample is not None:
            state = self.tracker.update(sample)
            if state is not None:
                self._truth_wall = time.monotonic()
                self._stamp(state.t_s)
                self.telemetry.add_position(state.t_s, state.position_ned)
            return
        if mtype == "HEARTBEAT":  # its mode's time as precise as our clock allows
            self.telemetry.t = max(self.telemetry.t, self.now())
        self.telemetry.absorb(msg)

    def _housekeeping(self, now: float) -> None:
        mav = self.conn.mav
        if now >= self._next_heartbeat:  # PX4's onboard link answers whoever talks to it
            self._next_heartbeat = now + 1.0
            mav.heartbeat_send(6, 8, 0, 0, 0)
        stale = self._truth_wall is None or now - self._truth_wall > 1.0
        if stale and now >= self._next_request:
            self._next_request = now + 2.0
            for msgid, hz in STREAMS[self.sitl.autopilot]:
                mav.command_long_send(self.sitl.system_id, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      msgid, 1e6 / hz, 0, 0, 0, 0, 0)
        if (self.sitl.rc_port is not None and self._rc_channels is not None
                and self.telemetry.airborne() and now >= self._next_rc):
            self._next_rc = now + RC_RESEND_S
            self._centre_sticks()

    def _centre_sticks(self) -> None:
        """Sticks 1-4 centred, channels 5-8 (the mode switch and options) where they are."""
        channels = (*STICKS_CENTRED, *self._rc_channels[4:8])
        self._rc.sendto(struct.pack("<8H", *channels), ("127.0.0.1", self.sitl.rc_port))

    # --- PlanPeer
    def command_started(self, requests_before: int | None = None) -> None:
        """Real time: a command lands when it lands (nothing to hold)."""

    def pilot_mode(self, name: str) -> None:
        """The pilot's mode switch from this link (DO_SET_MODE), not through the companion."""
        from companion.link import modes

        p1, p2, p3 = modes.resolve(self.spec.dialect, name).set_mode_params()
        self.pilot_switches.append(PilotSwitch(name, self.now()))
        self.conn.mav.command_long_send(self.sitl.system_id, 1, MAV_CMD_DO_SET_MODE, 0,
                                        p1, p2, p3, 0, 0, 0, 0)

    def _pilot_acked(self, result: int) -> None:
        if self.pilot_switches and self.pilot_switches[-1].accepted_t is None:
            last = self.pilot_switches[-1]
            self.pilot_switches[-1] = PilotSwitch(last.mode, last.sent_t, self.now(), result)

    def kill_companion(self) -> None:
        if self.companion is not None:
            self.companion.kill_hard()

    def kill_standin(self) -> None:
        if self.sitl_process is not None:
            self.sitl_process.kill_hard()

    def close(self) -> None:
        self._rc.close()
        with contextlib.suppress(Exception):
            self.conn.close()
