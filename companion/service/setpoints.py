"""The fixed-rate step: observation -> state machine -> actions (STATUSTEXT, mode requests,
replies) -> control tick -> SET_ATTITUDE_TARGET (or the lockstep acknowledgement) ->
telemetry, log, overrun watchdog and the gap between setpoints sent (`setpoint_watchdog`).
Paced by the service's pacer (companion.service.pacing): wall time, or one step per lockstep
tick (docs/LOCKSTEP.md)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Coroutine
from typing import Any

from companion.dialect import Dialect
from companion.service import state_machine as sm
from companion.service.context import ServiceContext
from companion.service.control_loop import OverrunWatchdog
from companion.service.events import EventReporter
from companion.service.requests import PendingRequest, RequestQueue

log = logging.getLogger("companion.service")


class SetpointLoop:
    def __init__(self, ctx: ServiceContext, event: EventReporter, *,
                 observe: Callable[[float], sm.Observation],
                 requests: RequestQueue,
                 thrust_is_climb_rate: Callable[[], bool],
                 frames_for_tick: Callable[[float], Coroutine[Any, Any, None]],
                 spawn: Callable[[Coroutine[Any, Any, None]], None]) -> None:
        self._ctx = ctx
        self._event = event
        self._observe = observe
        self._requests = requests
        self._thrust_is_climb_rate = thrust_is_climb_rate
        self._frames_for_tick = frames_for_tick
        self._spawn = spawn
        svc = ctx.svc
        self.safety = sm.SafetyConfig(
            heartbeat_timeout_s=svc.heartbeat_timeout_s,
            attitude_timeout_s=svc.attitude_timeout_s,
            targets_lost_timeout_s=svc.targets_lost_timeout_s,
            failsafe_hover_s=svc.failsafe_hover_s,
            failsafe_action=svc.failsafe_action,
            failsafe_retry_s=svc.failsafe_retry_s,
            engage_on_mode=svc.engage_on_mode,
            min_depth_m=ctx.cfg.limits.min_depth_m,
            max_depth_m=ctx.cfg.limits.max_depth_m,
            frame_timeout_s=svc.frame_timeout_s,
            max_height_above_engagement_m=svc.max_height_above_engagement_m,
            max_climb_rate_m_s=svc.max_climb_rate_m_s,
            max_descent_rate_m_s=svc.max_descent_rate_m_s,
            max_tilt_deg=svc.max_tilt_deg,
        )
        self.period_s = 1.0 / svc.setpoint_rate_hz
        self.watchdog = OverrunWatchdog(self.period_s)
        self.mode_requests: list[str] = []
        self.transitions: list[sm.Transition] = []
        self.transition_steps: list[int] = []  # the step number of each transition
        self.steps = 0
        self.last_step_t: float | None = None  # autopilot time of the last step
        self.tick_hooks: list[Callable[[float], Any]] = []  # scripted runs (sim time)
        self._last_step_s = 0.0
        self._last_telemetry_t = -math.inf
        self._hold_unavailable: str | None = None  # why the companion cannot hold, said once

    def forget_telemetry_time(self) -> None:
        """The autopilot's clock restarted: publish telemetry at the next step."""
        self._last_telemetry_t = -math.inf

    async def run(self, stop: asyncio.Event, wall: Callable[[], float]) -> None:
        ctx = self._ctx
        while not stop.is_set():
            t = await ctx.pacer.next_step(self.period_s)
            await self._frames_for_tick(t)
            if self.tick_hooks:
                await self._run_tick_hooks(t)
            start = wall()
            try:
                self.step(t)
            except Exception as exc:
                # Never crash the stream silently: log, and the next step tries again.
                log.exception("control step failed")
                self._event(f"control step failed: {exc}")
            self.watchdog_record(wall() - start, t)
            ctx.pacer.step_done(ctx.link)

    async def _run_tick_hooks(self, t: float) -> None:
        """Scripted scenarios: hooks run at each tick, before its setpoint/acknowledgement.

        A hook may start coroutines (link commands); one scheduling pass lets them put their
        messages on the wire before this tick is acknowledged, so in lockstep the stand-in
        applies them at this tick, every run alike.
        """
        for hook in list(self.tick_hooks):
            try:
                hook(t)
            except Exception as exc:
                self._event(f"tick hook failed: {exc}")
        await asyncio.sleep(0)

    def watchdog_record(self, duration_s: float, t: float) -> None:
        self._last_step_s = duration_s
        if self.watchdog.record(duration_s) and self.watchdog.overruns in (1, 10, 100, 1000):
            self._event(f"control step overran its period ({duration_s * 1000:.1f} ms > "
                        f"{self.period_s * 1000:.1f} ms), {self.watchdog.overruns} so far")

    def step(self, t: float) -> None:
        """One setpoint period at autopilot time t (seconds)."""
        ctx = self._ctx
        control = ctx.control
        self.steps += 1
        self.last_step_t = t
        obs = self._observe(t)
        pending = self._requests.take()
        ctx.machine, actions = sm.step(ctx.machine, obs, self.safety,
                                       pending.request if pending else None)
        for action in actions:
            self._apply(action, t, pending)
        if pending is not None and not pending.future.done():
            pending.future.set_result(sm.Reply(pending.request, False, "not handled"))
        kind = sm.setpoint_kind(ctx.machine, obs)
        cmd = control.tick(t, kind, obs.landed, obs.climb_rate_m_s, obs.local_position,
                           obs.in_control_mode)
        self._report_hold(sm.hold_unavailable(ctx.machine, obs))
        link = ctx.link
        assert link is not None
        ms = ctx.pacer.stamp_ms(t, link)
        # One datagram for the step's messages; the setpoint (the lockstep acknowledgement)
        # goes last.
        with link.batched():
            self._publish(t, obs)
            sent = False
            if cmd is not None and obs.link_open and link.identity is not None:
                try:
                    thrust = control.wire_thrust(cmd, obs.dialect)
                    if obs.dialect == Dialect.ARDUPILOT and self._thrust_is_climb_rate():
                        thrust = 0.5  # neutral as a climb rate: hold altitude (never engaged)
                    link.send_attitude_target(ms, cmd.q_wxyz, thrust)
                    ctx.setpoints_sent += 1
                    sent = True
                except ValueError as exc:
                    self._event(f"setpoint refused by the link: {exc}")
            if obs.link_open:
                ctx.pacer.acknowledge(link, t, sent)
        self._watch_gap(t, sent, kind)  # after the batch: its report never follows the setpoint
        if ctx.flight_log is not None:
            ctx.flight_log.write("step", {
                "t": t, "state": ctx.machine.state.value, "setpoint": kind.value,
                "q_cmd": cmd.q_wxyz if cmd is not None else None,
                "thrust": cmd.thrust if cmd is not None else None,
                "tilt_deg": math.degrees(cmd.tilt_rad) if cmd is not None else None,
                "saturated": cmd.saturated if cmd is not None else None,
                "rate_limited": cmd.rate_limited if cmd is not None else None,
                "dhat": control.adaptive.dhat, "rhohat": control.adaptive.rhohat,
                "hover": control.hover_thrust, "overruns": self.watchdog.overruns,
                "armed": obs.armed, "mode": obs.mode_name,
                "prev_step_ms": self._last_step_s * 1000.0,
                "setpoint_gap_ms": ctx.setpoint_gaps.last_gap_s * 1000.0,
            })

    def mode_report(self, report: sm.ModeReport) -> None:
        """A HEARTBEAT's mode change, at its receipt: the state machine's transition now, so
        the next step already sends what the new state sends (no control setpoint)."""
        ctx = self._ctx
        ctx.machine, actions = sm.on_mode_report(ctx.machine, report)
        for action in actions:
            self._apply(action, report.t_s, None)

    def _report_hold(self, why: str | None) -> None:
        """Say once, when it starts, that the companion cannot hold (docs/SAFETY.md 13)."""
        if why is not None and self._hold_unavailable is None:
            self._event(why, severity=sm.SEVERITY_WARNING)
        self._hold_unavailable = why

    def _watch_gap(self, t: float, sent: bool, kind: sm.SetpointKind) -> None:
        gaps = self._ctx.setpoint_gaps
        if sent:
            gap = gaps.sent(self._ctx.setpoint_clock_s(t))
            if gap is not None:
                self._event(gaps.describe(gap), severity=sm.SEVERITY_WARNING)
        elif kind == sm.SetpointKind.NONE:
            gaps.pause()

    def _apply(self, action: sm.Action, t: float, pending: PendingRequest | None) -> None:
        if isinstance(action, sm.Transition):
            self.transitions.append(action)
            self.transition_steps.append(self.steps)
            self._event(action.text(), severity=action.severity, transition=action)
        elif isinstance(action, sm.ResetEstimator):
            self._ctx.control.engage(t)
        elif isinstance(action, sm.Reply):
            if pending is not None and not pending.future.done():
                pending.future.set_result(action)
        elif isinstance(action, sm.RequestMode):
            self.mode_requests.append(action.mode)
            self._event(action.reason, severity=sm.SEVERITY_CRITICAL)
            self._spawn(self._failsafe_mode(action.mode))

    async def _failsafe_mode(self, mode: str) -> None:
        try:
            res = await self._ctx.link.set_mode(mode)
            self._event(f"failsafe mode request {mode}: {res.describe()}")
        except Exception as exc:
            self._event(f"failsafe mode request {mode} failed: {exc}")

    def _publish(self, t: float, obs: sm.Observation) -> None:
        """NAMED_VALUE_FLOAT for ground-station plots, at the telemetry rate."""
        ctx = self._ctx
        link = ctx.link
        if t - self._last_telemetry_t < 1.0 / ctx.svc.telemetry_rate_hz:
            return
        if not obs.link_open or link.identity is None:
            return
        self._last_telemetry_t = t
        control = ctx.control
        tel = control.telemetry
        ms = ctx.pacer.stamp_ms(t, link)
        values = {
            "dhat": control.adaptive.dhat,
            "rhohat": control.adaptive.rhohat,
            "delta": tel.delta_norm,
            "L_meas": tel.lyapunov_measurable,
            "hover_thr": control.hover_thrust,
        }
        for name, value in values.items():
            if value is not None and math.isfinite(value):
                with contextlib.suppress(Exception):
                    link.send_named_value_float(ms, name, value)
