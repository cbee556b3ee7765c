"""Polygon geometry in pixels (pure): shoelace areas and centroids, convex clipping.

A single polygon is (n, 2); a stack of polygons with the same vertex count is (k, n, 2) and is
measured in one vectorised pass (the renderer's form).
"""

from __future__ import annotations

import numpy as np


def polygon_area_centroid(polygon: np.ndarray) -> tuple[float, np.ndarray | None]:
    """Unsigned area and area centroid of a simple polygon (n, 2) by the shoelace formula."""
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(poly) < 3:
        return 0.0, None
    # Shift to a local origin first: it keeps the cross products well conditioned.
    origin = poly.mean(axis=0)
    x, y = (poly - origin).T
    xn = np.concatenate((x[1:], x[:1]))
    yn = np.concatenate((y[1:], y[:1]))
    cross = x * yn - xn * y
    signed_area = 0.5 * cross.sum()
    if abs(signed_area) < 1e-12:
        return 0.0, None
    cx = ((x + xn) * cross).sum() / (6.0 * signed_area)
    cy = ((y + yn) * cross).sum() / (6.0 * signed_area)
    return abs(float(signed_area)), origin + np.array([cx, cy])


def clip_half_plane(poly: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman step: keep the part of a closed polygon where `values` >= 0.

    `values` is the signed distance of each vertex; crossings are interpolated linearly, which
    is exact for a plane and close enough for the field cone (clipped edges lie outside the
    image anyway).
    """
    if len(poly) == 0:
        return poly
    inside = values >= 0.0
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        a, b = poly[i], poly[j]
        fa, fb = values[i], values[j]
        if inside[i]:
            out.append(a)
        if inside[i] != inside[j]:
            t = fa / (fa - fb)
            out.append(a + t * (b - a))
    return np.array(out, dtype=np.float64).reshape(-1, poly.shape[1])


def clip_polygon_to_rect(
    polygon: np.ndarray, x_min: float, y_min: float, x_max: float, y_max: float
) -> np.ndarray:
    """The part of a polygon (n, 2) inside an axis-aligned rectangle (a convex clip)."""
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(poly) == 0:
        return poly
    inside_all = (
        (poly[:, 0] >= x_min).all()
        and (poly[:, 0] <= x_max).all()
        and (poly[:, 1] >= y_min).all()
        and (poly[:, 1] <= y_max).all()
    )
    if inside_all:
        return poly
    for axis, bound, sign in ((0, x_min, 1.0), (0, x_max, -1.0), (1, y_min, 1.0), (1, y_max, -1.0)):
        poly = clip_half_plane(poly, sign * (poly[:, axis] - bound))
        if len(poly) == 0:
            break
    return poly


def _shoelace_terms(polys: np.ndarray):
    """Per-vertex shoelace terms of polygons stacked as (k, n, 2): (p, q, cross, twice the
    signed areas as k floats), p the vertices about each first vertex (local origins keep
    the cross products well conditioned), q the next vertices."""
    p = polys - polys[:, :1]
    q = np.concatenate((p[:, 1:], p[:, :1]), axis=1)
    # p_x q_y - q_x p_y, as (p_x q_y, p_y q_x) in one product (IEEE products commute)
    pq = p * q[..., ::-1]
    cross = pq[..., 0] - pq[..., 1]
    return p, q, cross, cross.sum(axis=1).tolist()


def batched_areas(polys: np.ndarray) -> list[float]:
    """The areas `batched_area_centroid` gives, without the centroids."""
    return [0.0 if abs(twice) < 2e-12 else 0.5 * abs(twice)
            for twice in _shoelace_terms(polys)[3]]


def batched_area_centroid(polys: np.ndarray) -> tuple[list[float], list[tuple[float, float]]]:
    """Shoelace areas and area centroids of polygons stacked as (k, n, 2), as k floats and k
    (x, y) pairs (a degenerate polygon: area 0, centroid its first vertex). The sums are
    vectorised; the few per-polygon numbers are plain floats."""
    p, q, cross, twice_signed = _shoelace_terms(polys)
    # first moments: sum over the vertices of (p + q) * cross, both coordinates in one call
    moments = np.matmul(cross[:, None, :], p + q).reshape(-1, 2).tolist()
    areas: list[float] = []
    centroids: list[tuple[float, float]] = []
    for twice, (mx, my), (ox, oy) in zip(twice_signed, moments, polys[:, 0].tolist(),
                                         strict=True):
        if abs(twice) < 2e-12:
            areas.append(0.0)
            centroids.append((ox, oy))
        else:
            areas.append(0.5 * abs(twice))
            centroids.append((ox + mx / (3.0 * twice), oy + my / (3.0 * twice)))
    return areas, centroids
