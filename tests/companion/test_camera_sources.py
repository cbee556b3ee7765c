"""Camera sources: sim:// against a real FrameServer on loopback, video-file replay through
cv2.VideoWriter/VideoCapture, clock mapping, and clear errors for bad cameras."""

from __future__ import annotations

import socket
import threading
import time

import cv2
import numpy as np
import pytest

from companion.io.camera_sources import (
    FLAG_CLOCK_UNSYNCED,
    CameraOpenError,
    CameraSourceError,
    CorruptFrameError,
    EndOfStream,
    FrameSizeError,
    FrameSource,
    SourceTimeout,
    open_source,
)
from companion.io.frame_protocol import FLAG_LOCKSTEP, pack_frame
from sim.camera.frame_server import FrameServer

pytestmark = pytest.mark.timeout(60)


def _img(i: int, shape=(48, 64, 3)) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def test_sim_source_receives_frames_with_autopilot_stamps():
    server = FrameServer(port=0, lockstep=True)
    with server, open_source(server.url, expected_size=(64, 48)) as src:
        _wait_for_clients(server, 1)
        for i in range(5):
            server.publish(_img(i), exposure_us=40_000 * i + 7)
            assert server.flush(timeout_s=5.0)
            frame = src.read(timeout_s=5.0)
            assert frame.seq == i and frame.exposure_us == 40_000 * i + 7
            assert frame.flags & FLAG_LOCKSTEP
            assert np.array_equal(frame.image, _img(i))
            assert frame.arrival_us is not None


def test_sim_source_full_size_frames_and_stale_frames_are_dropped():
    shape = (480, 640, 3)
    with FrameServer(port=0) as server, open_source(server.url) as src:
        _wait_for_clients(server, 1)
        for i in range(6):
            server.publish(_img(i, shape), exposure_us=i)
        assert server.flush(timeout_s=5.0)
        # The consumer was not reading: it gets the newest frame, older ones were dropped.
        deadline = time.monotonic() + 5.0
        frame = src.read(timeout_s=5.0)
        while frame.seq != 5 and time.monotonic() < deadline:
            frame = src.read(timeout_s=5.0)
        assert frame.seq == 5 and np.array_equal(frame.image, _img(5, shape))
        with pytest.raises(SourceTimeout, match="no new frame"):
            src.read(timeout_s=0.2)


def test_sim_source_two_clients_and_a_wrong_frame_size():
    with FrameServer(port=0) as server:
        a = open_source(server.url, expected_size=(64, 48))
        b = open_source(server.url, expected_size=(640, 480))
        try:
            _wait_for_clients(server, 2)
            server.publish(_img(1), exposure_us=1)
            assert a.read(timeout_s=5.0).seq == 0
            with pytest.raises(FrameSizeError, match="64x48 but the camera is configured as 640x480"):
                b.read(timeout_s=5.0)
        finally:
            a.close()
            b.close()


def test_sim_source_reports_a_corrupt_stream():
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    src = open_source(f"sim://127.0.0.1:{port}", connect_timeout_s=5.0)
    conn, _ = listener.accept()
    try:
        conn.sendall(b"\x00garbage" * 20000)
        with pytest.raises(CorruptFrameError, match="not a frame stream"):
            src.read(timeout_s=5.0)
        assert src.errors > 0
    finally:
        src.close()
        conn.close()
        listener.close()


def test_sim_source_recovers_after_garbage_between_frames():
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    src = open_source(f"sim://127.0.0.1:{port}")
    conn, _ = listener.accept()
    try:
        conn.sendall(b"junk" + pack_frame(3, 99, _img(3)))
        frame = src.read(timeout_s=5.0)
        assert frame.seq == 3 and frame.exposure_us == 99 and src.errors >= 1
    finally:
        src.close()
        conn.close()
        listener.close()


def test_sim_source_without_a_stand_in_is_a_clear_error():
    port = _free_port()
    with pytest.raises(CameraOpenError, match="is `ibvs sim` running"):
        open_source(f"sim://127.0.0.1:{port}", connect_timeout_s=0.3)


def test_video_file_replay_in_order_with_mapped_clock(tmp_path):
    path = tmp_path / "flight.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    assert writer.isOpened()
    for i in range(10):
        img = np.full((48, 64, 3), 20 * i, np.uint8)
        writer.write(img)
    writer.release()

    offset_s = 1000.0
    with open_source(str(path), to_autopilot_s=lambda t: t + offset_s, latency_ms=40.0,
                     expected_size=(64, 48)) as src:
        frames = [src.read() for _ in range(10)]
        with pytest.raises(EndOfStream, match="end of the video after 10 frames"):
            src.read()
    assert [f.seq for f in frames] == list(range(10))
    # Frames stay in order and carry their content (MJPEG is lossy: compare the mean).
    assert [round(float(f.image.mean()) / 20) for f in frames] == list(range(10))
    for f in frames:
        expected = f.arrival_us + (offset_s - 0.040) * 1e6
        assert abs(f.exposure_us - expected) <= 1 and not f.flags & FLAG_CLOCK_UNSYNCED


def test_video_file_before_clock_sync_is_flagged(tmp_path):
    path = tmp_path / "one.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    with open_source(f"file://{path}", to_autopilot_s=lambda t: None) as src:
        assert src.read().flags & FLAG_CLOCK_UNSYNCED
    with open_source(str(path), expected_size=(640, 480)) as src, pytest.raises(
        FrameSizeError, match="32x24"
    ):
        src.read()


def test_a_capture_source_has_no_lockstep_ticks(tmp_path):
    path = tmp_path / "one.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    with open_source(str(path)) as src:
        assert isinstance(src, FrameSource) and not src.tick_paced
        assert src.frame_at_tick_if_ready(0) == (False, None)
        with pytest.raises(CameraSourceError, match="no lockstep ticks"):
            src.frame_at_tick(0)
        assert src.read().seq == 0  # nothing was taken


@pytest.mark.parametrize(
    "source, message",
    [
        ("/dev/video99", "no such device"),
        ("/nonexistent/flight.mp4", "no such video file"),
        ("sim://127.0.0.1", "needs a host and a port"),
        ("ftp://example/x", "unknown camera source scheme"),
        ("", "empty"),
        (-1, "index must be >= 0"),
        (7, "no such device"),
    ],
)
def test_unreadable_cameras_give_clear_errors(source, message):
    with pytest.raises(CameraOpenError, match=message):
        open_source(source, connect_timeout_s=0.2)


def test_a_file_that_is_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("this is not a video")
    with pytest.raises(CameraOpenError, match="cannot be opened"):
        open_source(str(path))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_clients(server: FrameServer, n: int) -> None:
    deadline = time.monotonic() + 5.0
    while server.clients < n:
        assert time.monotonic() < deadline, "client never connected"
        time.sleep(0.01)


def test_lockstep_tick_records_make_frame_delivery_deterministic():
    """A lockstep loop: 20 ms ticks, a frame every other tick. After each tick's publish,
    publish_tick and flush, the companion's frame_at_tick(T) returns exactly that tick's
    frame (or None on ticks without one), however the threads are scheduled."""
    shape = (480, 640, 3)
    server = FrameServer(port=0, lockstep=True)
    with server, open_source(server.url, expected_size=(640, 480)) as src:
        assert isinstance(src, FrameSource) and src.tick_paced
        _wait_for_clients(server, 1)
        got = []
        for tick in range(30):
            t_us = tick * 20_000
            if tick % 2 == 0:
                server.publish(np.full(shape, tick, np.uint8), exposure_us=t_us - 10_000 * (tick > 0))
            server.publish_tick(t_us)
            assert server.flush(timeout_s=5.0)
            frame = src.frame_at_tick(t_us, timeout_s=5.0)
            got.append(None if frame is None else (frame.seq, int(frame.image[0, 0, 0])))
        assert src.stream_time_us == 29 * 20_000
        with pytest.raises(SourceTimeout, match="no tick record"):
            src.frame_at_tick(10**9, timeout_s=0.1)
    assert got == [(t // 2, t) if t % 2 == 0 else None for t in range(30)]


def test_lockstep_frame_at_tick_if_ready_takes_nothing_before_the_tick_record():
    """The non-blocking form: (False, None) until the tick's record is in, leaving the frame
    for the tick; then (True, the frame), as the blocking call would give it."""
    server = FrameServer(port=0, lockstep=True)
    with server, open_source(server.url, expected_size=(64, 48)) as src:
        _wait_for_clients(server, 1)
        server.publish(np.full((48, 64, 3), 7, np.uint8), exposure_us=0)
        assert server.flush(timeout_s=5.0)
        deadline = time.monotonic() + 5.0
        while src.stats()["received"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        assert src.frame_at_tick_if_ready(20_000) == (False, None)
        server.publish_tick(20_000)
        assert server.flush(timeout_s=5.0)
        while src.stream_time_us < 20_000:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        ready, frame = src.frame_at_tick_if_ready(20_000)
        assert ready and frame is not None and int(frame.image[0, 0, 0]) == 7
        assert src.frame_at_tick_if_ready(20_000) == (True, None)  # handed out once


def test_pipelined_lockstep_keeps_the_next_ticks_frame_for_the_next_tick():
    """docs/LOCKSTEP.md "Pipelined peers": the stand-in may already have sent tick k+1's
    frame (and its tick record) while the companion is still at tick k. Tick k gets its own
    frame, tick k+1 the later one; nothing is lost or handed out twice."""
    shape = (48, 64, 3)
    server = FrameServer(port=0, lockstep=True)
    with server, open_source(server.url, expected_size=(64, 48)) as src:
        _wait_for_clients(server, 1)
        # tick 1 (20 ms): frame A; tick 2 (40 ms): frame B, both sent before the companion
        # looks at tick 1
        server.publish(np.full(shape, 1, np.uint8), exposure_us=0)
        server.publish_tick(20_000)
        server.publish(np.full(shape, 2, np.uint8), exposure_us=20_000)
        server.publish_tick(40_000)
        assert server.flush(timeout_s=5.0)
        deadline = time.monotonic() + 5.0
        while src.stream_time_us < 40_000:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        first = src.frame_at_tick(20_000, timeout_s=5.0)
        second = src.frame_at_tick(40_000, timeout_s=5.0)
        third = src.frame_at_tick(40_000, timeout_s=5.0)
    assert first is not None and int(first.image[0, 0, 0]) == 1
    assert second is not None and int(second.image[0, 0, 0]) == 2
    assert third is None
    assert src.dropped == 0


def test_lockstep_frame_at_tick_is_the_frame_the_tick_marker_names():
    """docs/LOCKSTEP.md: the tick marker carries the last published frame's seq; the frame
    a tick's record makes due is that frame, or None if no new frame was due. No flush is
    needed: the wait is for the record."""
    server = FrameServer(port=0, lockstep=True)
    with server, open_source(server.url) as src:
        _wait_for_clients(server, 1)
        got = []
        for tick in range(1, 13):
            last_seq = None
            if tick % 3 == 1:
                last_seq = server.publish(np.full((48, 64, 3), tick, np.uint8),
                                          exposure_us=tick)
            server.publish_tick(tick * 20_000)
            frame = src.frame_at_tick(tick * 20_000, timeout_s=5.0)
            assert (frame.seq if frame is not None else None) == last_seq
            got.append(None if frame is None else frame.seq)
    assert got == [0, None, None, 1, None, None, 2, None, None, 3, None, None]


def test_lockstep_stream_without_tick_records_is_a_clear_timeout():
    """A stand-in not in lockstep sends no tick records: frame_at_tick says so instead of
    guessing which frames are due."""
    server = FrameServer(port=0)
    with server, open_source(server.url) as src:
        _wait_for_clients(server, 1)
        server.publish(np.zeros((48, 64, 3), np.uint8), exposure_us=0)
        with pytest.raises(SourceTimeout, match="is the stand-in in lockstep"):
            src.frame_at_tick(0, timeout_s=0.2)
        assert src.read(timeout_s=5.0).seq == 0  # read free-running, it is there


def test_http_mjpeg_stream_through_open_source():
    from companion.io.mjpeg import MjpegServer

    with MjpegServer(port=0, max_fps=50) as view:
        stop = threading.Event()

        def publish() -> None:
            while not stop.is_set():
                view.publish(np.full((48, 64, 3), 128, np.uint8))
                time.sleep(0.02)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            with open_source(view.url, expected_size=(64, 48), connect_timeout_s=10) as src:
                frame = src.read(timeout_s=10.0)
            assert frame.image.shape == (48, 64, 3) and abs(float(frame.image.mean()) - 128) < 5
        finally:
            stop.set()
            thread.join(timeout=5)


def test_sim_source_reconnects_when_the_stand_in_restarts():
    server = FrameServer(port=0)
    server.start()
    port = server.port
    src = open_source(server.url)
    try:
        _wait_for_clients(server, 1)
        server.publish(_img(1), exposure_us=5_000_000)
        assert src.read(timeout_s=5.0).exposure_us == 5_000_000
        server.close()
        server = FrameServer(port=port).start()  # a new stand-in, time starts again
        _wait_for_clients(server, 1)
        server.publish(_img(2), exposure_us=40_000)
        frame = src.read(timeout_s=5.0)
        assert frame.seq == 0 and frame.exposure_us == 40_000 and src.reconnects >= 1
    finally:
        src.close()
        server.close()
