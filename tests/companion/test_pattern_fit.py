"""Which blobs are the pattern (companion/vision/pattern_fit.py): the layout's plane map
explains the true discs from every view the sweep flies, and not a look-alike."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate
from companion.core.camera_model import CameraModel
from companion.core.disc_projection import project_targets
from companion.vision.pattern_fit import (
    AFFINE_TOLERANCE,
    PAIR_SCALE_TOLERANCE,
    PAIR_SHAPE_MARGIN,
    Candidate,
    assignment_residual,
    best_assignment,
)

LAYOUT = {"red": (0.25, 0.0), "green": (0.0, 0.25), "blue": (-0.25, 0.0), "yellow": (0.0, -0.25)}


def _image(scale: float, angle: float, shift: tuple[float, float], shear: float = 0.0):
    c, s = math.cos(angle), math.sin(angle)
    A = scale * np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0 - shear]])
    return {n: tuple(A @ np.asarray(p) + shift) for n, p in LAYOUT.items()}


views = st.tuples(st.floats(100, 2000), st.floats(-math.pi, math.pi),
                  st.tuples(st.floats(0, 640), st.floats(0, 480)), st.floats(-0.3, 0.3))


@settings(max_examples=60, deadline=None)
@given(views, st.floats(2.0, 8.0), st.floats(-math.pi, math.pi))
def test_a_look_alike_away_from_the_pattern_is_never_taken(view, distance, bearing):
    """Any affine view of the layout; a look-alike of one colour `distance` pattern radii
    from the centre and at least one from every target (the distractor of a real floor: a
    blob of the same colour and size, outside the pattern)."""
    scale, angle, shift, shear = view
    image = _image(scale, angle, shift, shear)
    c, s = math.cos(angle), math.sin(angle)
    away = np.asarray(shift) + scale * 0.25 * distance * np.array([c * math.cos(bearing) -
                                                                    s * math.sin(bearing),
                                                                    s * math.cos(bearing) +
                                                                    c * math.sin(bearing)])
    if min(math.dist(away, p) for p in image.values()) < scale * 0.25:
        return  # within a pattern radius of a target: not "away from the pattern"
    # the look-alike listed first and with the better size: only the geometry can tell
    cands = {"red": [Candidate(*away, 0.0), Candidate(*image["red"], 0.3)],
             **{n: [Candidate(*image[n])] for n in ("green", "blue", "yellow")}}
    fit = best_assignment(LAYOUT, cands)
    assert fit.picks == {"red": 1, "green": 0, "blue": 0, "yellow": 0}
    # with the others already tracked, and the true disc out of sight: nothing is taken
    fixed = {n: Candidate(*image[n]) for n in ("green", "blue", "yellow")}
    assert best_assignment(LAYOUT, {"red": [Candidate(*away)]}, fixed).picks == {}


def test_the_plane_map_explains_the_true_discs_from_the_sweeps_views():
    """The default fisheye, from 0.8-4.5 m high and up to 3.5 m off the pattern, tilted up to
    20 degrees: the affine residual of the true centroids stays a third of the tolerance."""
    camera = CameraModel.from_config(
        validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"]))
    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    floor = targets.points_inertial()[:, :2]
    extent = float(np.max(np.linalg.norm(floor[:, None] - floor[None, :], axis=2)))
    worst, views_seen = 0.0, 0
    for height in (0.8, 1.5, 3.0, 4.5):
        for offset in (0.0, 1.0, 2.0, 3.5):
            for tilt_deg in (-20.0, 0.0, 20.0):
                t = math.radians(tilt_deg)
                R = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)],
                              [0, math.sin(t), math.cos(t)]])
                discs = project_targets(camera, targets, np.array([offset, 0.3 * offset,
                                                                   -height]), R)
                if not all(d.fully_visible for d in discs):
                    continue
                views_seen += 1
                image = np.array([d.centroid_px for d in discs])
                worst = max(worst, assignment_residual(floor, image, extent))
    assert views_seen >= 20
    assert worst * AFFINE_TOLERANCE < 0.02, worst  # the model's own error, well inside


def test_a_collapsed_fit_is_refused():
    floor = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    assert assignment_residual(floor, np.zeros((3, 2)), 1.0) == math.inf


@given(st.floats(20, 2000), st.floats(0.2, 5.0), st.floats(-math.pi, math.pi),
       st.one_of(st.none(), st.floats(1.0, 4.0)))
def test_two_points_are_judged_by_the_scales_their_shapes_give(scale, stretch, angle, aspect):
    """Two discs 0.35 m apart whose sizes say `scale` px/m (and their shapes `aspect`); the
    image distance is `stretch` times what that scale implies: accepted within the range of
    scales the shapes allow, refused beyond it."""
    floor = np.array([[0.25, 0.0], [0.0, 0.25]])
    d = math.dist(floor[0], floor[1]) * scale * stretch
    image = np.array([[100.0, 100.0], [100.0 + d * math.cos(angle), 100.0 + d * math.sin(angle)]])
    a, b = (Candidate.of_blob(*p, scale * 0.06, aspect, 0.06) for p in image)
    residual = assignment_residual(floor, image, 0.5,
                                   np.array([[a.scale_lo, a.scale_hi], [b.scale_lo, b.scale_hi]]))
    spread = PAIR_SCALE_TOLERANCE if aspect is None else math.sqrt(aspect) * PAIR_SHAPE_MARGIN
    if abs(abs(math.log(stretch)) - math.log(spread)) > 1e-9:
        assert (residual <= 1.0) == (1 / spread < stretch < spread)
    # without sizes, two points are not judged
    assert assignment_residual(floor, image, 0.5) == 0.0


def test_the_tracker_takes_no_pair_of_look_alikes_and_no_look_alike_beside_the_pattern():
    """A red blob and a strip of yellow tape, both larger than the targets, with the discs out
    of sight (too small to see from 10 m): two blobs of the targets' colours fit any
    similarity, so nothing is taken. With the pattern in view beside a larger red blob, the
    pattern's red disc is taken, never the blob."""
    from companion.vision.synthetic import SyntheticBlob, pattern_blobs, render_frame
    from companion.vision.tracker import BlobTracker

    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    red, yellow = (tuple(b.rgb) for b in targets.blobs if b.name in ("red", "yellow"))
    look_alikes = [SyntheticBlob(200.0, 300.0, red, 9.0), SyntheticBlob(260.0, 330.0, yellow, 8.0)]
    tracker = BlobTracker(targets, width_px=640, height_px=480)
    for k in range(5):
        detections = tracker.update(render_frame(640, 480, look_alikes, seed=k), 0.04 * k)
        assert detections.n_found == 0, detections.summary()
    assert "too few targets in view" in detections.targets[0].reason

    pattern = pattern_blobs(targets, (420.0, 240.0), 240.0)
    tracker.reset()
    for k in range(5):
        detections = tracker.update(render_frame(640, 480, pattern + look_alikes[:1], seed=k),
                                    0.04 * k)
        assert detections.all_found, detections.summary()
        truth = {b.rgb: (b.x_px, b.y_px) for b in pattern}
        for d in detections.targets:
            colour = tuple(next(b.rgb for b in targets.blobs if b.name == d.name))
            assert math.dist((d.x_px, d.y_px), truth[colour]) < 1.0, d
