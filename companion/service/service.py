"""The onboard companion service: link, camera, vision, control loop, safety, logs (asyncio).

One event loop, these tasks:
- the MAVLink link (`companion.link.mavlink_link.MavlinkLink`) feeds subscriptions:
  ATTITUDE_QUATERNION / ATTITUDE -> the control loop's attitude buffer, HIGHRES_IMU -> the
  hover-thrust estimate, HEARTBEAT / EXTENDED_SYS_STATE / LOCAL_POSITION_NED -> the
  observation the state machine reads, NAMED_VALUE_INT TICK -> the lockstep clock;
- `_setup_autopilot`: once the autopilot is heard, request its version, configure the
  streams, read the parameters the dialect needs (ArduPilot GUID_OPTIONS, ATC_ANGLE_BOOST;
  the hover parameter when configured), join the lockstep;
- `_frames`: camera frames -> blob tracker -> pixel centroids -> body rays -> control loop;
- `_setpoints`: the fixed-rate step (clock abstraction: wall time, or one step per lockstep
  tick): observation -> state machine -> actions (STATUSTEXT, mode requests, replies) ->
  control tick -> SET_ATTITUDE_TARGET (or the lockstep acknowledgement) -> telemetry, log,
  overrun watchdog;
- the control socket (`companion.link.control_socket.ControlServer`): engage, disengage,
  status, and mode/arm/disarm/takeoff forwarded to the autopilot.

The companion never arms, takes off or changes mode by itself; the only mode it asks for
on its own is the failsafe's hold/land.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from companion.core.camera_model import CameraModel
from companion.link import modes
from companion.link.port import (
    AttitudeSample,
    AutopilotPort,
    AutopilotVersion,
    HeartbeatState,
    ImuSample,
    NamedInt,
    PositionStamp,
    Statustext,
)
from companion.link.timeouts import wait_within
from companion.service import state_machine as sm
from companion.service.clock import LockstepClock, make_clock
from companion.service.config import CompanionConfig
from companion.service.control_loop import (
    ControlLoop,
    LoopSettings,
    OverrunWatchdog,
)
from companion.service.flight_log import FlightLog, TelemetryLog, run_stamp

log = logging.getLogger("companion.service")
# Event-loop passes given, at each lockstep tick, to what that tick's messages woke.
LOCKSTEP_SETTLE_PASSES = 3

MAV_SEVERITY_INFO = 6
LANDED_ON_GROUND = 1
POSITION_FRESH_S = 1.0
CRITICAL_STATUSES = (5, 6, 8)
EVENT_REPEAT_S = 5.0  # the same event text is sent at most this often
SHUTDOWN_STEP_S = 5.0  # each shutdown step (tasks, camera, link) gets this long at most


class FrameLike(Protocol):
    seq: int
    exposure_us: int
    image: np.ndarray


class FrameSource(Protocol):
    """What the service reads frames from (companion.io.camera_sources or a test fake)."""

    async def read(self) -> FrameLike | None: ...

    async def close(self) -> None: ...


def settle_heap() -> None:
    """Collect, then freeze what survives (modules, pymavlink's message classes, the config):
    the cyclic garbage collector's full passes then scan only what the run allocates, not
    the whole heap, which otherwise shows as millisecond spikes in the frame-to-setpoint
    latency's tail."""
    gc.collect()
    gc.freeze()


def autopilot_version_info(version: AutopilotVersion | None) -> dict[str, Any]:
    """What the flight log keeps of an AUTOPILOT_VERSION answer (None: it timed out).

    flight_sw_version packs major, minor, patch and the release type into its four bytes
    (PX4 and ArduPilot alike); flight_custom_version is the first 8 bytes of the git hash.
    """
    if version is None:
        return {"flight_sw_version": None, "version_status": "AUTOPILOT_VERSION not answered"}
    sw = version.flight_sw_version
    release = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}.get(
        sw & 0xFF, f"type {sw & 0xFF}")
    custom = version.flight_custom_version
    return {
        "flight_sw_version": sw,
        "flight_sw_version_text": f"{sw >> 24 & 0xFF}.{sw >> 16 & 0xFF}.{sw >> 8 & 0xFF} {release}",
        "flight_custom_version": custom.hex() or None,
        "board_version": version.board_version,
        "capabilities": version.capabilities,
        "version_status": "answered",
    }


class ServiceError(RuntimeError):
    """The service cannot start; the message says why in words."""


@dataclass
class _PendingRequest:
    request: sm.Request
    future: asyncio.Future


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
    ) -> None:
        self.cfg = cfg
        self.svc = cfg.service
        self.config_path = config_path
        self.clock = make_clock(self.svc.clock, pipelined=self.svc.lockstep_pipelined)
        self.settings = LoopSettings.from_config(cfg)
        self.control = ControlLoop(self.settings)
        self.safety = sm.SafetyConfig(
            heartbeat_timeout_s=self.svc.heartbeat_timeout_s,
            attitude_timeout_s=self.svc.attitude_timeout_s,
            targets_lost_timeout_s=self.svc.targets_lost_timeout_s,
            failsafe_hover_s=self.svc.failsafe_hover_s,
            failsafe_action=self.svc.failsafe_action,
            failsafe_retry_s=self.svc.failsafe_retry_s,
            engage_on_mode=self.svc.engage_on_mode,
            min_depth_m=cfg.limits.min_depth_m,
            max_depth_m=cfg.limits.max_depth_m,
        )
        self.machine = sm.Machine()
        self.camera = CameraModel.from_config(cfg.camera) if cfg.camera.model != "sphere" else None
        self._link = link
        self._frame_source = frame_source
        self._open_camera = open_camera and frame_source is None
        self._use_control_socket = control_socket
        self._control_server: Any = None
        self._wall = wall_clock
        self.period_s = 1.0 / self.svc.setpoint_rate_hz
        self.watchdog = OverrunWatchdog(self.period_s)
        self._requests: list[_PendingRequest] = []
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._unsubscribe: list[Callable[[], None]] = []
        # Observed state, on the service clock (autopilot time, s).
        self._hb_t: float | None = None
        self._attitude_t: float | None = None
        self._position_t: float | None = None
        self._engage_blocker: str | None = None
        # ArduPilot with GUID_OPTIONS bit 3 clear reads `thrust` as a climb rate (0.5 = hold).
        self._ap_thrust_is_climb_rate = False
        self._setup_done = False
        self._last_telemetry_t = -math.inf
        self._lockstep_joined = False
        self._autopilot_info: dict[str, Any] = {}
        self._header_has_autopilot = False
        self._last_stamp_s: float | None = None  # the newest autopilot time stamp seen
        self.mode_requests: list[str] = []
        self.transitions: list[sm.Transition] = []
        self.transition_steps: list[int] = []  # the step number of each transition
        self.setpoints_sent = 0
        self.frame_to_setpoint_ms: list[float] = []  # frame arrival -> its setpoint sent
        self.steps = 0
        self._last_step_t: float | None = None  # autopilot time of the last step
        self.tick_hooks: list[Callable[[float], Any]] = []  # scripted runs (sim time)
        self._last_step_s = 0.0
        self._event_last: dict[str, float] = {}
        self.events_suppressed = 0
        # Logs
        base = Path(log_dir if log_dir is not None else self.svc.log_dir)
        stamp = run_stamp()
        self.log_path = base / f"flight-{stamp}.jsonl"
        self.tlog_path = base / f"flight-{stamp}.tlog"
        self.flight_log: FlightLog | None = None
        self.tlog: TelemetryLog | None = None
        self._tracker: Any = None
        self.debug_view: Any = None  # the MJPEG live view of the detections (debug_view_port)

    # -------------------------------------------------------------------- lifecycle

    @property
    def link(self) -> AutopilotPort | None:
        return self._link

    def stop(self) -> None:
        self._stop.set()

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
        from companion.link.mavlink_link import LinkError, MavlinkLink

        self.flight_log = FlightLog(self.log_path, self.svc.log_flush_s)
        self.flight_log.header(
            config=self.cfg.model_dump(by_alias=True), seed=self.svc.seed,
            extra={"config_path": self.config_path, "goal_q_star_A": self.settings.goal.q_star_A,
                   "goal_Q0": self.settings.goal.Q0},
        )
        self._tracker = self._make_tracker()
        if self._link is None:
            try:
                self._link = MavlinkLink(self.svc.link_url, baud=self.svc.baud,
                                         source_system=self.svc.source_system,
                                         source_component=self.svc.source_component)
            except ValueError as exc:  # a malformed connection string
                self.flight_log.close()
                raise ServiceError(str(exc)) from None
        if self.clock.lockstep:
            # A lockstep simulation is restarted, not rebooted: it pauses in wall time at will
            # (its peers, a plan step), and a previous run's stand-in may still be heard
            # at its own time for a moment. Neither is an autopilot reboot, and re-requesting
            # streams mid-run could shift their phase and break the run's repeatability.
            self._link.ignore_restarts()
        try:
            await self._link.open()
        except LinkError as exc:
            self.flight_log.write("event", {"t": self.clock.now(), "text": f"link failed: {exc}"})
            self.flight_log.close()
            raise ServiceError(str(exc)) from None
        if self._open_camera:
            from companion.service.camera import CameraError, open_camera

            try:
                self._frame_source = await open_camera(
                    self.svc.camera_source, self.cfg,
                    to_autopilot_s=self._link.autopilot_clock.to_autopilot_s,
                    timeout_s=self.svc.camera_open_timeout_s)
            except CameraError as exc:
                self.flight_log.write("event", {"t": self.clock.now(),
                                                "text": f"camera failed: {exc}"})
                self.flight_log.close()
                await self._link.close()
                raise
        if self.svc.tlog:
            self._attach_tlog()
        self._subscribe()
        if self._use_control_socket:
            await self._start_control_socket()
        if self.svc.debug_view_port:
            self._start_debug_view()
        self._tasks = [
            asyncio.create_task(self._setpoints(), name="ibvs-setpoints"),
            asyncio.create_task(self._setup_autopilot(), name="ibvs-setup"),
        ]
        if self._frame_source is not None and not self._frames_by_tick():
            self._tasks.append(asyncio.create_task(self._frames(), name="ibvs-frames"))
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
        if self._lockstep_joined:
            with contextlib.suppress(Exception):
                self._send_named_int("LOCKSTEP", 0, 0)
        if self._control_server is not None:
            await self._bounded("the control socket's close", self._control_server.close())
        if self.debug_view is not None:
            with contextlib.suppress(Exception):
                self.debug_view.close()
        if self._frame_source is not None:
            await self._bounded("the camera's close", self._frame_source.close())
        if self._link is not None:
            await self._bounded("the link's close", self._link.close())
        if self.flight_log is not None:
            self.flight_log.write("event", {
                "t": self.clock.now(), "text": "stopped", "steps": self.watchdog.steps,
                "overruns": self.watchdog.overruns, "worst_step_s": self.watchdog.worst_s})
            self.flight_log.close()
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

    def _make_tracker(self) -> Any:
        try:
            from companion.vision.tracker import BlobTracker
        except ImportError:
            return None
        vision_cfg = getattr(self.cfg, "vision", None)
        kwargs = {} if vision_cfg is None else {"vision": vision_cfg}
        return BlobTracker(self.cfg.targets, width_px=self.cfg.camera.width_px,
                           height_px=self.cfg.camera.height_px, **kwargs)

    def _start_debug_view(self) -> None:
        try:
            from companion.io.mjpeg import MjpegServer, MjpegServerError
        except ImportError:
            self._event("debug view not available in this build")
            return
        try:
            self.debug_view = MjpegServer(port=self.svc.debug_view_port, title="companion").start()
            self._event(f"debug view on {self.debug_view.url}")
        except MjpegServerError as exc:
            self._event(f"debug view not started: {exc}")

    def _publish_debug_view(self, image: Any, detections: Any) -> None:
        """Draw the detections only while someone watches (the drawing costs time)."""
        if self.debug_view is None or detections is None or self.debug_view.viewers == 0:
            return
        from companion.vision.debug_view import draw_detections

        tel = self.control.telemetry
        status = (f"{self.machine.state.value} dhat {self.control.adaptive.dhat:.2f} "
                  f"rho {self.control.adaptive.rhohat:.2f} |delta| {tel.delta_norm:.3f}")
        self.debug_view.publish(draw_detections(image, detections, status=status))

    def _attach_tlog(self) -> None:
        self.tlog = TelemetryLog(self.tlog_path)
        # Raw frames both ways: the .tlog's content without making the link decode everything.
        self._unsubscribe.append(self._link.record_traffic(self.tlog.write_frame))

    def _subscribe(self) -> None:
        link = self._link
        self._unsubscribe += [
            link.on_heartbeat(self._guard(self._on_heartbeat)),
            link.on_attitude(self._guard(self._on_attitude)),
            link.on_imu(self._guard(self._on_imu)),
            link.on_local_position(self._guard(self._on_local_position)),
            link.on_named_int(self._guard(self._on_named_int)),
            link.on_statustext(self._guard(self._on_statustext)),
            # a reboot / reopen: the link re-requests the streams
            link.on_autopilot_restart(
                lambda reason: self._event(f"{reason}; re-requesting the streams",
                                           severity=4)),
        ]

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A sample the service cannot use is a logged rejection, never a crash."""

        def wrapped(sample: Any) -> None:
            try:
                fn(sample)
            except Exception as exc:
                log.warning("rejected %s: %s", type(sample).__name__, exc)
        return wrapped

    # ----------------------------------------------------------------- message handlers

    def _on_heartbeat(self, hb: HeartbeatState) -> None:
        self._hb_t = self.clock.now()

    def _stamp(self, t: float) -> float:
        last = self._last_stamp_s
        if last is not None and t < last - 1.0 and not self.clock.lockstep:
            self._autopilot_clock_restarted(last, t)
        self._last_stamp_s = t
        self.clock.observe(t)
        return t

    def _autopilot_clock_restarted(self, last_s: float, now_s: float) -> None:
        """The autopilot rebooted (its time went back): every time kept on its old clock is
        void. Forgetting them makes the heartbeat count as lost until the next one (ready or
        engaged -> waiting for the autopilot: it disengages and never re-engages by itself),
        and no timer is left waiting for a time the new clock only reaches much later."""
        self._hb_t = self._attitude_t = self._position_t = None
        self._last_telemetry_t = -math.inf
        self.machine = replace(self.machine, targets_lost_since_s=None, failsafe_request_s=None)
        self._event(f"the autopilot's clock went back from {last_s:.1f} s to {now_s:.1f} s: "
                    "it rebooted", severity=4)

    def _attitude_is_repeat(self, t: float) -> bool:
        """A sample the attitude buffer would refuse whatever its values: not newer than its
        newest, and not a reboot's jump back (> 1 s), which clears the buffer. ATTITUDE and
        ATTITUDE_QUATERNION carry the same instants, so every other sample is one; skipping
        it here saves its conversion and checks, with the same buffer afterwards."""
        latest = self.control.attitude.latest_time
        return latest is not None and latest - 1.0 <= t <= latest

    def _on_attitude(self, sample: AttitudeSample) -> None:
        t = self._stamp(sample.time_s)
        if self._attitude_is_repeat(t):
            return
        if self.control.on_attitude(t, sample.q_wxyz, sample.body_rates):
            self._attitude_t = t

    def _on_imu(self, sample: ImuSample) -> None:
        if not sample.accel_gyro_valid:
            return  # MAVLINK.md 4.5: ignore accel/gyro of an incomplete sample
        landed = self._landed()
        hb = self._link.heartbeat
        disarmed = hb is not None and not hb.armed
        fx, fy, fz = sample.specific_force
        self.control.on_imu(sample.time_s, fz, airborne=landed is False,
                            engaged=self.machine.state == sm.State.ENGAGED,
                            on_ground_idle=landed is True and disarmed,
                            specific_force_xy=(fx, fy),
                            flying_our_setpoints=self._flying_our_setpoints())

    def _flying_our_setpoints(self) -> bool:
        """The autopilot is in the companion's control mode (so it flies our setpoints): as
        the last HEARTBEAT shows, or as it accepted our DO_SET_MODE since that HEARTBEAT."""
        if self._heartbeat_in_control_mode():
            return True
        accepted = self._link.mode_accepted
        if accepted is None or accepted.mode != self._control_mode():
            return False
        hb = self._link.heartbeat
        return hb is None or hb.received_s < accepted.at_s

    def _control_mode(self) -> str:
        """The mode the companion flies in for this autopilot (OFFBOARD, GUIDED_NOGPS)."""
        return modes.ATTITUDE_CONTROL_MODE.get(self._dialect(), "offboard")

    def _heartbeat_in_control_mode(self) -> bool:
        hb = self._link.heartbeat
        return bool(hb is not None and hb.mode is not None
                    and hb.mode.name == self._control_mode())

    def _on_local_position(self, stamp: PositionStamp) -> None:
        self._position_t = self._stamp(stamp.time_s)

    def _on_named_int(self, value: NamedInt) -> None:
        if value.name == "TICK" and isinstance(self.clock, LockstepClock):
            self.clock.on_tick(value.time_boot_ms, value.value)
        elif value.name == "LOCKSTEP":
            self._lockstep_joined = value.value > 0
            if self._lockstep_joined and self.svc.lockstep_pipelined:
                # the stand-in flies our setpoints one tick (its answer: tick_ms) later
                self.control.actuation_delay_s = value.value / 1000.0

    def _on_statustext(self, text: Statustext) -> None:
        if self.flight_log is not None:
            self.flight_log.write("autopilot_text", {
                "t": self.clock.now(), "severity": text.severity, "text": text.text})

    # ------------------------------------------------------------------ observation

    def _landed(self) -> bool | None:
        state = self._link.landed_state() if self._link is not None else None
        if state is None or state == 0:
            return None
        return state == LANDED_ON_GROUND

    def _dialect(self) -> str:
        ident = self._link.identity if self._link is not None else None
        return ident.dialect if ident is not None else "px4"

    def observe(self, t: float) -> sm.Observation:
        link = self._link
        hb = link.heartbeat
        dialect = self._dialect()
        mode_name = hb.mode_label if hb is not None else "?"
        in_mode = self._heartbeat_in_control_mode()
        fault = self.control.take_fault()
        hb_age = None if self._hb_t is None else max(0.0, t - self._hb_t)
        att_age = None if self._attitude_t is None else max(0.0, t - self._attitude_t)
        blocker = self._engage_blocker
        if blocker is None and not self._setup_done and dialect == "ardupilot":
            blocker = "still reading the autopilot's parameters"
        return sm.Observation(
            t_s=t,
            link_open=bool(link is not None and link.is_open and not link.closed_reason),
            heartbeat_age_s=hb_age,
            armed=bool(hb is not None and hb.armed),
            in_control_mode=in_mode,
            mode_name=mode_name,
            dialect=dialect,
            landed=self._landed(),
            position_valid=self._position_t is not None and t - self._position_t <= POSITION_FRESH_S,
            system_critical=bool(hb is not None and hb.system_status in CRITICAL_STATUSES),
            attitude_age_s=att_age,
            targets_visible=self.control.targets_visible,
            fault=fault,
            depth_estimate_m=self.control.adaptive.dhat
            if self.machine.state == sm.State.ENGAGED else None,
            engage_blocker=blocker,
        )

    # --------------------------------------------------------------------- requests

    async def request(self, request: sm.Request, timeout_s: float = 5.0) -> sm.Reply:
        """Engage/disengage through the state machine; the reply says what happened."""
        if (request == sm.Request.ENGAGE and self._dialect() == "ardupilot"
                and self._setup_done and self._engage_blocker):
            # The pilot may have fixed GUID_OPTIONS / ATC_ANGLE_BOOST since start-up: re-read.
            self._engage_blocker = None
            await self._check_ardupilot()
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._requests.append(_PendingRequest(request, fut))
        try:
            return await wait_within(fut, timeout_s)
        except asyncio.TimeoutError:
            return sm.Reply(request, False, "the companion's control loop did not answer in time")

    def status(self) -> dict[str, Any]:
        m = self.machine
        tel = self.control.telemetry
        return {
            "state": m.state.value,
            "reason": m.reason,
            "since_s": m.since_s,
            "clock": self.svc.clock,
            "autopilot_time_s": self.clock.now(),
            "dialect": self._dialect(),
            "engage_blocker": self._engage_blocker,
            "dhat_m": self.control.adaptive.dhat,
            "rhohat": self.control.adaptive.rhohat,
            "delta_norm": tel.delta_norm,
            "hover_thrust": self.control.hover_thrust,
            "targets_visible": self.control.targets_visible,
            "frames": tel.frames,
            "setpoints_sent": self.setpoints_sent,
            "steps": self.watchdog.steps,
            "last_step_t": self._last_step_t,
            "control_requests": self._control_server.requests_dispatched
            if self._control_server is not None else 0,
            "overruns": self.watchdog.overruns,
            "worst_step_ms": round(self.watchdog.worst_s * 1000, 3),
            "frame_to_setpoint_ms_median": float(np.median(self.frame_to_setpoint_ms))
            if self.frame_to_setpoint_ms else None,
            "log": str(self.log_path),
        }

    async def _start_control_socket(self) -> None:
        try:
            from companion.link.control_socket import (
                ControlError,
                ControlRefused,
                ControlServer,
                register_link_commands,
            )
        except ImportError:
            log.warning("control socket not available in this build")
            return
        server = ControlServer(self.svc.control_socket or None)
        register_link_commands(server, self._link)

        def handler(req: sm.Request):
            async def handle(args: dict[str, Any]) -> dict[str, Any]:
                reply = await self.request(req)
                if not reply.accepted:
                    raise ControlRefused(reply.message)
                return {"state": self.machine.state.value, "detail": reply.message}
            return handle

        async def status(args: dict[str, Any]) -> dict[str, Any]:
            return {"companion": self.status(), "link": self._link.snapshot()}

        server.register("engage", handler(sm.Request.ENGAGE))
        server.register("disengage", handler(sm.Request.DISENGAGE))
        server.register("status", status)
        try:
            await server.start()
        except ControlError as exc:
            raise ServiceError(str(exc)) from None
        self._control_server = server

    # ---------------------------------------------------------------- autopilot setup

    async def _setup_autopilot(self) -> None:
        link = self._link
        from companion.link.mavlink_link import LinkError

        while link.identity is None:
            await asyncio.sleep(0.05)
        ident = link.identity
        info: dict[str, Any] = {"system_id": ident.system_id, "component_id": ident.component_id,
                                "dialect": ident.dialect, "mav_type": ident.mav_type}
        try:
            version = await link.request_autopilot_version(timeout_s=2.0)
            info.update(autopilot_version_info(version))
            if version is not None and not version.supports_set_attitude_target:
                self._engage_blocker = ("the autopilot does not report SET_ATTITUDE_TARGET "
                                        "support (AUTOPILOT_VERSION capabilities)")
            self._log_autopilot_in_header(info)
            streams = {
                "ATTITUDE_QUATERNION": self.svc.attitude_rate_hz,
                "HIGHRES_IMU": self.svc.imu_rate_hz,
                "EXTENDED_SYS_STATE": 5.0,
                "LOCAL_POSITION_NED": 5.0,
            }
            if self.clock.lockstep:
                # A lockstep stand-in waiting for its peers answers at frozen time 0: set
                # everything up there, then join, so the run is the same every time.
                for name, hz in streams.items():
                    res = await link.set_message_interval(name, hz, retries=2)
                    if not res.accepted:
                        self._event(f"stream {name} at {hz:g} Hz: {res.result_name}", severity=4)
            else:
                # Request each stream, then measure what arrives (MAVLINK.md 4.1 step 6).
                checks = await link.configure_streams(streams, measure_s=self.svc.stream_check_s)
                for check in checks:
                    info.setdefault("streams_hz", {})[check.name] = round(check.measured_hz, 1)
                    if not check.ok:
                        self._event(f"stream {check.name}: asked {check.requested_hz:g} Hz, "
                                    f"got {check.measured_hz:.1f} Hz (result {check.result})",
                                    severity=4)
            if ident.dialect == "ardupilot":
                await self._check_ardupilot()
            if self.svc.hover_thrust_source == "autopilot":
                await self._read_hover_param(ident.dialect)
        except LinkError as exc:
            self._event(f"autopilot setup incomplete: {exc}")
        self._log_autopilot_in_header(info)
        if self.clock.lockstep:
            await self._join_lockstep()
        self._autopilot_info = info
        self._setup_done = True
        if self.flight_log is not None:
            self.flight_log.write("autopilot", {"t": self.clock.now(), **info})

    def _log_autopilot_in_header(self, info: dict[str, Any]) -> None:
        """The flight log's header carries the first autopilot identified (issue 4 section 7)."""
        if self.flight_log is None or self._header_has_autopilot:
            return
        self._header_has_autopilot = self.flight_log.set_autopilot(dict(info))

    async def _join_lockstep(self) -> None:
        for _ in range(30):
            # the join's value: 1 a classic peer, 2 a pipelined one (docs/LOCKSTEP.md); a
            # pipelined peer steps each tick on exactly what came before its marker
            self._link.tick_gate = self.svc.lockstep_pipelined
            self._send_named_int("LOCKSTEP", 2 if self.svc.lockstep_pipelined else 1, 0)
            for _ in range(20):
                if self._lockstep_joined:
                    self._event("joined the stand-in's lockstep")
                    return
                await asyncio.sleep(0.05)
        self._event("the stand-in did not answer the lockstep join; pacing by its ticks anyway")

    async def _check_ardupilot(self) -> None:
        from companion.link.mavlink_link import LinkError

        blockers = []
        try:
            opts = int((await self._link.param_get("GUID_OPTIONS")).value)
            self._ap_thrust_is_climb_rate = not opts & 8
            if not opts & 8:
                blockers.append(f"GUID_OPTIONS bit 3 is not set (value {opts}): the thrust "
                                "field would be a climb rate; set GUID_OPTIONS to include 8")
        except LinkError as exc:
            blockers.append(f"could not read GUID_OPTIONS ({exc})")
        try:
            boost = float((await self._link.param_get("ATC_ANGLE_BOOST")).value)
            if boost != 0 and not self.svc.ardupilot_compensate_angle_boost:
                blockers.append("ATC_ANGLE_BOOST is on: set it to 0, or set "
                                "service.ardupilot_compensate_angle_boost = true")
        except LinkError as exc:
            blockers.append(f"could not read ATC_ANGLE_BOOST ({exc})")
        self._engage_blocker = "; ".join(blockers) if blockers else self._engage_blocker
        if blockers:
            self._event("engaging refused until fixed: " + self._engage_blocker)

    async def _read_hover_param(self, dialect: str) -> None:
        from companion.link.mavlink_link import LinkError

        name = "MPC_THR_HOVER" if dialect == "px4" else "MOT_THST_HOVER"
        try:
            value = float((await self._link.param_get(name)).value)
        except LinkError as exc:
            self._event(f"could not read {name} ({exc}); using the configured hover thrust")
            return
        if 0.05 < value < 0.95:
            self.control.set_hover_thrust(value)
            self._event(f"hover thrust {value:.3f} from {name}")
        else:
            self._event(f"{name} = {value} is implausible; using the configured hover thrust")

    # ---------------------------------------------------------------------- frames

    async def _frames(self) -> None:
        source = self._frame_source
        assert source is not None
        while not self._stop.is_set():
            try:
                frame = await source.read()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                self._event(f"camera read failed: {exc}")
                await asyncio.sleep(0.1)
                continue
            if frame is None:
                await asyncio.sleep(0.005)
                continue
            received = time.perf_counter()
            try:
                result = self._servo_frame(frame)
                if self.svc.setpoint_on_frame and self.machine.state == sm.State.ENGAGED:
                    self._send_control_now(received)
                # The log record and the debug view after the setpoint: they are not on the
                # frame-to-setpoint path (issue 4 section 3's latency budget).
                self._record_frame(frame, result)
            except Exception as exc:  # a bad frame is a logged rejection
                self._event(f"frame {getattr(frame, 'seq', '?')} rejected: {exc}")

    def _send_control_now(self, received: float) -> None:
        """Send the new frame's command at once instead of at the next tick (latency)."""
        link = self._link
        if link is None or link.identity is None or not link.is_open:
            return
        t = self.clock.now()
        cmd = self.control.tick(t, sm.SetpointKind.CONTROL, self._landed())
        if cmd is None:
            return
        link.send_attitude_target(link.time_boot_ms(), cmd.q_wxyz,
                                  self.control.wire_thrust(cmd, self._dialect()))
        self.setpoints_sent += 1
        # Frame handed to the service -> its setpoint on the wire (vision + control + send).
        self.frame_to_setpoint_ms.append((time.perf_counter() - received) * 1000.0)
        if len(self.frame_to_setpoint_ms) > 2000:
            del self.frame_to_setpoint_ms[:-1000]  # trimmed in batches, not per frame

    def process_frame(self, frame: FrameLike) -> None:
        """One frame: vision, rays, control (`_servo_frame`), then its log record."""
        self._record_frame(frame, self._servo_frame(frame))

    def _servo_frame(self, frame: FrameLike) -> tuple[float, Any, bool, bool, Any]:
        """Tracker -> pixel centroids -> body rays -> the control loop. Returns what the log
        record needs: (exposure time, detections, all found, engaged, frame record)."""
        t = int(frame.exposure_us) / 1e6  # exposure time, already on the autopilot clock
        detections = self._tracker.update(frame.image, t) if self._tracker is not None else None
        rays = None
        all_found = bool(detections is not None and detections.all_found)
        if all_found and self.camera is not None:
            rays = self.camera.pixels_to_rays_body(detections.centroids_px())
        engaged = self.machine.state == sm.State.ENGAGED
        rec = self.control.on_frame(t, rays, all_found, engaged)
        return t, detections, all_found, engaged, rec

    def _record_frame(self, frame: FrameLike, result: tuple[float, Any, bool, bool, Any]) -> None:
        t, detections, all_found, engaged, rec = result
        self._publish_debug_view(frame.image, detections)
        if self.flight_log is not None:
            tel = self.control.telemetry
            self.flight_log.write("frame", {
                "t": t, "seq": int(frame.seq), "all_found": all_found,
                "centroids_px": detections.centroids_px() if detections is not None else None,
                "q": rec.q if rec is not None else None,
                "delta": rec.delta if rec is not None else None,
                "W": rec.W_body if rec is not None else None,
                "q_eig_min": rec.q_eig_min if rec is not None else None,
                "dhat": self.control.adaptive.dhat, "rhohat": self.control.adaptive.rhohat,
                "L_meas": tel.lyapunov_measurable if rec is not None and rec.terms else None,
                "engaged": engaged,
                # how old the exposure was when processed (camera + transport latency)
                "age_ms": (self.clock.now() - t) * 1000.0,
            })

    def _frames_by_tick(self) -> bool:
        """Lockstep with a source that knows the stand-in's ticks: frames are taken per tick."""
        return self.clock.lockstep and bool(getattr(self._frame_source, "supports_lockstep", False))

    async def _frames_for_tick(self, t: float) -> None:
        """Lockstep: every frame the stand-in published up to this tick, before the step."""
        if self._frame_source is None or not self._frames_by_tick():
            return
        if getattr(self.clock, "stalled", False):
            return  # no tick: the stand-in is silent, there is no tick record to wait for
        try:
            frame = await self._frame_source.frame_at_tick(int(round(t * 1e6)), timeout_s=2.0)
        except Exception as exc:
            self._event(f"camera read failed: {exc}")
            return
        if frame is not None:
            try:
                self.process_frame(frame)
            except Exception as exc:
                self._event(f"frame {getattr(frame, 'seq', '?')} rejected: {exc}")

    # ------------------------------------------------------------------- setpoints

    async def _setpoints(self) -> None:
        while not self._stop.is_set():
            t = await self.clock.wait_period(self.period_s)
            if self.clock.lockstep:
                # Coroutines this tick's messages woke (a command's COMMAND_ACK, a parameter
                # read) act within this tick, before its acknowledgement, whatever the
                # scheduling: a fixed number of loop passes, so lockstep runs repeat.
                for _ in range(LOCKSTEP_SETTLE_PASSES):
                    await asyncio.sleep(0)
            await self._frames_for_tick(t)
            if self.tick_hooks:
                await self._run_tick_hooks(t)
            start = self._wall()
            try:
                self.step(t)
            except Exception as exc:
                # Never crash the stream silently: log, and the next step tries again.
                log.exception("control step failed")
                self._event(f"control step failed: {exc}")
            self.watchdog_record(self._wall() - start, t)
            link = self._link
            if link is not None and link.tick_gate:
                link.release_tick_gate()  # this tick is answered: on to the next one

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
        self.steps += 1
        self._last_step_t = t
        obs = self.observe(t)
        pending = self._requests.pop(0) if self._requests else None
        self.machine, actions = sm.step(self.machine, obs, self.safety,
                                        pending.request if pending else None)
        for action in actions:
            self._apply(action, t, pending)
        if pending is not None and not pending.future.done():
            pending.future.set_result(sm.Reply(pending.request, False, "not handled"))
        kind = sm.setpoint_kind(self.machine, obs)
        cmd = self.control.tick(t, kind, obs.landed)
        link = self._link
        ms = int(round(t * 1000)) if self.clock.lockstep else link.time_boot_ms()
        # One datagram for the step's messages; the setpoint (the lockstep acknowledgement)
        # goes last.
        with link.batched():
            self._publish(t, obs)
            sent = False
            if cmd is not None and obs.link_open and link.identity is not None:
                try:
                    thrust = self.control.wire_thrust(cmd, obs.dialect)
                    if obs.dialect == "ardupilot" and self._ap_thrust_is_climb_rate:
                        thrust = 0.5  # neutral as a climb rate: hold altitude (never engaged)
                    link.send_attitude_target(ms, cmd.q_wxyz, thrust)
                    self.setpoints_sent += 1
                    sent = True
                except ValueError as exc:
                    self._event(f"setpoint refused by the link: {exc}")
            if self.clock.lockstep and not sent and obs.link_open:
                with contextlib.suppress(Exception):
                    self._send_named_int("TICK", 0, int(round(t * 1000)))
        if self.flight_log is not None:
            self.flight_log.write("step", {
                "t": t, "state": self.machine.state.value, "setpoint": kind.value,
                "q_cmd": cmd.q_wxyz if cmd is not None else None,
                "thrust": cmd.thrust if cmd is not None else None,
                "tilt_deg": math.degrees(cmd.tilt_rad) if cmd is not None else None,
                "saturated": cmd.saturated if cmd is not None else None,
                "rate_limited": cmd.rate_limited if cmd is not None else None,
                "dhat": self.control.adaptive.dhat, "rhohat": self.control.adaptive.rhohat,
                "hover": self.control.hover_thrust, "overruns": self.watchdog.overruns,
                "armed": obs.armed, "mode": obs.mode_name,
                "prev_step_ms": self._last_step_s * 1000.0,
            })

    def _apply(self, action: sm.Action, t: float, pending: _PendingRequest | None) -> None:
        if isinstance(action, sm.Transition):
            self.transitions.append(action)
            self.transition_steps.append(self.steps)
            self._event(action.text(), severity=action.severity, transition=action)
        elif isinstance(action, sm.ResetEstimator):
            self.control.engage(t)
        elif isinstance(action, sm.Reply):
            if pending is not None and not pending.future.done():
                pending.future.set_result(action)
        elif isinstance(action, sm.RequestMode):
            self.mode_requests.append(action.mode)
            self._event(action.reason, severity=sm.SEVERITY_CRITICAL)
            self._tasks.append(asyncio.create_task(self._failsafe_mode(action.mode)))

    async def _failsafe_mode(self, mode: str) -> None:
        try:
            res = await self._link.set_mode(mode)
            self._event(f"failsafe mode request {mode}: {res.describe()}")
        except Exception as exc:
            self._event(f"failsafe mode request {mode} failed: {exc}")

    def _publish(self, t: float, obs: sm.Observation) -> None:
        """NAMED_VALUE_FLOAT for ground-station plots, at the telemetry rate."""
        if t - self._last_telemetry_t < 1.0 / self.svc.telemetry_rate_hz:
            return
        if not obs.link_open or self._link.identity is None:
            return
        self._last_telemetry_t = t
        tel = self.control.telemetry
        ms = int(round(t * 1000)) if self.clock.lockstep else self._link.time_boot_ms()
        values = {
            "dhat": self.control.adaptive.dhat,
            "rhohat": self.control.adaptive.rhohat,
            "delta": tel.delta_norm,
            "L_meas": tel.lyapunov_measurable,
            "hover_thr": self.control.hover_thrust,
        }
        for name, value in values.items():
            if value is not None and math.isfinite(value):
                with contextlib.suppress(Exception):
                    self._link.send_named_value_float(ms, name, value)

    # ---------------------------------------------------------------------- helpers

    def _send_named_int(self, name: str, value: int, time_boot_ms: int) -> None:
        self._link.send_named_value_int(time_boot_ms, name, value)

    def _event(self, text: str, severity: int = MAV_SEVERITY_INFO,
               transition: sm.Transition | None = None) -> None:
        if transition is None:
            # A repeating problem (a bad frame every frame) is reported once per few seconds.
            key = re.sub(r"[0-9.]+", "#", text)[:64]  # numbers (frame seq, times) aside
            now = time.monotonic()
            last = self._event_last.get(key)
            if last is not None and now - last < EVENT_REPEAT_S:
                self.events_suppressed += 1
                return
            self._event_last[key] = now
        level = logging.WARNING if severity <= 4 else logging.INFO
        log.log(level, "%s", text)
        if self.flight_log is not None:
            rec: dict[str, Any] = {"t": self.clock.now(), "text": text, "severity": severity}
            if transition is not None:
                rec.update({"from": transition.from_state.value, "to": transition.to_state.value})
            self.flight_log.write("event", rec)
        link = self._link
        if link is not None and link.is_open and link.identity is not None:
            with contextlib.suppress(Exception):
                link.send_statustext(severity, text[:200])
