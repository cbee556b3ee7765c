"""The stand-in's own outline geometry (sim/camera/disc_outlines.py) against closed forms:
shoelace areas and centroids, half-space and image clipping, and a disc seen face-on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import CameraConfig
from sim.camera.disc_outlines import (
    DiscOutlines,
    area_and_centroid,
    clip_to_half_space,
    clip_to_image,
)
from sim.camera.lens import Lens, LensError

coord = st.floats(-500, 500)


@given(x0=coord, y0=coord, w=st.floats(0.1, 300), h=st.floats(0.1, 300))
def test_a_rectangles_area_and_centroid(x0, y0, w, h):
    rect = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])
    for poly in (rect, rect[::-1]):  # either orientation
        area, centroid = area_and_centroid(poly)
        assert area == pytest.approx(w * h, rel=1e-9)
        assert centroid == pytest.approx([x0 + w / 2, y0 + h / 2], abs=1e-9 * (1 + abs(x0) + abs(y0)))


def test_a_triangles_centroid_is_the_mean_of_its_corners():
    tri = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 3.0]])
    area, centroid = area_and_centroid(tri)
    assert area == pytest.approx(9.0) and centroid == pytest.approx([2.0, 1.0])
    assert area_and_centroid(tri[:2]) == (0.0, None)  # not a polygon


@given(cut=st.floats(-0.99, 0.99))
def test_clipping_a_square_by_a_line_leaves_the_exact_rectangle(cut):
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    kept = clip_to_half_space(square, square[:, 0] - cut)  # keep x >= cut
    area, centroid = area_and_centroid(kept)
    assert area == pytest.approx(2.0 * (1.0 - cut))
    assert centroid == pytest.approx([(1.0 + cut) / 2, 0.0], abs=1e-12)
    assert len(clip_to_half_space(square, square[:, 0] + 5.0)) == 4  # wholly kept
    assert len(clip_to_half_space(square, square[:, 0] - 5.0)) == 0  # wholly cut


def test_clipping_to_the_image_keeps_the_part_inside():
    circle = 50.0 * np.column_stack([np.cos(np.linspace(0, 2 * math.pi, 400, endpoint=False)),
                                     np.sin(np.linspace(0, 2 * math.pi, 400, endpoint=False))])
    half = clip_to_image(circle, (0.0, -100.0, 100.0, 100.0))  # the right half
    area, centroid = area_and_centroid(half)
    full, _ = area_and_centroid(circle)
    assert area == pytest.approx(full / 2, rel=1e-9)
    # a half disc's centroid is 4 r / (3 pi) from the cut (polygon: 400 vertices, 1e-4)
    assert centroid == pytest.approx([4 * 50.0 / (3 * math.pi), 0.0], abs=1e-2)


def test_a_disc_straight_below_a_pinhole_is_a_circle_of_f_r_over_d():
    lens = Lens(CameraConfig(model="pinhole", fx_px=300.0, fy_px=300.0))
    discs = DiscOutlines(lens, [[0.0, 0.0, 0.0]], [0.1], ["d"], tol_px=0.01)
    (view,) = discs.project([0.0, 0.0, -2.0], np.eye(3))
    radius_px = 300.0 * 0.1 / 2.0
    assert view.fully_visible
    assert view.area_px == pytest.approx(math.pi * radius_px ** 2, rel=1e-3)
    assert view.centroid_px == pytest.approx([319.5, 239.5], abs=1e-9)  # the principal point
    with pytest.raises(LensError, match="not finite"):
        discs.project([0.0, math.nan, -2.0], np.eye(3))
    with pytest.raises(LensError, match="spherical"):
        Lens(CameraConfig(model="sphere"))
