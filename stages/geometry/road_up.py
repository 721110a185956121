"""The road's up direction under each camera of a survey track, for the stages that sweep or measure along it."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stages.geometry.msac import fit_plane


def road_up_vectors(rotations: list[np.ndarray], centres: np.ndarray, points: np.ndarray | None = None,
                    near: int = 400, max_tilt_deg: float = 45.0) -> np.ndarray:
    """Per camera, road 'up' in world coordinates.

    The prior is the image-up axis made orthogonal to the travel direction: a survey camera does not roll
    and moves along the road, so the road normal lies in its y-z plane, whatever the pitch. A hand-held
    camera rolls and swings: on a real walk over potholes the prior was up to 39 degrees off the road, and
    the dense sweep's road-parallel planes, kept within 8 degrees of it, matched nothing in those views.
    With `points` (the sparse cloud), each camera's up is the MSAC plane of the `near` points closest to its
    ground point below it, wherever that plane is within `max_tilt_deg` of the prior; then a running median
    along the track, so that one camera over a kerb or a car does not tilt its own.
    """
    ups = []
    for i, R in enumerate(rotations):
        a, b = centres[max(i - 1, 0)], centres[min(i + 1, len(centres) - 1)]
        travel = (b - a) / max(np.linalg.norm(b - a), 1e-12)
        up = -R[1]  # camera -y axis in world coordinates
        up = up - (up @ travel) * travel
        ups.append(up / np.linalg.norm(up))
    ups = np.array(ups)
    if points is None or len(points) < near:
        return ups
    tree = cKDTree(points)
    fitted = ups.copy()
    for i, (c, up) in enumerate(zip(centres, ups)):
        below = points[(c - points) @ up > 0]
        if len(below) < near:
            continue
        height = float(np.median((c - below) @ up))  # a first guess of the camera's height over the ground
        _, idx = tree.query(c - height * up, k=near)
        pts = points[idx]
        fit = fit_plane(pts, max_distance=0.02 * height, seed=0)
        n = fit.normal if fit.normal @ (c - pts.mean(0)) > 0 else -fit.normal
        if n @ up > np.cos(np.radians(max_tilt_deg)) and fit.inliers.sum() >= near // 4:
            fitted[i] = n
    k = min(5, len(fitted))
    smooth = np.array([np.median(fitted[max(0, i - k // 2):i + k // 2 + 1], axis=0) for i in range(len(fitted))])
    return smooth / np.linalg.norm(smooth, axis=1, keepdims=True)
