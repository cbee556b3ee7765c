"""The recorder: flies the identification experiments against a running SITL and logs them.

The shell of `python -m sim.identification record` (docs/STANDIN.md "Identifying a real
autopilot"). It speaks plain MAVLink with pymavlink, as a ground station and a companion
would: asks for the streams, selects the modes, arms, takes off, checks the hold mode with the
sticks centred and (ArduPilot) at minimum throttle, then streams SET_ATTITUDE_TARGET at
50 Hz through the segments of `sim/identification/plan.py`. Every received message and every
command sent goes to one JSON-lines file with the receive or send time on this host's
monotonic clock, which `sim/identification/analysis.py` reads.

ArduPilot SITL's RC input is a UDP port (5501 + 10 x instance) taking eight little-endian
uint16 PWM values; without it the throttle channel reads 1000 (docs/SITL.md §5.3).
"""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from pathlib import Path

from pymavlink import mavutil

from companion.link import modes
from sim.identification.plan import Segment, experiment
from sim.identification.truth import TRUTH_MESSAGE, TruthSample, truth_from_message

SETPOINT_HZ = 50.0
STREAMS_HZ = {"ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 100.0, "HIGHRES_IMU": 100.0,
              "LOCAL_POSITION_NED": 50.0, "ATTITUDE_TARGET": 50.0, "HEARTBEAT": 0.0}
TAKEOFF_ALT_M = 3.0
# The recorder's own altitude hold while it flies attitude steps (on the true height):
# second order with a 0.7 s time constant, well inside either autopilot's attitude loop.
HOLD_KP_1_S2 = 2.0
HOLD_KD_1_S = 2.8
HOLD_KI_1_S3 = 0.6
G = 9.80665


def _plain(value: object) -> object:
    """JSON for what pymavlink's `to_dict` leaves as bytes (payloads, signatures)."""
    if isinstance(value, bytes | bytearray):
        return list(value)
    raise TypeError(f"cannot record a {type(value).__name__}")


class RecorderError(RuntimeError):
    """The SITL did not do what the experiment needs (no link, arming refused, ...)."""


class Recorder:
    """One MAVLink session with a SITL, every message and command logged as JSON lines."""

    def __init__(self, url: str, dialect: str, out: Path, rc_port: int | None) -> None:
        self.dialect = modes.check_dialect(dialect)
        self.key = self.dialect.value
        self.out = out
        self._file = out.open("w")
        self._lock = threading.Lock()
        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=190,
                                               dialect="ardupilotmega")
        self._stop = threading.Event()
        self.truth: TruthSample | None = None
        self.heartbeat: dict | None = None
        self.local_position: dict | None = None
        self._rc = [1500] * 8
        self._rc_port = rc_port
        self._rc_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if rc_port else None
        self._reader = threading.Thread(target=self._read_loop, daemon=True)

    # ------------------------------------------------------------- logging and reading

    def log(self, record: dict) -> None:
        record["t"] = time.monotonic()
        with self._lock:
            self._file.write(json.dumps(record, default=_plain) + "\n")

    def event(self, event: str, **fields) -> None:
        self.log({"event": event, **fields})

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            fields = msg.to_dict()
            if msg.get_srcSystem() != self.conn.target_system and self.heartbeat is not None:
                continue
            self.log({"msg": fields})
            kind = fields["mavpackettype"]
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.heartbeat = fields
            elif kind == "LOCAL_POSITION_NED":
                self.local_position = fields
            else:
                truth = truth_from_message(fields)
                if truth is not None:
                    self.truth = truth
            if self._rc_sock is not None and kind == "HEARTBEAT":
                self._send_rc()

    def _send_rc(self) -> None:
        self._rc_sock.sendto(struct.pack("<8H", *self._rc), ("127.0.0.1", self._rc_port))

    def set_throttle_pwm(self, pwm: int) -> None:
        """ArduPilot SITL's throttle stick (channel 3); the others stay centred."""
        self._rc[2] = pwm
        self.event("rc", channels=list(self._rc))
        if self._rc_sock is not None:
            self._send_rc()

    # ------------------------------------------------------------- commands

    def start(self, timeout_s: float = 60.0) -> None:
        hb = self.conn.wait_heartbeat(timeout=timeout_s)
        if hb is None:
            raise RecorderError(f"no HEARTBEAT within {timeout_s:g} s")
        self.event("link", system=self.conn.target_system)
        self._reader.start()
        if self._rc_sock is not None:
            self.set_throttle_pwm(1000)  # ArduCopter arms only with the throttle down
        truth_name, truth_id = TRUTH_MESSAGE[self.key]
        wanted = dict(STREAMS_HZ)
        wanted[truth_name] = 100.0
        for name, hz in wanted.items():
            if hz <= 0:
                continue
            msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
            self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            self.event("stream_request", name=name, hz=hz)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.conn.target_system, 1, cmd, 0, *p)
        self.log({"sent": "COMMAND_LONG", "command": cmd, "params": p})

    def set_mode(self, name: str) -> int:
        info = modes.resolve(self.key, name)
        self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, *info.set_mode_params())
        self.event("mode_request", mode=info.name, custom_mode=info.custom_mode)
        return info.custom_mode

    def wait_mode(self, name: str, timeout_s: float = 5.0) -> None:
        want = modes.resolve(self.key, name).custom_mode
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.heartbeat is not None and self.heartbeat["custom_mode"] == want:
                return
            time.sleep(0.01)
        raise RecorderError(f"mode {name} not reported within {timeout_s:g} s")

    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat["base_mode"] & 128)

    def arm(self, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            for _ in range(20):
                time.sleep(0.1)
                if self.armed():
                    self.event("armed")
                    return
            time.sleep(2.0)
        raise RecorderError(f"arming refused for {timeout_s:g} s")

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(self.conn.target_system, 1, name.encode(), value,
                                     mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        self.log({"sent": "PARAM_SET", "name": name, "value": value})

    def takeoff(self, alt_m: float) -> None:
        if self.key == "px4":
            self.set_param("MIS_TAKEOFF_ALT", alt_m)
            time.sleep(0.3)
            nan = float("nan")
            self.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan,
                         nan)
        else:
            self.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        self.event("takeoff", alt_m=alt_m)

    def wait_height(self, ground_alt: float, height_m: float, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.truth is not None and self.truth.alt_m - ground_alt >= height_m:
                return
            time.sleep(0.05)
        raise RecorderError(f"did not reach {height_m:g} m within {timeout_s:g} s")

    def attitude_target(self, roll: float, pitch: float, yaw: float, thrust: float) -> None:
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
             cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]
        boot_ms = int((time.monotonic() - self._t0) * 1e3) & 0xFFFFFFFF
        self.conn.mav.set_attitude_target_send(boot_ms, self.conn.target_system, 1, 7, q,
                                               0.0, 0.0, 0.0, thrust)
        self.log({"sent": "SET_ATTITUDE_TARGET", "roll": roll, "pitch": pitch, "yaw": yaw,
                  "thrust": thrust})

    # ------------------------------------------------------------- the experiment

    def fly_segments(self, segments: list[Segment], hover: float, yaw: float,
                     ground_alt: float) -> float:
        """Stream the segments' setpoints; returns the hold's final hover estimate."""
        ref_alt = ground_alt + TAKEOFF_ALT_M
        integral = 0.0
        period = 1.0 / SETPOINT_HZ
        for seg in segments:
            self.event("segment", name=seg.name, duration_s=seg.duration_s,
                       roll_deg=seg.roll_deg, pitch_deg=seg.pitch_deg, thrust=seg.thrust)
            end = time.monotonic() + seg.duration_s
            roll, pitch = math.radians(seg.roll_deg), math.radians(seg.pitch_deg)
            next_t = time.monotonic()
            while next_t < end:
                truth = self.truth
                if seg.thrust is not None:
                    thrust = seg.thrust
                else:
                    err = ref_alt - truth.alt_m
                    integral = max(-0.5, min(0.5, integral + err * period))
                    accel = HOLD_KP_1_S2 * err - HOLD_KD_1_S * truth.climb_m_s + (
                        HOLD_KI_1_S3 * integral)
                    tilt = math.cos(truth.roll) * math.cos(truth.pitch)
                    thrust = hover * (1.0 + accel / G) / max(tilt, 0.7)
                    thrust = max(0.1, min(0.9, thrust))
                self.attitude_target(roll, pitch, yaw, thrust)
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        return hover * (1.0 + HOLD_KI_1_S3 * integral / G)

    def run(self, hover_guess: float) -> None:
        self._t0 = time.monotonic()
        self.start()
        deadline = time.monotonic() + 30.0
        while self.truth is None or self.heartbeat is None:
            if time.monotonic() > deadline or not self._reader.is_alive():
                raise RecorderError("no true state (SIM_STATE / HIL_STATE_QUATERNION) within "
                                    "30 s: is this a SITL, and does it answer "
                                    "SET_MESSAGE_INTERVAL?")
            time.sleep(0.1)
        time.sleep(2.0)
        ground_alt = self.truth.alt_m
        self.event("ground", alt_m=ground_alt, local=self.local_position)
        if self.key == "ardupilot":
            self.set_mode("guided")
            self.wait_mode("guided")
        self.arm()
        self.takeoff(TAKEOFF_ALT_M)
        self.wait_height(ground_alt, TAKEOFF_ALT_M - 0.3, 40.0)
        time.sleep(6.0)
        self.event("airborne", alt_m=self.truth.alt_m, local=self.local_position)
        if self._rc_sock is not None:
            self.set_throttle_pwm(1500)  # centred: the hold modes read it as no climb
        # The hold mode with the sticks centred, then (ArduPilot) at minimum throttle.
        self.set_mode("hold")
        self.wait_mode("hold")
        time.sleep(5.0)
        if self.key == "ardupilot":
            self.set_throttle_pwm(1000)
            time.sleep(1.5)
            self.set_throttle_pwm(1500)
            time.sleep(4.0)
        yaw = self.truth.yaw
        # Setpoints first (PX4 wants a stream before OFFBOARD), then the attitude mode.
        self.event("attitude_mode_prestream")
        self.fly_segments([Segment("prestream", 1.0)], hover_guess, yaw, ground_alt)
        attitude_mode = modes.ATTITUDE_CONTROL_MODE[self.dialect]
        self.set_mode(attitude_mode)
        hover = self.fly_segments([Segment("enter", 3.0)], hover_guess, yaw, ground_alt)
        self.fly_segments(experiment(hover), hover, yaw, ground_alt)
        self.set_mode("hold")
        self.wait_mode("hold")
        time.sleep(3.0)
        self.set_mode("land")
        deadline = time.monotonic() + 40.0
        while self.armed() and time.monotonic() < deadline:
            time.sleep(0.2)
        self.event("done", armed=self.armed())

    def close(self) -> None:
        self._stop.set()
        if self._reader.is_alive():
            self._reader.join(timeout=1.0)
        self._file.close()
