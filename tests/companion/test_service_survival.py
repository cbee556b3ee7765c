"""The setpoint stream outlives every other part of the companion (docs/SAFETY.md): a camera
that stops, a full log disk, a slow tracker, a crashing task. Against the fake autopilot and
camera of test_service.py, in real time."""

from __future__ import annotations

import asyncio
import errno
import io
import time

import pytest

from companion.service import state_machine as sm
from companion.service.service import CompanionService
from companion.service.setpoint_watchdog import SetpointGapWatchdog
from companion.service.supervisor import TaskSupervisor

try:
    from tests.companion.test_service import Harness, wait_for
except ImportError:  # pragma: no cover - depends on pytest's import mode
    from test_service import Harness, wait_for

pytestmark = pytest.mark.timeout(60)


# ------------------------------------------------------------------ a camera that stops


async def test_a_camera_that_stops_delivering_frames_trips_the_failsafe(tmp_path):
    async with Harness(tmp_path, frame_timeout_s=0.3) as h:
        assert (await h.engage()).accepted

        async def dead_read():  # the process behind the stream died: nothing ever comes
            await asyncio.sleep(0.05)
            return None
        h.camera.read = dead_read
        t_stop = time.monotonic()
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 3.0, "failsafe")
        assert "camera stream stale" in h.service.machine.reason
        assert time.monotonic() - t_stop < 0.3 + 0.5  # its timeout, and no more than a beat
        await wait_for(lambda: any("camera stream stale" in t for t in h.ap.statustexts), 2.0,
                       "the failsafe's STATUSTEXT")
        assert h.service.status()["frame_age_ms"] > 300
        await wait_for(lambda: h.ap.mode == "hold", 3.0, "hold requested")  # the configured action


async def test_engaging_with_a_dead_camera_is_refused(tmp_path):
    async with Harness(tmp_path, frame_timeout_s=0.3) as h:
        async def dead_read():
            await asyncio.sleep(0.05)
            return None
        h.camera.read = dead_read
        await asyncio.sleep(0.5)
        reply = await h.engage()
        assert not reply.accepted and "camera frames are stale" in reply.message


# ------------------------------------------------------------------ a full log disk


class FullDisk:
    """Opens files whose writes fail with ENOSPC after `room` bytes (text or binary)."""

    def __init__(self, room: int) -> None:
        self.room = room

    def __call__(self, path, mode):
        room = self.room

        class File(io.BytesIO if "b" in mode else io.StringIO):
            def write(self, data):
                if self.tell() + len(data) > room:
                    raise OSError(errno.ENOSPC, "No space left on device")
                return super().write(data)
        return File()


async def test_a_full_log_disk_is_reported_once_and_flying_goes_on(tmp_path):
    h = Harness(tmp_path)
    h.service = CompanionService(h.cfg, frame_source=h.camera, control_socket=False,
                                 open_log_file=FullDisk(room=40_000))
    async with h:
        assert (await h.engage()).accepted
        await wait_for(lambda: h.service.status()["logging"]["flight_log"] != "ok", 10.0,
                       "the flight log to fill the disk")
        await wait_for(lambda: h.service.status()["logging"]["tlog"] != "ok", 10.0,
                       "the tlog to fill the disk")
        status = h.service.status()["logging"]
        assert status["degraded"] and "No space left on device" in status["flight_log"]
        await wait_for(lambda: sum("logging degraded" in t for t in h.ap.statustexts) == 2,
                       2.0, "one STATUSTEXT per log")
        sent = len(h.ap.setpoints)
        await asyncio.sleep(0.5)
        assert len(h.ap.setpoints) > sent + 15  # the stream goes on at 50 Hz
        assert h.service.machine.state == sm.State.ENGAGED  # and so does the servo
        assert sum("logging degraded" in t for t in h.ap.statustexts) == 2  # reported once


# ------------------------------------------------------------------ a slow tracker


class SlowTracker:
    """The real tracker, 100 ms slower per frame (sleep releases the GIL, as OpenCV does)."""

    def __init__(self, tracker) -> None:
        self.tracker = tracker
        self.calls = 0

    def update(self, image, t):
        time.sleep(0.1)
        self.calls += 1
        return self.tracker.update(image, t)


async def test_a_slow_tracker_delays_no_setpoint(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        slow = h.service.frames.tracker = SlowTracker(h.service.frames.tracker)
        link = h.service.link
        sent_at: list[float] = []
        send = link.send_attitude_target

        def timed_send(*args, **kwargs):
            sent_at.append(time.perf_counter())
            return send(*args, **kwargs)
        link.send_attitude_target = timed_send
        await asyncio.sleep(1.5)
        link.send_attitude_target = send
        assert slow.calls >= 8  # the vision ran, slowly
        assert h.service.machine.state == sm.State.ENGAGED
        gaps = [b - a for a, b in zip(sent_at, sent_at[1:], strict=False)]
        period = 1.0 / h.cfg.service.setpoint_rate_hz
        assert len(gaps) > 50 and max(gaps) < period + 0.03, max(gaps)


# ------------------------------------------------------------------ a crashing task


async def test_a_crash_of_the_setpoint_task_is_a_failsafe_and_the_stream_restarts(tmp_path):
    async with Harness(tmp_path) as h:
        assert (await h.engage()).accepted
        record = h.service.setpoints.watchdog_record
        crashes = []

        def crash_once(duration_s, t):
            if not crashes:
                crashes.append(t)
                raise RuntimeError("injected")
            record(duration_s, t)
        h.service.setpoints.watchdog_record = crash_once
        await wait_for(lambda: h.service.machine.state == sm.State.FAILSAFE, 3.0, "failsafe")
        assert "ibvs-setpoints crashed (RuntimeError: injected)" in h.service.machine.reason
        await wait_for(lambda: any("ibvs-setpoints crashed" in t for t in h.ap.statustexts),
                       2.0, "the crash's STATUSTEXT")
        sent = len(h.ap.setpoints)
        await asyncio.sleep(0.3)
        assert len(h.ap.setpoints) > sent + 5  # restarted: the stream goes on
        assert h.service.status()["tasks"]["ibvs-setpoints"]["restarts"] == 1


async def test_the_supervisor_restarts_an_auxiliary_task_and_reports_it():
    reports: list[tuple[str, int]] = []
    essential: list[str] = []
    supervisor = TaskSupervisor(lambda text, sev: reports.append((text, sev)), essential.append)
    runs = []

    async def flaky():
        runs.append(1)
        if len(runs) < 3:
            raise OSError(errno.ENOSPC, "No space left on device")

    await asyncio.wait_for(supervisor.start("aux", flaky, restart_delay_s=0.0), 2.0)
    assert len(runs) == 3 and not essential  # auxiliary: no failsafe
    assert [sev for _, sev in reports] == [4, 4]
    assert reports[0][0] == "aux crashed (OSError: [Errno 28] No space left on device); restarted"
    assert supervisor.snapshot()["aux"]["restarts"] == 2


async def test_the_supervisor_never_catches_the_shutdown_cancel():
    supervisor = TaskSupervisor(lambda text, sev: None, lambda text: None)
    task = supervisor.start("loop", lambda: asyncio.sleep(10))
    await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


# ------------------------------------------------------------------ the gap watchdog


def test_the_gap_watchdog_measures_between_setpoints_sent():
    w = SetpointGapWatchdog(warn_gap_s=0.1)
    assert w.sent(0.00) is None
    assert w.sent(0.02) is None
    assert w.sent(0.25) == pytest.approx(0.23)  # over the threshold: reported
    assert w.gaps_over == 1 and w.worst_gap_s == pytest.approx(0.23)
    assert w.age_s(0.30) == pytest.approx(0.05)
    w.pause()  # silent on purpose: no gap runs meanwhile
    assert w.age_s(5.0) is None and w.sent(5.0) is None and w.gaps_over == 1
    assert "gap 230 ms (over 100 ms), 1 so far" in w.describe(0.23)
