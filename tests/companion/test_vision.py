"""Vision: blob detection, sub-pixel centroids, tracking, rejection, errors, debug view.

Tolerances come from docs/GAINS.md §6.6: at fx = 250 px one pixel is 0.004 rad; ray noise of
0.0005 rad (0.125 px) was harmless, 0.001 rad (0.25 px) slowed settling, 0.002 rad (0.5 px)
diverged. Centroid noise must therefore stay below 0.125 px for blobs of 2 px radius and more
(the default discs are 2 px in radius at about 7.5 m) and below 0.25 px even for the 1.25 px
blobs seen from 12 m; the bias (a constant offset of the goal) must stay below 0.05 px.
Measured with seeds (the printed numbers are reproduced in the vision report):

  radius px  noise  bias (x, y) px    std (x, y) px   soft rms   hard-mask rms
  1.25       2      +0.012 +0.010     0.077 0.067     0.073      0.147
  1.25       6      +0.002 +0.011     0.113 0.101     0.108      0.154
  1.25       10     -0.003 +0.024     0.178 0.147     0.164      0.319
  2          6      +0.018 -0.000     0.071 0.067     0.070      0.100
  3          6      +0.011 +0.001     0.053 0.052     0.053      0.079
  6          6      +0.004 +0.002     0.037 0.036     0.036      0.059
  15         6      +0.002 +0.001     0.038 0.034     0.036      0.044
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from vision_frames import RED, Scene, circular_path, default_targets, truth

from companion.config import ConfigError, TargetsConfig, read_toml, validate
from companion.vision import (
    BlobDetector,
    BlobTracker,
    FrameError,
    VisionConfig,
    VisionError,
    validate_frame,
)
from companion.vision.debug_view import DebugRecorder, draw_detections
from companion.vision.synthetic import SyntheticBlob, render_frame

TARGETS = default_targets()
W, H = 640, 480


@pytest.fixture(autouse=True)
def _one_thread():
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(threads)


def _precision(radius: float, noise: float, *, n: int = 40, seed: int = 0, name: str = "red",
               rgb=RED, minor: float | None = None):
    """Soft-centroid errors (n, 2) and hard-mask centroid errors of one blob at random
    sub-pixel positions and orientations, each in its own small seeded frame."""
    det = BlobDetector(TARGETS)
    rng = np.random.default_rng(seed)
    size = int(2 * (2.5 * radius + 6)) + 1
    soft, hard = [], []
    for k in range(n):
        x, y = size / 2 + rng.uniform(-0.5, 0.5), size / 2 + rng.uniform(-0.5, 0.5)
        blob = SyntheticBlob(x, y, rgb, radius, None if minor is None else minor,
                             rng.uniform(0, 180))
        frame = render_frame(size, size, [blob], seed=seed * 977 + k, noise_sigma=noise)
        found = [b for b in det.measure_window(frame, name, (0, 0, size, size), radius)
                 if b.rejected is None]
        assert len(found) == 1, f"r={radius} noise={noise} frame {k}: {found}"
        soft.append((found[0].x_px - x, found[0].y_px - y))
        mask = det.by_name[name].mask(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV_FULL))
        m = cv2.moments(mask, binaryImage=True)
        hard.append((m["m10"] / m["m00"] - x, m["m01"] / m["m00"] - y))
    return np.array(soft), np.array(hard)


# ------------------------------------------------------------------------ centroid precision


@pytest.mark.parametrize(
    ("radius", "noise", "max_std"),
    [
        (1.25, 2.0, 0.25), (1.25, 6.0, 0.25), (1.25, 10.0, 0.25),
        (2.0, 2.0, 0.125), (2.0, 6.0, 0.125),
        (3.0, 6.0, 0.125), (6.0, 6.0, 0.125), (15.0, 2.0, 0.125), (15.0, 10.0, 0.125),
    ],
)
def test_centroid_is_subpixel_and_unbiased(radius, noise, max_std):
    soft, hard = _precision(radius, noise)
    bias, std = soft.mean(axis=0), soft.std(axis=0)
    rms_soft = math.sqrt(float((soft**2).mean()))
    rms_hard = math.sqrt(float((hard**2).mean()))
    print(f"r={radius} noise={noise}: bias {bias.round(3)} std {std.round(3)} "
          f"rms soft {rms_soft:.3f} hard {rms_hard:.3f} px")
    assert np.all(np.abs(bias) < 0.05)
    assert np.all(std < max_std)
    # The soft coverage mask is what buys the precision: it beats a hard mask's centroid.
    assert rms_soft < rms_hard


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    x=st.floats(40.0, 60.0), y=st.floats(40.0, 60.0), radius=st.floats(1.5, 15.0),
    squash=st.floats(0.5, 1.0), angle=st.floats(0.0, 180.0), noise=st.floats(0.0, 6.0),
    colour=st.sampled_from(range(4)),
)
def test_any_disc_or_ellipse_of_any_target_colour_is_found_at_its_centre(
        x, y, radius, squash, angle, noise, colour):
    target = TARGETS.blobs[colour]
    blob = SyntheticBlob(x, y, tuple(target.rgb), radius, max(radius * squash, 1.2), angle)
    frame = render_frame(100, 100, [blob], seed=int(x * 1000) % 997, noise_sigma=noise)
    det = BlobDetector(TARGETS)
    found = [b for b in det.measure_window(frame, target.name, (0, 0, 100, 100), radius)
             if b.rejected is None]
    assert len(found) == 1
    # 4 sigma of the precision measured above for the smallest blobs.
    assert math.hypot(found[0].x_px - x, found[0].y_px - y) < 0.5
    for other in TARGETS.blobs:  # and no other colour sees it
        if other.name != target.name:
            assert not det.measure_window(frame, other.name, (0, 0, 100, 100), radius)


def test_centroid_of_an_ellipse_is_its_area_centroid():
    # Fisheye and perspective squash discs into ellipses; the area centroid is still the centre.
    soft, _ = _precision(6.0, 4.0, minor=3.0, seed=3)
    assert np.all(np.abs(soft.mean(axis=0)) < 0.05)
    assert np.all(soft.std(axis=0) < 0.125)


def test_area_is_the_coverage_area():
    det = BlobDetector(TARGETS)
    for radius in (1.5, 4.0, 12.0):
        frame = render_frame(80, 80, [SyntheticBlob(40.3, 39.8, RED, radius)], seed=2)
        (blob,) = [b for b in det.measure_window(frame, "red", (0, 0, 80, 80), radius)
                   if b.rejected is None]
        assert blob.area_px2 == pytest.approx(math.pi * radius**2, rel=0.08)
        assert 0.0 < blob.confidence <= 1.0


# ------------------------------------------------------------------------ colours


@pytest.mark.parametrize("depth_m", [1.0, 2.0, 8.0, 12.0])
def test_four_colours_separated_under_noise_and_lighting_gradient(depth_m):
    # From 8 m on, each target's window also holds its neighbours (11 px apart at 8 m).
    scene = Scene(TARGETS, depth_m=depth_m, noise_sigma=8.0, gradient=0.4, seed=4)
    for k, centre in enumerate([(320, 240), (150, 120), (480, 330), (200, 380)]):
        frame, blobs = scene.render(centre, yaw_deg=37.0 * k, k=k)
        tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
        for det in (tracker.update(frame), tracker.update(frame)):  # acquired, then tracked
            assert det.all_found, det.summary()
            err = np.abs(det.centroids_px() - truth(blobs))
            # Each colour found where that colour was painted: within ~3.5 sigma of the
            # precision above (noise 8 here; blobs of 1.9 px radius at 8 m, 1.25 px at 12 m).
            assert err.max() < (0.5 if depth_m >= 8 else 0.3), err


@pytest.mark.parametrize("noise", [12.0, 15.0])
def test_heavy_noise_does_not_flood_the_full_frame_search(noise):
    # Noise makes grey pixels look faintly coloured; proposals come from a smoothed frame.
    scene = Scene(TARGETS, depth_m=12.0, noise_sigma=noise, seed=19)
    frame, blobs = scene.render((300, 250))
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    assert len(tracker.detector.candidate_regions(frame)) <= 8
    det = tracker.update(frame)
    assert det.all_found, det.summary()
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.75


def test_colour_ranges_come_from_the_targets_rgb():
    det = BlobDetector(TARGETS)
    hues = {s.name: s.hue * 360 / 256 for s in det.specs}
    assert hues["red"] == pytest.approx(0.0, abs=1)
    assert hues["yellow"] == pytest.approx(53.7, abs=1)
    assert hues["green"] == pytest.approx(128.0, abs=1)
    assert hues["blue"] == pytest.approx(230.0, abs=1)
    # Red wraps around hue 0: two intervals.
    assert len(det.by_name["red"].hue_ranges()) == 2


# ------------------------------------------------------------------------ tracking


def test_tracking_through_motion_uses_windows_and_stays_precise():
    scene = Scene(TARGETS, depth_m=2.5, noise_sigma=4.0, seed=5)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    errors, full_searches = [], 0
    for k in range(60):
        frame, blobs = scene.render(circular_path(k), yaw_deg=3.0 * k, k=k)
        det = tracker.update(frame, t_s=0.04 * k)
        assert det.all_found and det.usable, f"frame {k}: {det.summary()}"
        full_searches += det.full_frame_search
        if k > 0:
            assert all(t.source == "window" for t in det.targets)
        errors.append(det.centroids_px() - truth(blobs))
    errors = np.array(errors)
    assert full_searches == 1  # only the first frame
    assert np.abs(errors).max() < 0.3
    assert np.abs(errors.reshape(-1, 2).mean(axis=0)).max() < 0.03


def test_tracking_without_timestamps_uses_frame_counts():
    scene = Scene(TARGETS, depth_m=3.0, seed=6)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    for k in range(20):
        frame, _ = scene.render((200 + 9.0 * k, 240 - 4.0 * k), k=k)
        det = tracker.update(frame)
        assert det.all_found
        assert det.frame_index == k
        assert k == 0 or not det.full_frame_search


def test_repeated_or_backward_time_stamps_do_not_derail_tracking():
    scene = Scene(TARGETS, depth_m=3.0, seed=21)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    stamps = [0.0, 0.04, 0.08, 0.08, 0.06, 0.12, 0.16]  # a duplicate and a step back
    for k, t in enumerate(stamps):
        frame, blobs = scene.render((250 + 5.0 * k, 240), k=k)
        det = tracker.update(frame, t)
        assert det.all_found, f"frame {k}: {det.summary()}"
        assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3


def test_a_fast_jump_falls_back_to_the_full_frame():
    scene = Scene(TARGETS, depth_m=3.0, seed=7)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    tracker.update(scene.render((200, 200), k=0)[0], 0.0)
    tracker.update(scene.render((202, 200), k=1)[0], 0.04)
    frame, blobs = scene.render((450, 330), k=2)  # far outside every search window
    det = tracker.update(frame, 0.08)
    assert det.full_frame_search
    assert det.all_found, det.summary()
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3


def test_occluded_target_is_reported_then_reacquired():
    scene = Scene(TARGETS, depth_m=3.0, seed=8)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    for k in range(30):
        hidden = {"blue"} if 10 <= k < 16 else set()
        frame, blobs = scene.render((300 + 2.0 * k, 240), k=k, hidden=hidden)
        det = tracker.update(frame, 0.04 * k)
        if hidden:
            assert not det.all_found and not det.usable
            assert det.missing == ("blue",)
            blue = det.by_name("blue")
            assert not blue.found and blue.centroid_px is None and blue.reason
            assert math.isnan(det.centroids_px()[2, 0])
            assert "blue" in det.summary()
            assert det.n_found == 3
        else:
            assert det.all_found, f"frame {k}: {det.summary()}"
            assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3


def test_required_targets_makes_a_partial_frame_usable():
    vision = VisionConfig(required_targets=3)
    scene = Scene(TARGETS, depth_m=3.0, seed=9, hidden={"green"})
    det = BlobTracker(TARGETS, vision, W, H).update(scene.render((320, 240))[0])
    assert det.usable and not det.all_found and det.missing == ("green",)


def test_target_leaving_the_frame_is_reported():
    scene = Scene(TARGETS, depth_m=2.0, seed=10)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    seen_missing = False
    for k in range(40):
        centre = (420 + 6.0 * k, 240)  # drifting right: green (east) leaves first
        frame, blobs = scene.render(centre, k=k)
        det = tracker.update(frame, 0.04 * k)
        green = blobs[1]
        inside = green.x_px + green.radius_px < W - 1.5
        if inside:
            assert det.by_name("green").found, f"frame {k}: {det.summary()}"
        elif green.x_px - green.radius_px > W - 1:  # wholly out
            assert not det.by_name("green").found
            assert not det.all_found
            seen_missing = True
        g = det.by_name("green")
        if g.found:  # never a truncated (biased) centroid at the border
            assert abs(g.x_px - green.x_px) < 0.3
    assert seen_missing


def test_truncated_blob_at_the_border_is_not_used():
    det = BlobDetector(TARGETS)
    frame = render_frame(100, 100, [SyntheticBlob(97.0, 50.0, RED, 6.0)], seed=11)
    (blob,) = det.measure_window(frame, "red", (0, 0, 100, 100), 6.0)
    assert blob.rejected and "border" in blob.rejected


# ------------------------------------------------------------------------ spurious blobs


def _scene_with(extras, hidden=frozenset(), seed=12):
    extras = list(extras)
    for b in list(extras):
        if b is SPURIOUS["ring"]:
            extras.append(SyntheticBlob(b.x_px, b.y_px, (130, 128, 128), 5.5))
    return Scene(TARGETS, depth_m=3.0, seed=seed, hidden=set(hidden), extras=extras)


SPURIOUS = {
    # Same colour, wrong shape or size, all near the pattern (which spans ~ +-21 px here).
    "stripe": SyntheticBlob(330, 300, RED, 18.0, 2.0, 20.0),
    "big_disc": SyntheticBlob(420, 340, RED, 40.0),
    "ring": SyntheticBlob(250, 300, RED, 9.0),  # with a floor-grey hole painted below
    "speck": SyntheticBlob(360, 260, RED, 0.5),
}


@pytest.mark.parametrize("kind", sorted(SPURIOUS))
def test_spurious_blob_beside_the_target_is_not_taken(kind):
    scene = _scene_with([SPURIOUS[kind]])
    frame, blobs = scene.render((320, 240))
    det = BlobTracker(TARGETS, width_px=W, height_px=H).update(frame)
    assert det.all_found, det.summary()
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3


@pytest.mark.parametrize("kind", sorted(SPURIOUS))
def test_spurious_blob_is_not_taken_for_an_occluded_target(kind):
    scene = _scene_with([SPURIOUS[kind]], hidden={"red"})
    frame, _ = scene.render((320, 240))
    det = BlobTracker(TARGETS, width_px=W, height_px=H).update(frame)
    assert det.missing == ("red",), det.summary()
    assert det.by_name("red").reason


def test_a_look_alike_inside_the_search_window_does_not_steal_the_track():
    scene = Scene(TARGETS, depth_m=3.0, seed=18)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    for k in range(3):
        assert tracker.update(scene.render((320 + k, 240), k=k)[0], 0.04 * k).all_found
    red = scene.blobs((323, 240))[0]
    # A disc of the same colour and size 3 px beyond the target's rim, inside its window.
    scene.extras = [SyntheticBlob(red.x_px + 11.0, red.y_px - 7.0, RED, red.radius_px)]
    frame, blobs = scene.render((323, 240), k=3)
    det = tracker.update(frame, 0.12)
    assert det.all_found and not det.full_frame_search
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3
    # Touching the target, it merges with it: the merged blob is refused, not used biased.
    scene.extras = [SyntheticBlob(red.x_px + 7.0, red.y_px - 4.0, RED, red.radius_px)]
    det = tracker.update(scene.render((323, 240), k=4)[0], 0.16)
    assert det.missing == ("red",), det.summary()


def test_ring_and_far_away_disc_not_taken_for_an_occluded_tracked_target():
    ring = [SyntheticBlob(320, 330, RED, 12.0), SyntheticBlob(320, 330, (130, 128, 128), 7.5)]
    far = [SyntheticBlob(600, 40, RED, 5.0)]  # the right size, ~300 px from the pattern
    scene = Scene(TARGETS, depth_m=3.0, seed=13)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    for k in range(3):
        assert tracker.update(scene.render((320, 240), k=k)[0], 0.04 * k).all_found
    scene.extras = ring + far
    frame, _ = scene.render((320, 240), k=3, hidden={"red"})
    det = tracker.update(frame, 0.12)
    assert det.missing == ("red",), det.summary()
    assert det.full_frame_search


# ------------------------------------------------------------------------ bad frames


@pytest.mark.parametrize(
    ("frame", "words"),
    [
        (None, "no frame"),
        (np.zeros((0, 0, 3), np.uint8), "empty"),
        (np.zeros((480, 640), np.uint8), "3-channel"),
        (np.zeros((480, 640, 4), np.uint8), "3-channel"),
        (np.zeros((480, 640, 3), np.float32), "8-bit"),
        (np.zeros((240, 320, 3), np.uint8), "320x240"),
        ("not an image", "numpy"),
        (b"\x00" * 100, "numpy"),
    ],
)
def test_bad_frames_give_a_clear_error(frame, words):
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    with pytest.raises(FrameError, match=words):
        tracker.update(frame)
    with pytest.raises(FrameError):
        validate_frame(frame, W, H)


def test_non_finite_frame_time_is_an_error():
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    with pytest.raises(FrameError, match="time"):
        tracker.update(np.zeros((H, W, 3), np.uint8), t_s=float("nan"))


@pytest.mark.parametrize("fill", ["black", "white", "grey", "garbage"])
def test_frames_without_targets_report_every_target_missing(fill):
    rng = np.random.default_rng(14)
    frame = {
        "black": np.zeros((H, W, 3), np.uint8),
        "white": np.full((H, W, 3), 255, np.uint8),
        "grey": np.full((H, W, 3), 128, np.uint8),
        "garbage": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
    }[fill]
    det = BlobTracker(TARGETS, width_px=W, height_px=H).update(frame)
    assert not det.usable
    if fill != "garbage":
        assert det.n_found == 0
        assert all(t.reason for t in det.targets)


# ------------------------------------------------------------------------ configuration


def test_vision_config_loads_from_toml_with_clear_errors(tmp_path):
    good = tmp_path / "v.toml"
    good.write_text("[vision]\nhue_tol_deg = 12.0\n[vision.colours.red]\nsat_min = 100\n")
    vision = validate(VisionConfig, read_toml(good)["vision"], str(good))
    assert vision.hue_tol_deg == 12.0 and vision.colours["red"].sat_min == 100
    assert BlobDetector(TARGETS, vision).by_name["red"].sat_min == 100
    bad = tmp_path / "bad.toml"
    bad.write_text("[vision]\nhue_tol_degs = 12.0\nsat_min = 300\n")
    with pytest.raises(ConfigError) as exc:
        validate(VisionConfig, read_toml(bad)["vision"], str(bad))
    assert "bad.toml" in str(exc.value) and "hue_tol_degs" in str(exc.value)
    assert "sat_min" in str(exc.value)


def test_unknown_colour_override_is_an_error():
    with pytest.raises(ConfigError, match="purple"):
        BlobDetector(TARGETS, VisionConfig(colours={"purple": {"sat_min": 50}}))


def test_overlapping_hues_are_an_error():
    with pytest.raises(ConfigError, match="overlap"):
        BlobDetector(TARGETS, VisionConfig(hue_tol_deg=40.0))


def test_grey_target_colour_is_an_error():
    grey = TargetsConfig(blobs=[{"name": "g", "x_m": 0, "y_m": 0, "rgb": [120, 125, 128]}])
    with pytest.raises(ConfigError, match="too grey"):
        BlobDetector(grey)


def test_tracker_from_the_camera_config():
    from companion.config import CameraConfig

    camera = validate(CameraConfig, read_toml("configs/camera_default.toml")["camera"])
    tracker = BlobTracker.from_configs(TARGETS, camera)
    assert (tracker.width_px, tracker.height_px) == (camera.width_px, camera.height_px)
    with pytest.raises(FrameError, match="configured"):
        tracker.update(np.zeros((480, 639, 3), np.uint8))


def test_required_targets_beyond_the_configured_is_an_error():
    with pytest.raises(ConfigError, match="required_targets"):
        BlobTracker(TARGETS, VisionConfig(required_targets=5))


def test_rgb_channel_order():
    scene = Scene(TARGETS, depth_m=3.0, seed=15)
    frame, blobs = scene.render((320, 240))
    det = BlobTracker(TARGETS, VisionConfig(channel_order="rgb"), W, H).update(frame[:, :, ::-1])
    assert det.all_found  # a channel-reversed view (not contiguous) is accepted
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3


# ------------------------------------------------------------------------ the stand-in's camera


def test_detects_the_stand_in_renderers_discs_at_their_area_centroids():
    renderer_mod = pytest.importorskip("sim.camera.renderer")
    from scipy.spatial.transform import Rotation

    from companion.config import CameraConfig

    camera = validate(CameraConfig, read_toml("configs/camera_default.toml")["camera"])
    renderer = renderer_mod.CameraRenderer(camera, TARGETS, np.random.default_rng(0), 2.0)
    poses = [  # (position NED m, (roll, pitch, yaw) deg)
        ((2.0, 1.5, -3.0), (15.0, 0.0, 0.0)),  # the paper's start, tilted
        ((2.0, 1.5, -3.0), (0.0, -15.0, 0.0)),
        ((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)),  # the goal: ~15 px discs
        ((0.3, -0.2, -1.2), (5.0, 3.0, 30.0)),
        ((0.5, 0.5, -6.0), (0.0, 0.0, 0.0)),
        ((0.0, 0.0, -12.0), (0.0, 0.0, 0.0)),  # ~1.25 px discs
    ]
    worst = 0.0
    for pos, (roll, pitch, yaw) in poses:
        x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_quat()
        frame = renderer.render(pos, [w, x, y, z])
        det = BlobTracker(TARGETS, width_px=W, height_px=H).update(frame)
        assert det.all_found, f"{pos}: {det.summary()}"
        want = np.array([p.centroid_px for p in renderer.last_projections])
        err = np.abs(det.centroids_px() - want).max()
        worst = max(worst, err)
        areas = np.array([p.area_px for p in renderer.last_projections])
        got = np.array([t.area_px2 for t in det.targets])
        assert np.all(np.abs(got - areas) <= 0.1 * areas + 0.5)
    print(f"stand-in renderer: worst centroid error {worst:.3f} px")
    assert worst < 0.15


def test_tracks_the_stand_in_renderer_through_a_descent_from_12_m():
    renderer_mod = pytest.importorskip("sim.camera.renderer")
    from scipy.spatial.transform import Rotation

    from companion.config import CameraConfig

    camera = validate(CameraConfig, read_toml("configs/camera_default.toml")["camera"])
    renderer = renderer_mod.CameraRenderer(camera, TARGETS, np.random.default_rng(1), 2.0)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    n, worst, windowed = 80, 0.0, 0
    for k in range(n):
        s = k / (n - 1)
        pos = (2.0 * (1 - s), 1.5 * (1 - s), -(12.0 * (1 - s) + s))  # 12 m down to 1 m
        roll, pitch, yaw = 8 * math.sin(k / 5) * (1 - s), 6 * math.cos(k / 7) * (1 - s), 40 * s
        x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_quat()
        det = tracker.update(renderer.render(pos, [w, x, y, z]), 0.04 * k)
        assert det.all_found, f"frame {k} at {pos}: {det.summary()}"
        windowed += not det.full_frame_search
        want = np.array([p.centroid_px for p in renderer.last_projections])
        worst = max(worst, float(np.abs(det.centroids_px() - want).max()))
    print(f"descent 12 m -> 1 m: worst centroid error {worst:.3f} px, "
          f"{windowed}/{n} frames tracked in windows only")
    assert worst < 0.2
    assert windowed >= n - 2


def test_external_prediction_steers_the_search_windows():
    scene = Scene(TARGETS, depth_m=3.0, seed=17)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    tracker.update(scene.render((200, 200), k=0)[0], 0.0)
    frame, blobs = scene.render((260, 230), k=1)  # a jump a gyro would have predicted
    det = tracker.update(frame, 0.04, predicted_px=truth(blobs) + 1.5)
    assert det.all_found and not det.full_frame_search
    assert np.abs(det.centroids_px() - truth(blobs)).max() < 0.3
    with pytest.raises(VisionError, match="predicted_px"):
        tracker.update(frame, 0.08, predicted_px=np.zeros((3, 2)))


def test_random_poses_of_the_stand_in_camera_every_whole_disc_found_no_partial_one():
    renderer_mod = pytest.importorskip("sim.camera.renderer")
    from scipy.spatial.transform import Rotation

    from companion.config import CameraConfig

    camera = validate(CameraConfig, read_toml("configs/camera_default.toml")["camera"])
    renderer = renderer_mod.CameraRenderer(camera, TARGETS, np.random.default_rng(3), 2.0)
    rng = np.random.default_rng(5)
    whole, worst = 0, 0.0
    for _ in range(100):  # 0.8-12 m high, up to 3 m off the pattern, tilted up to 30 deg
        pos = (rng.uniform(-3, 3), rng.uniform(-3, 3), -rng.uniform(0.8, 12.0))
        roll, pitch, yaw = rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-180, 180)
        x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_quat()
        det = BlobTracker(TARGETS, width_px=W, height_px=H).update(
            renderer.render(pos, [w, x, y, z]))
        for proj, t in zip(renderer.last_projections, det.targets, strict=True):
            if proj.fully_visible:
                whole += 1
                assert t.found, f"{proj.name} at {pos}: {t.reason}"
                worst = max(worst, float(np.abs(np.array(t.centroid_px) - proj.centroid_px).max()))
            else:  # cut by the image border or out of view: never a (biased) detection
                assert not t.found, f"{proj.name} at {pos} is only partly in view"
    print(f"random poses: {whole} whole discs, worst centroid error {worst:.3f} px")
    assert whole > 250
    assert worst < 0.2


def test_gyro_prediction_keeps_windows_through_a_fast_rotation():
    renderer_mod = pytest.importorskip("sim.camera.renderer")
    from scipy.spatial.transform import Rotation

    from companion.config import CameraConfig
    from companion.core.camera_model import CameraModel
    from companion.vision.prediction import rotate_centroids_px

    camera_cfg = validate(CameraConfig, read_toml("configs/camera_default.toml")["camera"])
    camera = CameraModel.from_config(camera_cfg)
    renderer = renderer_mod.CameraRenderer(camera_cfg, TARGETS, np.random.default_rng(2), 2.0)
    pos = (0.3, -0.2, -10.0)

    def attitude(roll_deg: float) -> np.ndarray:
        return Rotation.from_euler("ZYX", [10.0, 2.0, roll_deg], degrees=True).as_matrix()

    def frame_at(R: np.ndarray) -> np.ndarray:
        w_x_y_z = np.roll(Rotation.from_matrix(R).as_quat(), 1)
        return renderer.render(pos, w_x_y_z)

    plain = BlobTracker(TARGETS, width_px=W, height_px=H)
    aided = BlobTracker(TARGETS, width_px=W, height_px=H)
    R0, R1 = attitude(0.0), attitude(6.0)  # 6 degrees in one frame (150 deg/s)
    first = frame_at(R0)
    start = plain.update(first, 0.0)
    aided.update(first, 0.0)
    frame = frame_at(R1)
    want = np.array([p.centroid_px for p in renderer.last_projections])
    predicted = rotate_centroids_px(camera, start.centroids_px(), R0, R1)
    assert np.abs(predicted - want).max() < 1.0  # rotation explains the motion
    assert plain.update(frame, 0.04).full_frame_search  # ~25 px jump: windows missed
    det = aided.update(frame, 0.04, predicted_px=predicted)
    assert det.all_found and not det.full_frame_search
    assert np.abs(det.centroids_px() - want).max() < 0.3
    nan_rows = rotate_centroids_px(camera, np.full((4, 2), np.nan), R0, R1)
    assert np.isnan(nan_rows).all()


# ------------------------------------------------------------------------ debug view, bench


def test_debug_view_draws_on_a_copy_and_records(tmp_path):
    scene = Scene(TARGETS, depth_m=3.0, seed=16, hidden={"yellow"})
    frame, _ = scene.render((320, 240))
    original = frame.copy()
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    det = tracker.update(frame)
    shown = draw_detections(frame, det, status="0.4 ms")
    assert shown.shape == frame.shape and shown.dtype == np.uint8
    assert np.array_equal(frame, original)  # the input is untouched
    assert np.count_nonzero(np.any(shown != frame, axis=2)) > 500
    path = tmp_path / "debug.avi"
    with DebugRecorder(path, 25.0, (W, H)) as rec:
        for k in range(5):
            f, _ = scene.render((320 + k, 240), k=k)
            rec.write(draw_detections(f, tracker.update(f)))
    cap = cv2.VideoCapture(str(path))
    count = 0
    while cap.read()[0]:
        count += 1
    cap.release()
    assert count == 5
    with pytest.raises(FrameError):
        DebugRecorder(tmp_path / "x.avi", 25.0, (W, H)).write(np.zeros((10, 10, 3), np.uint8))


def test_debug_view_live_snapshot_and_recording(tmp_path):
    import urllib.request

    from companion.vision.debug_view import DebugView

    scene = Scene(TARGETS, depth_m=3.0, seed=20)
    tracker = BlobTracker(TARGETS, width_px=W, height_px=H)
    path = tmp_path / "rec.avi"
    with DebugView(live_port=0, record_path=path, snapshot_every=10) as view:
        assert view.url.startswith("http://127.0.0.1:")
        for k in range(3):
            frame, _ = scene.render((320, 240), k=k)
            assert view.update(frame, tracker.update(frame), status=f"frame {k}")
        snapshot = view.url.replace("stream.mjpg", "snapshot.jpg")
        with urllib.request.urlopen(snapshot, timeout=5) as reply:
            jpeg = np.frombuffer(reply.read(), np.uint8)
        assert cv2.imdecode(jpeg, cv2.IMREAD_COLOR).shape == (H, W, 3)
    assert path.stat().st_size > 0
    # Unwatched and not recording: only the periodic snapshot is drawn.
    with DebugView(live_port=0, snapshot_every=10) as view:
        frame, _ = scene.render((320, 240))
        det = tracker.update(frame)
        drawn = [view.update(frame, det) for _ in range(20)]
        assert sum(drawn) == 2


def test_bench_vision_reports_both_resolutions():
    from companion.vision.bench import bench_vision

    figures = bench_vision(n_frames=8, repeats=1)
    print(figures)
    assert set(figures) == {"640x480", "1280x720"}
    for row in figures.values():
        for key in ("track_median_ms", "track_p99_ms", "acquire_median_ms", "acquire_p99_ms"):
            assert math.isfinite(row[key]) and row[key] > 0
