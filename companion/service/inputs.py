"""What the service reads from the autopilot (typed samples from the port), stamped on the
service clock, and the observation the state machine steps on.

ATTITUDE_QUATERNION / ATTITUDE feed the control loop's attitude buffer, HIGHRES_IMU the
hover-thrust and input-gain estimates, HEARTBEAT / EXTENDED_SYS_STATE / LOCAL_POSITION_NED
the observation, NAMED_VALUE_INT the pacer (the lockstep's control messages, docs/LOCKSTEP.md).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from companion.core.hold import LocalPosition
from companion.link import modes
from companion.link.port import (
    AttitudeSample,
    AutopilotPort,
    HeartbeatState,
    ImuSample,
    NamedInt,
    PositionStamp,
    Statustext,
    Unsubscribe,
)
from companion.service import state_machine as sm
from companion.service.context import ServiceContext
from companion.service.events import EventReporter

log = logging.getLogger("companion.service")

LANDED_ON_GROUND = 1
POSITION_FRESH_S = 1.0
CRITICAL_STATUSES = (5, 6, 8)


def _guard(fn: Callable[[Any], None]) -> Callable[[Any], None]:
    """A sample the service cannot use is a logged rejection, never a crash."""

    def wrapped(sample: Any) -> None:
        try:
            fn(sample)
        except Exception as exc:
            log.warning("rejected %s: %s", type(sample).__name__, exc)
    return wrapped


class AutopilotInputs:
    def __init__(self, ctx: ServiceContext, event: EventReporter,
                 on_clock_restart: Callable[[], None]) -> None:
        """`on_clock_restart()`: the autopilot rebooted; times kept on its clock are void."""
        self._ctx = ctx
        self._event = event
        self._on_clock_restart = on_clock_restart
        # Observed state, on the service clock (autopilot time, s).
        self.heartbeat_t: float | None = None
        self.attitude_t: float | None = None
        self.position_t: float | None = None
        self.position_z_m: float | None = None  # LOCAL_POSITION_NED z (down) at position_t
        self.position_vz_m_s: float | None = None  # and its vz (down)
        self.local_position: LocalPosition | None = None  # the whole sample, for the hold
        self._last_stamp_s: float | None = None  # the newest autopilot time stamp seen

    def subscribe(self, link: AutopilotPort) -> list[Unsubscribe]:
        return [
            link.on_heartbeat(_guard(self._on_heartbeat)),
            link.on_attitude(_guard(self._on_attitude)),
            link.on_imu(_guard(self._on_imu)),
            link.on_local_position(_guard(self._on_local_position)),
            link.on_named_int(_guard(self._on_named_int)),
            link.on_statustext(_guard(self._on_statustext)),
            # a reboot / reopen: the link re-requests the streams
            link.on_autopilot_restart(
                lambda reason: self._event(f"{reason}; re-requesting the streams",
                                           severity=4)),
        ]

    # ---------------------------------------------------------------- samples
    def _on_heartbeat(self, hb: HeartbeatState) -> None:
        self.heartbeat_t = self._ctx.clock.now()

    def _stamp(self, t: float) -> float:
        last = self._last_stamp_s
        if last is not None and t < last - 1.0 and not self._ctx.lockstep:
            self._clock_restarted(last, t)
        self._last_stamp_s = t
        self._ctx.clock.observe(t)
        return t

    def _clock_restarted(self, last_s: float, now_s: float) -> None:
        """The autopilot rebooted (its time went back): every time kept on its old clock is
        void. Forgetting them makes the heartbeat count as lost until the next one (ready or
        engaged -> waiting for the autopilot: it disengages and never re-engages by itself),
        and no timer is left waiting for a time the new clock only reaches much later."""
        self.heartbeat_t = self.attitude_t = self.position_t = None
        self._ctx.last_frame_t = None
        self._on_clock_restart()
        ctx = self._ctx
        ctx.machine = replace(ctx.machine, targets_lost_since_s=None, failsafe_request_s=None)
        self._event(f"the autopilot's clock went back from {last_s:.1f} s to {now_s:.1f} s: "
                    "it rebooted", severity=4)

    def _attitude_is_repeat(self, t: float) -> bool:
        """A sample the attitude buffer would refuse whatever its values: not newer than its
        newest, and not a reboot's jump back (> 1 s), which clears the buffer. ATTITUDE and
        ATTITUDE_QUATERNION carry the same instants, so every other sample is one; skipping
        it here saves its checks, with the same buffer afterwards."""
        latest = self._ctx.control.attitude.latest_time
        return latest is not None and latest - 1.0 <= t <= latest

    def _on_attitude(self, sample: AttitudeSample) -> None:
        t = self._stamp(sample.time_s)
        if self._attitude_is_repeat(t):
            return
        if self._ctx.control.on_attitude(t, sample.q_wxyz, sample.body_rates):
            self.attitude_t = t

    def _on_imu(self, sample: ImuSample) -> None:
        if not sample.accel_gyro_valid:
            return  # docs/WIRE.md §4.5: ignore accel/gyro of an incomplete sample
        ctx = self._ctx
        landed = self.landed()
        hb = ctx.link.heartbeat if ctx.link is not None else None
        disarmed = hb is not None and not hb.armed
        fx, fy, fz = sample.specific_force
        ctx.control.on_imu(sample.time_s, fz, airborne=landed is False,
                           engaged=ctx.machine.state == sm.State.ENGAGED,
                           on_ground_idle=landed is True and disarmed,
                           specific_force_xy=(fx, fy),
                           flying_our_setpoints=self.flying_our_setpoints(),
                           vertical_speed_m_s=self._fresh_vertical_speed(sample.time_s))

    def _fresh_vertical_speed(self, t: float) -> float | None:
        """LOCAL_POSITION_NED's vz (down) when fresh at t, else None."""
        if self.position_t is None or t - self.position_t > POSITION_FRESH_S:
            return None
        return self.position_vz_m_s

    def _on_local_position(self, stamp: PositionStamp) -> None:
        self.position_t = self._stamp(stamp.time_s)
        self.position_z_m = stamp.z_m
        self.position_vz_m_s = stamp.vz_m_s
        self.local_position = None
        if stamp.position_ned is not None and stamp.velocity_ned is not None:
            self.local_position = LocalPosition(self.position_t, np.array(stamp.position_ned),
                                                np.array(stamp.velocity_ned))

    def _on_named_int(self, value: NamedInt) -> None:
        self._ctx.pacer.on_named_int(value)

    def _on_statustext(self, text: Statustext) -> None:
        ctx = self._ctx
        if ctx.flight_log is not None:
            ctx.flight_log.write("autopilot_text", {
                "t": ctx.clock.now(), "severity": text.severity, "text": text.text})

    # ---------------------------------------------------------------- derived state
    def landed(self) -> bool | None:
        link = self._ctx.link
        state = link.landed_state() if link is not None else None
        if state is None or state == 0:
            return None
        return state == LANDED_ON_GROUND

    def control_mode(self) -> str:
        """The mode the companion flies in for this autopilot (OFFBOARD, GUIDED_NOGPS)."""
        return modes.ATTITUDE_CONTROL_MODE.get(self._ctx.dialect(), "offboard")

    def heartbeat_in_control_mode(self) -> bool:
        link = self._ctx.link
        hb = link.heartbeat if link is not None else None
        return bool(hb is not None and hb.mode is not None
                    and hb.mode.name == self.control_mode())

    def flying_our_setpoints(self) -> bool:
        """The autopilot is in the companion's control mode (so it flies our setpoints): as
        the last HEARTBEAT shows, or as it accepted our DO_SET_MODE since that HEARTBEAT."""
        if self.heartbeat_in_control_mode():
            return True
        link = self._ctx.link
        accepted = link.mode_accepted if link is not None else None
        if link is None or accepted is None or accepted.mode != self.control_mode():
            return False
        hb = link.heartbeat
        return hb is None or hb.received_s < accepted.at_s

    def observe(self, t: float, engage_blocker: str | None) -> sm.Observation:
        ctx = self._ctx
        link = ctx.link
        hb = link.heartbeat if link is not None else None
        dialect = ctx.dialect()
        mode_name = hb.mode_label if hb is not None else "?"
        in_mode = self.heartbeat_in_control_mode()
        fault = ctx.control.take_fault()
        hb_age = None if self.heartbeat_t is None else max(0.0, t - self.heartbeat_t)
        att_age = None if self.attitude_t is None else max(0.0, t - self.attitude_t)
        frame_t = ctx.last_frame_t
        position_fresh = self.position_t is not None and t - self.position_t <= POSITION_FRESH_S
        z = self.position_z_m if position_fresh else None
        vz = self.position_vz_m_s if position_fresh else None
        return sm.Observation(
            t_s=t,
            link_open=bool(link is not None and link.is_open and not link.closed_reason),
            heartbeat_age_s=hb_age,
            armed=bool(hb is not None and hb.armed),
            in_control_mode=in_mode,
            mode_name=mode_name,
            dialect=dialect,
            landed=self.landed(),
            position_valid=position_fresh,
            system_critical=bool(hb is not None and hb.system_status in CRITICAL_STATUSES),
            attitude_age_s=att_age,
            targets_visible=ctx.control.targets_visible,
            fault=fault,
            depth_estimate_m=ctx.control.adaptive.dhat
            if ctx.machine.state == sm.State.ENGAGED else None,
            engage_blocker=engage_blocker,
            frame_age_s=None if frame_t is None else max(0.0, t - frame_t),
            height_m=None if z is None else -z,
            climb_rate_m_s=None if vz is None else -vz,
            tilt_deg=self._tilt_deg(),
            local_position=self.local_position if position_fresh else None,
        )

    def _tilt_deg(self) -> float | None:
        """The vehicle's tilt (body z from the vertical) in its newest attitude sample."""
        latest = self._ctx.control.attitude.latest()
        if latest is None:
            return None
        r_zz = float(latest[0][2, 2])
        return math.degrees(math.acos(max(-1.0, min(1.0, r_zz))))



