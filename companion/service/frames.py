"""Camera frames to the control loop: blob tracker -> pixel centroids -> body rays -> control
loop, then the frame's log record and the debug view. Free-running (a task reading the
camera) or, when the pacer takes frames per step and the source knows the stand-in's ticks,
the frames due at each step.

Free-running, the vision (tracker, debug-view drawing) runs in a worker thread of its own
(OpenCV releases the GIL), so a frame that costs 100 ms delays no setpoint; paced by
lockstep ticks it runs in the step, before it, on exactly the frames the tick brought
(docs/SAFETY.md)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np

from companion.core.camera_model import CameraModel
from companion.service import state_machine as sm
from companion.service.camera import ServiceCamera
from companion.service.context import ServiceContext
from companion.service.events import EventReporter
from companion.vision.centroid_noise import perturbed_centroids


class FrameLike(Protocol):
    seq: int
    exposure_us: int
    image: np.ndarray


class FrameRejected(Exception):
    """The vision refused a frame; the message names it and says why."""


class VisionThread:
    """The free-running vision's own thread: `read()` (wait for a frame and track it) again
    and again, each result (or the exception it raised) handed to `deliver` on the event
    loop; nothing for a read that found no frame. At most `MAX_UNTAKEN` results wait for
    the loop (`taken`), so a slow loop is never flooded. One wake-up of the loop per frame,
    and none of the thread's: no executor round trip per frame."""

    MAX_UNTAKEN = 2
    CAMERA_RETRY_S = 0.1  # after a failed read, before the next

    def __init__(self, read: Callable[[], Any], loop: asyncio.AbstractEventLoop,
                 deliver: Callable[[Any], None]) -> None:
        self._read = read
        self._loop = loop
        self._deliver = deliver
        self._stopped = threading.Event()
        self._room = threading.Semaphore(self.MAX_UNTAKEN)
        self._thread = threading.Thread(target=self._run, name="ibvs-vision", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stopped.is_set():
            self._room.acquire()
            if self._stopped.is_set():
                return
            try:
                outcome = self._read()
            except Exception as exc:
                outcome = exc
            if outcome is None:
                self._room.release()  # no frame within the read's timeout: nothing to hand
                continue
            try:
                self._loop.call_soon_threadsafe(self._deliver, outcome)
            except RuntimeError:
                return  # the event loop is closed
            if isinstance(outcome, Exception) and not isinstance(outcome, FrameRejected):
                self._stopped.wait(self.CAMERA_RETRY_S)

    def taken(self) -> None:
        """The loop took a result: room for the next."""
        self._room.release()

    def stop(self) -> None:
        """End the thread after its current read (it never blocks the caller)."""
        self._stopped.set()
        self._room.release()


class FramePipeline:
    def __init__(self, ctx: ServiceContext, event: EventReporter,
                 landed: Callable[[], bool | None]) -> None:
        self._ctx = ctx
        self._event = event
        self._landed = landed
        cfg = ctx.cfg
        self.camera = CameraModel.from_config(cfg.camera) if cfg.camera.model != "sphere" else None
        self.source: ServiceCamera | None = None
        self.tracker: Any = None
        self.debug_view: Any = None  # the MJPEG live view of the detections (debug_view_port)
        self.frame_to_setpoint_ms: list[float] = []  # frame arrival -> its setpoint sent
        self._vision: ThreadPoolExecutor | None = None  # free-running: the debug view's thread

    # ---------------------------------------------------------------- wiring
    def make_tracker(self) -> Any:
        try:
            from companion.vision.tracker import BlobTracker
        except ImportError:
            return None
        cfg = self._ctx.cfg
        if cfg.vision.centroid_noise_px > 0:
            self._event(f"vision: {cfg.vision.centroid_noise_px:g} px of noise added to every "
                        "centroid (vision.centroid_noise_px, a controlled experiment)",
                        severity=sm.SEVERITY_WARNING)
        return BlobTracker(cfg.targets, width_px=cfg.camera.width_px,
                           height_px=cfg.camera.height_px, vision=cfg.vision)

    def start_debug_view(self) -> None:
        try:
            from companion.io.mjpeg import MjpegServer, MjpegServerError
        except ImportError:
            self._event("debug view not available in this build")
            return
        try:
            self.debug_view = MjpegServer(port=self._ctx.svc.debug_view_port,
                                          title="companion").start()
            self._event(f"debug view on {self.debug_view.url}")
        except MjpegServerError as exc:
            self._event(f"debug view not started: {exc}")

    def _publish_debug_view(self, image: Any, detections: Any) -> None:
        """Draw the detections only while someone watches (the drawing costs time: in the
        vision thread when there is one)."""
        view = self.debug_view
        if view is None or detections is None or view.viewers == 0:
            return
        from companion.vision.debug_view import draw_detections

        control = self._ctx.control
        tel = control.telemetry
        status = (f"{self._ctx.machine.state.value} dhat {control.adaptive.dhat:.2f} "
                  f"rho {control.adaptive.rhohat:.2f} |delta| {tel.delta_norm:.3f}")

        def draw() -> None:
            view.publish(draw_detections(image, detections, status=status))
        if self._vision is not None:
            self._vision.submit(draw)
        else:
            draw()

    def close(self) -> None:
        """Stop the debug view's thread (after the frame task ended)."""
        vision, self._vision = self._vision, None
        if vision is not None:
            vision.shutdown(wait=False, cancel_futures=True)

    # ---------------------------------------------------------------- free-running
    async def run(self, stop: asyncio.Event) -> None:
        source = self.source
        assert source is not None
        if self._vision is None:
            self._vision = ThreadPoolExecutor(1, thread_name_prefix="ibvs-debug-view")
        results: asyncio.Queue[tuple[Any, ...]] = asyncio.Queue()
        vision = VisionThread(lambda: self._read_and_detect(source),
                              asyncio.get_running_loop(), results.put_nowait)
        try:
            while not stop.is_set():
                # One hand-off per frame: the vision thread waits for the frame and tracks
                # it, then the event loop wakes once with both.
                outcome = await results.get()
                vision.taken()
                if isinstance(outcome, FrameRejected):  # a bad frame is a logged rejection
                    self._event(str(outcome))
                elif isinstance(outcome, Exception):  # the camera's (CameraError) or its own
                    self._event(f"camera read failed: {outcome}")
                else:
                    self._servo_received(*outcome)
        finally:
            vision.stop()

    def _servo_received(self, frame: Any, detections: Any, received: float) -> None:
        """A frame the vision thread tracked: to the control loop, its setpoint, its record."""
        link = self._ctx.link
        if link is not None:
            link.read_pending()  # the attitude up to now (a link read when asked)
        try:
            t = self.exposure_s(frame)
            result = self.servo_detections(t, detections)
            if self._ctx.svc.setpoint_on_frame and self._ctx.machine.state == sm.State.ENGAGED:
                self.send_control_now(received)
            # The log record and the debug view after the setpoint: they are not on the
            # frame-to-setpoint path (the latency budget).
            self.record_frame(frame, result)
        except Exception as exc:  # a bad frame is a logged rejection
            self._event(f"frame {frame.seq} rejected: {exc}")

    def _read_and_detect(self, source: ServiceCamera) -> tuple[Any, Any, float] | None:
        """In the vision thread: the next frame (None after the read's timeout), its
        detections and when it was received (perf_counter)."""
        frame = source.read_blocking()
        if frame is None:
            return None
        received = time.perf_counter()
        try:
            return frame, self.detect(frame, self.exposure_s(frame)), received
        except Exception as exc:
            raise FrameRejected(f"frame {frame.seq} rejected: {exc}") from exc

    def send_control_now(self, received: float) -> None:
        """Send the new frame's command at once instead of at the next tick (latency)."""
        ctx = self._ctx
        link = ctx.link
        if link is None or link.identity is None or not link.is_open:
            return
        t = ctx.clock.now()
        cmd = ctx.control.tick(t, sm.SetpointKind.CONTROL, self._landed())
        if cmd is None:
            return
        link.send_attitude_target(link.time_boot_ms(), cmd.q_wxyz,
                                  ctx.control.wire_thrust(cmd, ctx.dialect()))
        ctx.setpoints_sent += 1
        gap = ctx.setpoint_gaps.sent(ctx.setpoint_clock_s(t))
        if gap is not None:
            self._event(ctx.setpoint_gaps.describe(gap), severity=sm.SEVERITY_WARNING)
        # Frame handed to the service -> its setpoint on the wire (vision + control + send).
        self.frame_to_setpoint_ms.append((time.perf_counter() - received) * 1000.0)
        if len(self.frame_to_setpoint_ms) > 2000:
            del self.frame_to_setpoint_ms[:-1000]  # trimmed in batches, not per frame

    # ---------------------------------------------------------------- one frame
    def process_frame(self, frame: FrameLike) -> None:
        """One frame: vision, rays, control (`servo_frame`), then its log record."""
        self.record_frame(frame, self.servo_frame(frame))

    def servo_frame(self, frame: FrameLike) -> tuple[float, Any, bool, bool, Any]:
        """Tracker -> pixel centroids -> body rays -> the control loop. Returns what the log
        record needs: (exposure time, detections, all found, engaged, frame record)."""
        t = self.exposure_s(frame)
        return self.servo_detections(t, self.detect(frame, t))

    @staticmethod
    def exposure_s(frame: FrameLike) -> float:
        return int(frame.exposure_us) / 1e6  # exposure time, already on the autopilot clock

    def detect(self, frame: FrameLike, t: float) -> Any:
        """The vision alone (the tracker's state only): safe in the vision thread."""
        return self.tracker.update(frame.image, t) if self.tracker is not None else None

    def servo_detections(self, t: float, detections: Any) -> tuple[float, Any, bool, bool, Any]:
        """Detections -> body rays -> the control loop (on the event loop)."""
        ctx = self._ctx
        rays = None
        all_found = bool(detections is not None and detections.all_found)
        if all_found and self.camera is not None:
            rays = self.camera.pixels_to_rays_body(self._centroids(t, detections))
        engaged = ctx.machine.state == sm.State.ENGAGED
        rec = ctx.control.on_frame(t, rays, all_found, engaged)
        ctx.last_frame_t = t  # a frame the servo used: the camera input's age restarts
        return t, detections, all_found, engaged, rec

    def _centroids(self, t: float, detections: Any) -> np.ndarray:
        """The detected centroids, with `[vision] centroid_noise_px` noise when configured."""
        centroids = detections.centroids_px()
        std = self._ctx.cfg.vision.centroid_noise_px
        if std == 0.0:
            return centroids
        return perturbed_centroids(centroids, std, self._ctx.svc.seed, round(t * 1e6))

    def record_frame(self, frame: FrameLike, result: tuple[float, Any, bool, bool, Any]) -> None:
        t, detections, all_found, engaged, rec = result
        self._publish_debug_view(frame.image, detections)
        ctx = self._ctx
        if ctx.flight_log is not None:
            control = ctx.control
            tel = control.telemetry
            ctx.flight_log.write("frame", {
                "t": t, "seq": int(frame.seq), "all_found": all_found,
                "centroids_px": detections.centroids_px() if detections is not None else None,
                "q": rec.q if rec is not None else None,
                "delta": rec.delta if rec is not None else None,
                "W": rec.W_body if rec is not None else None,
                "q_eig_min": rec.q_eig_min if rec is not None else None,
                "dhat": control.adaptive.dhat, "rhohat": control.adaptive.rhohat,
                "L_meas": tel.lyapunov_measurable if rec is not None and rec.terms else None,
                "engaged": engaged,
                # how old the exposure was when processed (camera + transport latency)
                "age_ms": (ctx.clock.now() - t) * 1000.0,
            })

    # ---------------------------------------------------------------- per step
    def by_tick(self) -> bool:
        """The pacer takes frames per step and the source knows the stand-in's ticks."""
        return (self._ctx.pacer.frames_per_step and self.source is not None
                and self.source.tick_paced)

    async def frames_for_tick(self, t: float) -> None:
        """Lockstep: every frame the stand-in published up to this tick, before the step."""
        if self.source is None or not self.by_tick():
            return
        time_us = self._ctx.pacer.frame_time_us(t)
        if time_us is None:
            return  # nothing due (the stand-in is silent: no tick record to wait for)
        try:
            frame = await self.source.frame_at_tick(time_us, timeout_s=2.0)
        except Exception as exc:
            self._event(f"camera read failed: {exc}")
            return
        if frame is not None:
            try:
                self.process_frame(frame)
            except Exception as exc:
                self._event(f"frame {frame.seq} rejected: {exc}")
