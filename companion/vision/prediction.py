"""Gyro-aided prediction of where the blobs will be in the next frame.

Between two frames 40 ms apart the vehicle barely translates, but it can rotate by several
degrees (100 deg/s is 4 deg a frame, ~17 px at fx = 250): far more than a constant-velocity
guess in pixels anticipates when the rotation rate changes. The attitude stream knows the
rotation, so the service can move the last centroids by it and hand the result to
`BlobTracker.update(..., predicted_px=...)`; the search windows then stay small. Pure function.
"""

from __future__ import annotations

import numpy as np

from companion.core.camera_model import CameraModel


def rotate_centroids_px(camera: CameraModel, centroids_px: np.ndarray,
                        R_prev_ned_body: np.ndarray, R_curr_ned_body: np.ndarray) -> np.ndarray:
    """The pixels where fixed world directions seen at `centroids_px` (n, 2) appear after the
    body rotates from R_prev to R_curr (body -> NED matrices), translation neglected.

    Rows that are NaN stay NaN, and so do directions that end up behind the camera.
    """
    px = np.asarray(centroids_px, dtype=np.float64).reshape(-1, 2)
    out = np.full_like(px, np.nan)
    valid = np.all(np.isfinite(px), axis=1)
    if not valid.any():
        return out
    R_prev = np.asarray(R_prev_ned_body, dtype=np.float64).reshape(3, 3)
    R_curr = np.asarray(R_curr_ned_body, dtype=np.float64).reshape(3, 3)
    rays_body = camera.pixels_to_rays_body(px[valid])
    # A world direction w: body_prev sees R_prev^T w, body_curr sees R_curr^T R_prev (that).
    moved_body = rays_body @ (R_curr.T @ R_prev).T
    moved_cam = moved_body @ camera.R_body_cam  # v_cam = R_body_cam^T v_body, row form
    in_front = moved_cam[:, 2] > 1e-6
    result = np.full((len(moved_cam), 2), np.nan)
    if in_front.any():
        result[in_front] = camera.project_cam(moved_cam[in_front])
    out[valid] = result
    return out
