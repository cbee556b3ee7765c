"""`ibvs sim --follow`: pose interpolation on the followed vehicle's clock, and the camera
rendered from another vehicle's telemetry matching the disc centroids of its true pose."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.core.camera_model import CameraModel
from companion.core.disc_projection import area_centroids_px, project_targets
from sim.camera.renderer import CameraRenderer, quat_wxyz_to_matrix
from sim.config import load_sim_config, updated
from sim.follow import Follower
from sim.pose_interpolation import (
    ExtrapolationRefused,
    NoPoseYet,
    PoseInterpolator,
    StaleStream,
    exposure_grid_start,
    quat_from_euler,
    slerp,
)

sys.path.insert(0, str(Path(__file__).parent))
from standin_harness import RunningSim, command, connect, free_port, wait_for  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def _yaw_quat(deg: float) -> np.ndarray:
    x, y, z, w = Rotation.from_euler("z", deg, degrees=True).as_quat()
    return np.array([w, x, y, z])


def _angle_deg(qa, qb) -> float:
    return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(qa, qb))))))


# ------------------------------------------------------------------------ interpolation


def test_exact_at_samples_and_linear_between_positions():
    ip = PoseInterpolator()
    for k in range(5):  # position at 50 Hz, attitude at 100 Hz, offset by 3 ms
        ip.add_position(0.02 * k, (k, 2.0 * k, -1.0 - k))
    for k in range(10):
        ip.add_attitude(0.003 + 0.01 * k, _yaw_quat(5.0 * k))
    pose = ip.pose_at(0.04)
    assert pose.position_ned.tolist() == [2.0, 4.0, -3.0]  # exactly the sample
    assert np.allclose(ip.pose_at(0.033).quat_wxyz, _yaw_quat(15.0), atol=1e-12)
    pose = ip.pose_at(0.05)  # half way between two position samples
    assert np.allclose(pose.position_ned, [2.5, 5.0, -3.5], atol=1e-12)
    # attitude between its own samples (0.043 and 0.053): 20 + 0.7 * 5 degrees of yaw
    assert _angle_deg(pose.quat_wxyz, _yaw_quat(23.5)) < 1e-9


def test_slerp_keeps_constant_angular_rate_and_takes_the_short_way():
    q0, q1 = _yaw_quat(0.0), _yaw_quat(120.0)
    for u in (0.0, 0.25, 0.5, 0.9, 1.0):
        assert _angle_deg(slerp(q0, q1, u), _yaw_quat(120.0 * u)) < 1e-9
    # -q1 is the same attitude: the result must not swing the long way round
    assert _angle_deg(slerp(q0, -q1, 0.5), _yaw_quat(60.0)) < 1e-9
    ip = PoseInterpolator()
    ip.add_position(0.0, (0, 0, 0))
    ip.add_position(0.1, (0, 0, 0))
    ip.add_attitude(0.0, q0)
    ip.add_attitude(0.1, -q1)
    assert _angle_deg(ip.pose_at(0.025).quat_wxyz, _yaw_quat(30.0)) < 1e-9


def test_euler_attitude_matches_scipy():
    q = quat_from_euler(0.1, -0.2, 2.5)
    x, y, z, w = Rotation.from_euler("ZYX", [2.5, -0.2, 0.1]).as_quat()
    assert _angle_deg(q, [w, x, y, z]) < 1e-9


def test_refuses_extrapolation_beyond_its_bound():
    ip = PoseInterpolator(max_extrapolation_s=0.02)
    for k in range(3):
        ip.add_position(0.1 * k, (k, 0.0, 0.0))
        ip.add_attitude(0.1 * k, _yaw_quat(10.0 * k))
    assert ip.ready_until() == pytest.approx(0.22)
    pose = ip.pose_at(0.21)  # within the bound: along the last two samples
    assert pose.position_ned[0] == pytest.approx(2.1)
    assert _angle_deg(pose.quat_wxyz, _yaw_quat(21.0)) < 1e-6
    with pytest.raises(ExtrapolationRefused, match="LOCAL_POSITION_NED"):
        ip.pose_at(0.23)
    with pytest.raises(ExtrapolationRefused):
        ip.pose_at(-0.01)  # before the first sample
    strict = PoseInterpolator()  # the follower's setting: interpolation only
    strict.add_position(0.0, (0, 0, 0))
    strict.add_position(0.02, (0, 0, 0))
    strict.add_attitude(0.0, _yaw_quat(0))
    strict.add_attitude(0.01, _yaw_quat(0))
    assert strict.ready_until() == 0.01  # the older stream's newest sample
    with pytest.raises(ExtrapolationRefused, match="ATTITUDE"):
        strict.pose_at(0.015)


def test_stale_or_missing_stream_gives_a_clear_error():
    ip = PoseInterpolator(max_gap_s=0.25)
    with pytest.raises(NoPoseYet, match="LOCAL_POSITION_NED"):
        ip.pose_at(0.0)
    assert ip.ready_until() is None
    ip.add_position(0.0, (0, 0, 0))
    ip.add_position(1.0, (1, 0, 0))  # a second without position in between
    for k in range(11):
        ip.add_attitude(0.1 * k, _yaw_quat(0))
    with pytest.raises(StaleStream, match="LOCAL_POSITION_NED has a gap of 1000 ms"):
        ip.pose_at(0.5)
    assert ip.pose_at(1.0).position_ned[0] == 1.0  # at a sample it is still exact


def test_out_of_order_and_bad_samples_are_refused():
    ip = PoseInterpolator()
    assert ip.add_position(0.1, (0, 0, 0))
    assert not ip.add_position(0.05, (9, 9, 9))  # older than the newest: reordered UDP
    assert not ip.add_position(0.1, (9, 9, 9))  # a duplicate
    assert not ip.add_position(0.2, (math.nan, 0, 0))
    assert not ip.add_attitude(0.2, (0, 0, 0, 0))
    assert ip.position.times == [0.1]


def test_exposure_grid():
    assert exposure_grid_start(0.0, 40_000) == 0
    assert exposure_grid_start(0.001, 40_000) == 40_000
    assert exposure_grid_start(0.04, 40_000) == 40_000
    assert exposure_grid_start(12.3456, 40_000) == 12_360_000


def test_follower_renders_on_its_grid_and_skips_a_stalled_stream():
    cfg = updated(load_sim_config(), frames={"port": 0, "mjpeg_port": 0})
    logged: list[str] = []
    follower = Follower(f"udpin:127.0.0.1:{free_port()}", cfg, serve=False, log=logged.append)
    try:
        ip = follower.interp
        for k in range(51):  # 1 s of both streams, hovering at 3 m
            ip.add_position(1.0 + 0.02 * k, (2.0, 1.5, -3.0))
            ip.add_attitude(1.005 + 0.02 * k, (1.0, 0.0, 0.0, 0.0))
        follower.render_due()
        # exposures k * 40 ms from 1.040 s (the grid after 1.005 s, where both streams
        # start) to 2.000 s (the position stream's newest sample)
        assert follower.frames == 25
        seq, exposure_us, image = follower.last_frame
        assert (seq, exposure_us, image.shape) == (24, 2_000_000, (480, 640, 3))
        # position stalls for 0.52 s while the attitude keeps coming: no frames in the gap
        for k in range(1, 41):
            ip.add_attitude(1.985 + 0.02 * k, (1.0, 0.0, 0.0, 0.0))
        ip.add_position(2.52, (2.0, 1.5, -3.0))
        follower.render_due()
        assert follower.counters["frames_skipped_StaleStream"] == 12  # 2.04 .. 2.48 s
        assert follower.frames == 25 + 1  # and 2.520 s, exactly at the new sample
        assert any("LOCAL_POSITION_NED has a gap" in line for line in logged)
    finally:
        follower.close()


# ------------------------------------------------------------------------ integration


def _soft_centroid(image, floor, lit, near_px: np.ndarray) -> np.ndarray:
    """Coverage-weighted centroid of one disc (its colour change over the known floor)."""
    diff = image.astype(np.float32) - floor.astype(np.float32)
    ref = lit.astype(np.float32) - floor.astype(np.float32)
    coverage = np.clip((diff * ref).sum(axis=2) / np.maximum((ref * ref).sum(axis=2), 1e-6),
                       0, 1)
    near = np.zeros(image.shape[:2], np.uint8)
    cv2.fillPoly(near, [np.rint(near_px).astype(np.int32)], 1)
    near = cv2.dilate(near, np.ones((5, 5), np.uint8))
    m = cv2.moments(np.where((coverage > 0.02) & (near > 0), coverage, 0).astype(np.float32))
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_ibvs_sim_follow_renders_the_followed_vehicles_pose(tmp_path):
    vehicle = RunningSim(speed=1.0, max_sim_s=60.0)
    truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    sim = vehicle.sim
    step = sim.step

    def recording_step() -> None:  # the vehicle's true pose at every physics step
        step()
        truth[sim.step_index] = (sim.truth.position_ned.copy(), sim.truth.quat_wxyz.copy())

    sim.step = recording_step
    frame_port = free_port(socket.SOCK_STREAM)
    follower = None
    source = None
    with vehicle:
        api = connect(vehicle.api_port)
        try:
            # the follower takes the GCS link, as a ground station would
            follower = subprocess.Popen(
                [sys.executable, "-m", "companion.cli", "sim", "--follow",
                 f"udpin:127.0.0.1:{vehicle.gcs_port}", "--duration", "40",
                 "--set", f"frames.port={frame_port}", "--set", "frames.mjpeg_port=0",
                 # the rendered pixels themselves: this measures the pose, not JPEG's effect
                 "--set", "frames.encoding=raw"],
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
            assert wait_for(api, "HEARTBEAT", 5.0) is not None
            assert command(api, 400, 1).result == 0  # arm
            assert command(api, 22, *[math.nan] * 6, 2.5).result == 0  # take off to 2.5 m
            source = _open_frames(frame_port, follower)
            frames = []
            deadline = time.monotonic() + 25.0
            while len(frames) < 40 and time.monotonic() < deadline:
                frame = source.read(timeout_s=2.0)
                pos = truth.get(_step_of(frame.exposure_us, sim.dt_s))
                if pos is not None and pos[0][2] < -1.5:  # climbing and above 1.5 m
                    frames.append(frame)
        finally:
            api.close()
            if source is not None:
                source.close()
            if follower is not None:
                follower.send_signal(signal.SIGINT)  # Ctrl-C: it prints its summary
                try:
                    out, _ = follower.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    follower.kill()
                    out, _ = follower.communicate()
                print(out)
    assert len(frames) >= 40, "too few frames from the follower"

    cfg = vehicle.cfg
    camera = CameraModel.from_config(cfg.camera)
    reference = CameraRenderer(cfg.camera, cfg.targets, np.random.default_rng(0), 0.0)
    floor = reference.floor_image
    worst = 0.0
    heights = []
    for frame in frames:
        assert frame.exposure_us % 40_000 == 0  # the 25 Hz grid of the vehicle's clock
        position, quat = truth[_step_of(frame.exposure_us, sim.dt_s)]
        heights.append(-position[2])
        R = quat_wxyz_to_matrix(quat)
        expected = area_centroids_px(camera, cfg.targets, position, R)
        outlines = project_targets(camera, cfg.targets, position, R)
        for i, outline in enumerate(outlines):
            measured = _soft_centroid(frame.image, floor, reference.disc_colour_image(i),
                                      outline.visible_px)
            worst = max(worst, float(np.linalg.norm(measured - expected[i])))
    assert max(heights) - min(heights) > 0.1  # the vehicle moved while it was followed
    # measured 0.05 px: interpolation of 50/100 Hz samples stamped in whole ms, render noise
    print(f"followed {len(frames)} frames at {min(heights):.2f}-{max(heights):.2f} m: "
          f"worst centroid error {worst:.3f} px")
    assert worst < 0.25, f"rendered centroids {worst:.3f} px from the followed pose's"


def _step_of(exposure_us: int, dt_s: float) -> int:
    return int(round(exposure_us / 1e6 / dt_s))


def _open_frames(port: int, process: subprocess.Popen):
    from companion.io.camera_sources import open_source

    deadline = time.monotonic() + 20.0
    while True:
        try:
            return open_source(f"sim://127.0.0.1:{port}", connect_timeout_s=2.0)
        except Exception:
            if process.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _ibvs_sim(*argv: str) -> int:
    import argparse

    from sim import command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(list(argv)))


def test_follow_refuses_options_of_the_simulation_and_bad_urls(capsys):
    port = free_port()
    assert _ibvs_sim("--follow", f"udpin:127.0.0.1:{port}", "--lockstep") == 2
    assert "--lockstep cannot be used with --follow" in capsys.readouterr().err
    assert _ibvs_sim("--follow", f"udpin:127.0.0.1:{port}", "--dialect", "ardupilot") == 2
    assert "--dialect cannot be used with --follow" in capsys.readouterr().err
    assert _ibvs_sim("--follow", "  ") == 2
    assert "needs a MAVLink connection URL" in capsys.readouterr().err
    assert _ibvs_sim("--follow", "udpin:127.0.0.1:notaport", "--set", "frames.port=0",
                     "--set", "frames.mjpeg_port=0") == 2
    err = capsys.readouterr().err
    assert "cannot open the connection" in err and "udpin:0.0.0.0:14550" in err
    # nobody there: it waits for the given time and says so
    assert _ibvs_sim("--follow", f"udpin:127.0.0.1:{port}", "--duration", "0.3",
                     "--set", "frames.port=0", "--set", "frames.mjpeg_port=0") == 1
    assert "no MAVLink vehicle heard" in capsys.readouterr().err
