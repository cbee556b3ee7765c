"""The autopilot's mode and arming as each HEARTBEAT reports them, handled at its receipt:
a change is written to the flight log (a "heartbeat" record stamped on the service clock when
it arrived) and handed to the setpoint loop at once, so a pilot's mode switch ends the servo
before the next setpoint leaves (`state_machine.on_mode_report`), not one period later."""

from __future__ import annotations

from collections.abc import Callable

from companion.link.port import AutopilotPort, HeartbeatState, Unsubscribe
from companion.service import state_machine as sm
from companion.service.context import ServiceContext
from companion.service.inputs import CRITICAL_STATUSES


class ModeReports:
    def __init__(self, ctx: ServiceContext, control_mode: Callable[[], str],
                 on_report: Callable[[sm.ModeReport], None]) -> None:
        """`control_mode()`: the mode the companion flies in for this autopilot;
        `on_report(report)`: called on the event loop with each changed report."""
        self._ctx = ctx
        self._control_mode = control_mode
        self._on_report = on_report
        self._last: tuple[str, bool, bool] | None = None

    def subscribe(self, link: AutopilotPort) -> list[Unsubscribe]:
        return [link.on_heartbeat(self._on_heartbeat)]

    def _on_heartbeat(self, hb: HeartbeatState) -> None:
        in_mode = hb.mode is not None and hb.mode.name == self._control_mode()
        critical = hb.system_status in CRITICAL_STATUSES
        key = (hb.mode_label, hb.armed, critical)
        if key == self._last:
            return  # the same report again: nothing to log or decide
        self._last = key
        ctx = self._ctx
        t = ctx.clock.now()
        if ctx.flight_log is not None:
            ctx.flight_log.write("heartbeat", {
                "t": t, "mode": hb.mode_label, "armed": hb.armed,
                "in_control_mode": in_mode, "system_status": hb.system_status})
        self._on_report(sm.ModeReport(t_s=t, armed=hb.armed, in_control_mode=in_mode,
                                      mode_name=hb.mode_label, system_critical=critical))
