"""The onboard companion service: link, camera, vision, control loop, safety, logs (asyncio).

`CompanionService` composes one part per job, sharing a `ServiceContext`:
- `inputs` (`companion.service.inputs`): the autopilot's typed samples (through the port,
  `companion.link.port.AutopilotPort`) -> the control loop and the observation;
- `pacer` (`pacing`): what paces the steps, wall time or a lockstep stand-in's ticks
  (the join, the acknowledgements, the frames each step may use);
- `setup` (`autopilot_setup`): once the autopilot is heard, its version, the streams, the
  dialect's parameters, then the pacer's join;
- `frames` (`frames`): camera frames -> blob tracker -> body rays -> control loop;
- `setpoints` (`setpoints`): the fixed-rate step, state machine -> SET_ATTITUDE_TARGET;
- `mode_reports` (`mode_reports`): each HEARTBEAT's mode change to the flight log and to the
  state machine at its receipt (a pilot's switch ends the servo before the next setpoint);
- `requests` (`requests`): engage/disengage, and the control socket;
- `event` (`events`): events to the log, the flight log and the pilot (STATUSTEXT);
- `supervisor` (`supervisor`): runs the tasks, restarts a crashed one and reports it.

The companion never arms, takes off or changes mode by itself; the only mode it asks for
on its own is the failsafe's hold/land.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.faults import FaultKind, ServoFault
from companion.io.frame_source import FrameSource
from companion.link.port import AutopilotPort
from companion.link.timeouts import wait_within
from companion.service import state_machine as sm
from companion.service.autopilot_setup import AutopilotSetup, autopilot_version_info
from companion.service.camera import ServiceCamera
from companion.service.config import CompanionConfig
from companion.service.context import ServiceContext
from companion.service.control_loop import ControlLoop, LoopSettings
from companion.service.events import EventReporter
from companion.service.flight_log import FlightLog, TelemetryLog, run_stamp
from companion.service.frames import FrameLike, FramePipeline
from companion.service.inputs import AutopilotInputs
from companion.service.log_files import LogFile, Opener
from companion.service.mode_reports import ModeReports
from companion.service.pacing import make_pacer
from companion.service.requests import RequestQueue, ServiceError, start_control_socket
from companion.service.setpoints import SetpointLoop
from companion.service.supervisor import TaskSupervisor

log = logging.getLogger("companion.service")
SHUTDOWN_STEP_S = 5.0  # each shutdown step (tasks, camera, link) gets this long at most

__all__ = ["CompanionService", "FrameLike", "FrameSource", "ServiceError",
           "autopilot_version_info", "settle_heap"]


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else round(seconds * 1000.0, 3)


def settle_heap() -> None:
    """Collect, then freeze what survives (modules, pymavlink's message classes, the config):
    the cyclic garbage collector's full passes then scan only what the run allocates, not
    the whole heap, which otherwise shows as millisecond spikes in the frame-to-setpoint
    latency's tail."""
    gc.collect()
    gc.freeze()


class CompanionService:
    """The running companion. `await service.run()` until `service.stop()` or a duration."""

    def __init__(
        self,
        cfg: CompanionConfig,
        *,
        link: AutopilotPort | None = None,
        frame_source: FrameSource | None = None,
        open_camera: bool = True,
        config_path: str | None = None,
        control_socket: bool = True,
        log_dir: str | Path | None = None,
        wall_clock: Callable[[], float] = time.perf_counter,
        open_log_file: Opener | None = None,
    ) -> None:
        """`open_log_file(path, mode)`: how the log files are opened (a test's failing disk)."""
        self.cfg = cfg
        self.svc = cfg.service
        self.config_path = config_path
        self.settings = LoopSettings.from_config(cfg)
        self.control = ControlLoop(self.settings)
        self.pacer = make_pacer(self.svc, on_actuation_delay=self._actuation_delay)
        self.clock = self.pacer.clock
        self.ctx = ServiceContext(cfg, self.pacer, self.control, link=link)
        self.event = EventReporter(self.ctx)
        self.inputs = AutopilotInputs(self.ctx, self.event,
                                      on_clock_restart=self._autopilot_clock_restarted)
        self.setup = AutopilotSetup(self.ctx, self.event)
        self.requests = RequestQueue(self.setup.recheck_before_engage)
        self.frames = FramePipeline(self.ctx, self.event, self.inputs.landed)
        self.frames.source = ServiceCamera(frame_source) if frame_source is not None else None
        self.setpoints = SetpointLoop(
            self.ctx, self.event, observe=self.observe, requests=self.requests,
            thrust_is_climb_rate=lambda: self.setup.thrust_is_climb_rate,
            frames_for_tick=self.frames.frames_for_tick, spawn=self._spawn)
        self.mode_reports = ModeReports(self.ctx, self.inputs.control_mode,
                                        self.setpoints.mode_report)
        self.supervisor = TaskSupervisor(self._report_crash, self._essential_task_crashed)
        self._open_log_file = open_log_file
        self._loop: asyncio.AbstractEventLoop | None = None
        self._open_camera = open_camera and frame_source is None
        self._use_control_socket = control_socket
        self._control_server: Any = None
        self._wall = wall_clock
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._unsubscribe: list[Callable[[], None]] = []
        # Logs
        base = Path(log_dir if log_dir is not None else self.svc.log_dir)
        stamp = run_stamp()
        self.log_path = base / f"flight-{stamp}.jsonl"
        self.tlog_path = base / f"flight-{stamp}.tlog"
        self.tlog: TelemetryLog | None = None

    # ------------------------------------------------------------ what the parts share
    @property
    def link(self) -> AutopilotPort | None:
        return self.ctx.link

    @property
    def machine(self) -> sm.Machine:
        return self.ctx.machine

    @machine.setter
    def machine(self, machine: sm.Machine) -> None:
        self.ctx.machine = machine

    @property
    def flight_log(self) -> FlightLog | None:
        return self.ctx.flight_log

    @flight_log.setter
    def flight_log(self, flight_log: FlightLog | None) -> None:
        self.ctx.flight_log = flight_log

    @property
    def setpoints_sent(self) -> int:
        return self.ctx.setpoints_sent

    # the setpoint loop's record, as the tests and the demo read it
    steps = property(lambda self: self.setpoints.steps)
    transitions = property(lambda self: self.setpoints.transitions)
    transition_steps = property(lambda self: self.setpoints.transition_steps)
    mode_requests = property(lambda self: self.setpoints.mode_requests)
    tick_hooks = property(lambda self: self.setpoints.tick_hooks)
    watchdog = property(lambda self: self.setpoints.watchdog)
    frame_to_setpoint_ms = property(lambda self: self.frames.frame_to_setpoint_ms)
    debug_view = property(lambda self: self.frames.debug_view)
    events_suppressed = property(lambda self: self.event.suppressed)

    # -------------------------------------------------------------------- lifecycle
    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """stop() was called or shutdown began: the service's loops end at their next check."""
        return self._stop.is_set()

    def adopt_task(self, task: asyncio.Task) -> None:
        """A task the service owns from now on: shutdown cancels it with its own."""
        self._tasks.append(task)

    async def run(self, duration_s: float | None = None) -> int:
        """Run until stopped (or for `duration_s` of wall time). Returns an exit code."""
        await self.start()
        try:
            if duration_s is None:
                await self._stop.wait()
            else:
                with contextlib.suppress(asyncio.TimeoutError):
                    await wait_within(self._stop.wait(), duration_s)
        finally:
            await self.shutdown()
        return 0

    async def start(self) -> None:
        from companion.link.mavlink_link import LinkError
        from companion.service.link_factory import link_for

        self._loop = asyncio.get_running_loop()
        flight_log = self.ctx.flight_log = FlightLog(
            self.log_path, self.svc.log_flush_s, file=self._log_file(self.log_path, binary=False))
        flight_log.header(
            config=self.cfg.model_dump(by_alias=True), seed=self.svc.seed,
            extra={"config_path": self.config_path, "goal_q_star_A": self.settings.goal.q_star_A,
                   "goal_Q0": self.settings.goal.Q0},
        )
        self.frames.tracker = self.frames.make_tracker()
        if self.ctx.link is None:
            try:
                self.ctx.link = link_for(self.svc)
            except ValueError as exc:  # a malformed connection string, an unusable key
                flight_log.close()
                raise ServiceError(str(exc)) from None
        link = self.ctx.link
        if self.pacer.lockstep:
            # A lockstep simulation is restarted, not rebooted: it pauses in wall time at will
            # (its peers, a plan step), and a previous run's stand-in may still be heard
            # at its own time for a moment. Neither is an autopilot reboot, and re-requesting
            # streams mid-run could shift their phase and break the run's repeatability.
            link.ignore_restarts()
        try:
            await link.open()
        except LinkError as exc:
            flight_log.write("event", {"t": self.clock.now(), "text": f"link failed: {exc}"})
            flight_log.close()
            raise ServiceError(str(exc)) from None
        self.pacer.use_link(link)
        if self._open_camera:
            from companion.service.camera import CameraError, open_camera

            try:
                self.frames.source = await open_camera(
                    self.svc.camera_source, self.cfg,
                    to_autopilot_s=link.autopilot_clock.to_autopilot_s,
                    timeout_s=self.svc.camera_open_timeout_s)
            except CameraError as exc:
                flight_log.write("event", {"t": self.clock.now(),
                                           "text": f"camera failed: {exc}"})
                flight_log.close()
                await link.close()
                raise
        if self.svc.tlog:
            self.tlog = TelemetryLog(self.tlog_path,
                                     file=self._log_file(self.tlog_path, binary=True))
            # Raw frames both ways: the .tlog without making the link decode everything.
            self._unsubscribe.append(link.record_traffic(self.tlog.write_frame))
        self._unsubscribe += self.inputs.subscribe(link)
        self._unsubscribe += self.mode_reports.subscribe(link)
        if self._use_control_socket:
            self._control_server = await start_control_socket(self.ctx, self.requests,
                                                              self.status)
        if self.svc.debug_view_port:
            self.frames.start_debug_view()
        supervise = self.supervisor.start
        self._tasks = [
            supervise("ibvs-setpoints", lambda: self.setpoints.run(self._stop, self._wall),
                      essential=True, restart_delay_s=0.0),
            supervise("ibvs-setup", self.setup.run),
        ]
        if self.frames.source is not None and not self.frames.by_tick():
            self._tasks.append(supervise("ibvs-frames", lambda: self.frames.run(self._stop)))
        settle_heap()
        log.info("companion running: link %s, camera %s, clock %s, log %s", self.svc.link_url,
                 self.svc.camera_source, self.svc.clock, self.log_path)

    async def shutdown(self) -> None:
        """Stop every task and close link, camera, sockets and logs. Every await is bounded
        (SHUTDOWN_STEP_S each), so a part that does not stop is logged, never a hang."""
        self._stop.set()  # the loops end at their next check even if a cancel were lost
        tasks = [task for task in self._tasks if not task.done()]
        for task in tasks:
            task.cancel()
        if tasks:
            _, still_running = await asyncio.wait(tasks, timeout=SHUTDOWN_STEP_S)
            for task in still_running:
                log.error("task %s did not stop within %g s of its cancel", task.get_name(),
                          SHUTDOWN_STEP_S)
        for task in self._tasks:
            if task.done() and not task.cancelled():
                task.exception()  # retrieved: a failed task is not reported again at exit
        self._tasks.clear()
        for unsub in self._unsubscribe:
            unsub()
        self._unsubscribe.clear()
        self.pacer.leave(self.ctx.link)
        if self._control_server is not None:
            await self._bounded("the control socket's close", self._control_server.close())
        self.frames.close()
        if self.frames.debug_view is not None:
            with contextlib.suppress(Exception):
                self.frames.debug_view.close()
        if self.frames.source is not None:
            await self._bounded("the camera's close", self.frames.source.close())
        if self.ctx.link is not None:
            await self._bounded("the link's close", self.ctx.link.close())
        flight_log = self.ctx.flight_log
        if flight_log is not None:
            watchdog = self.setpoints.watchdog
            flight_log.write("event", {
                "t": self.clock.now(), "text": "stopped", "steps": watchdog.steps,
                "overruns": watchdog.overruns, "worst_step_s": watchdog.worst_s})
            flight_log.close()
        if self.tlog is not None:
            self.tlog.close()

    async def _bounded(self, what: str, awaitable: Any) -> None:
        """One shutdown step: its errors are logged, and it may take SHUTDOWN_STEP_S at most."""
        try:
            await wait_within(awaitable, SHUTDOWN_STEP_S)
        except asyncio.TimeoutError:
            log.error("%s did not finish within %g s; going on", what, SHUTDOWN_STEP_S)
        except Exception as exc:
            log.warning("%s failed: %s", what, exc)

    # --------------------------------------------------------------------- wiring
    def _log_file(self, path: Path, binary: bool) -> LogFile:
        opener = {"opener": self._open_log_file} if self._open_log_file is not None else {}
        return LogFile(path, binary=binary, max_bytes=int(self.svc.log_max_mb * 1e6),
                       backups=self.svc.log_backups, on_failure=self._logging_failed, **opener)

    def _logging_failed(self, text: str) -> None:
        """A log file stopped (once per file): said on the event loop, after the write that
        failed (it may be inside a link send recording its own traffic)."""
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self.event, f"logging degraded: {text}",
                                            sm.SEVERITY_WARNING)

    def _report_crash(self, text: str, severity: int) -> None:
        self.event(text, severity=severity)

    def _essential_task_crashed(self, text: str) -> None:
        # the next step's failsafe cause while engaged
        self.control.fault = ServoFault(FaultKind.TASK_CRASHED, text)

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        self._tasks.append(asyncio.create_task(coro))

    def _actuation_delay(self, delay_s: float) -> None:
        """A pipelined lockstep stand-in flies our setpoints this much later."""
        self.control.actuation_delay_s = delay_s

    def _autopilot_clock_restarted(self) -> None:
        self.setpoints.forget_telemetry_time()

    # ------------------------------------------------------------------ the public face
    def observe(self, t: float) -> sm.Observation:
        return self.inputs.observe(t, self.setup.blocker())

    def step(self, t: float) -> None:
        """One setpoint period at autopilot time t (seconds)."""
        self.setpoints.step(t)

    def process_frame(self, frame: FrameLike) -> None:
        self.frames.process_frame(frame)

    async def request(self, request: sm.Request, timeout_s: float = 5.0) -> sm.Reply:
        """Engage/disengage through the state machine; the reply says what happened."""
        return await self.requests.request(request, timeout_s)

    def status(self) -> dict[str, Any]:
        m = self.ctx.machine
        control = self.control
        tel = control.telemetry
        watchdog = self.setpoints.watchdog
        gaps = self.ctx.setpoint_gaps
        latencies = self.frames.frame_to_setpoint_ms
        return {
            "state": m.state.value,
            "reason": m.reason,
            "since_s": m.since_s,
            "clock": self.svc.clock,
            "autopilot_time_s": self.clock.now(),
            "dialect": self.ctx.dialect(),
            "engage_blocker": self.setup.engage_blocker,
            "dhat_m": control.adaptive.dhat,
            "rhohat": control.adaptive.rhohat,
            "delta_norm": tel.delta_norm,
            "hover_thrust": control.hover_thrust,
            "targets_visible": control.targets_visible,
            "frames": tel.frames,
            "setpoints_sent": self.ctx.setpoints_sent,
            "steps": watchdog.steps,
            "last_step_t": self.setpoints.last_step_t,
            "control_requests": self._control_server.requests_dispatched
            if self._control_server is not None else 0,
            "overruns": watchdog.overruns,
            "worst_step_ms": round(watchdog.worst_s * 1000, 3),
            "frame_to_setpoint_ms_median": float(np.median(latencies)) if latencies else None,
            "log": str(self.log_path),
            "logging": self._logging_status(),
            "setpoint_age_ms": _ms(gaps.age_s(self.ctx.setpoint_clock_s(self.clock.now()))),
            "worst_setpoint_gap_ms": _ms(gaps.worst_gap_s),
            "setpoint_gaps_over": gaps.gaps_over,
            "frame_age_ms": _ms(None if self.ctx.last_frame_t is None
                                else self.clock.now() - self.ctx.last_frame_t),
            "tasks": self.supervisor.snapshot(),
        }

    def _logging_status(self) -> dict[str, Any]:
        """Each log: "ok", "off" or why it stopped; `degraded` when any stopped."""
        flight_log, tlog = self.ctx.flight_log, self.tlog
        logs = {
            "flight_log": "off" if flight_log is None else flight_log.failure or "ok",
            "tlog": "off" if tlog is None else tlog.failure or "ok",
        }
        return {**logs, "degraded": any(v not in ("ok", "off") for v in logs.values())}
