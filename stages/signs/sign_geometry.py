"""Sign box geometry shared by the sign stages: corners, projection, back-projection, box tables.

Boxes follow storage/kitti.py: centre (x, y, z) in the rectified reference camera frame, size
(w, h, t), yaw about the camera y-axis. Pixel coordinates are continuous with pixel centres at
integers, so a mask pixel i covers [i - 0.5, i + 0.5].
"""

from __future__ import annotations

import numpy as np

from storage.kitti import StereoCalib

BOX_KEYS = ("x", "y", "z", "w", "h", "t", "yaw")
STEPS = ("init", "rln", "refined")
# Width / height of the sign shapes with a fixed aspect (rectangles vary): an upright sign turned by
# yaw foreshortens only its width, so its outline's aspect tells how far it is turned.
SHAPE_ASPECT = {"circle": 1.0, "octagon": 1.0, "diamond": 1.0, "triangle": 2 / np.sqrt(3)}


def shape_outline(shape: str, n_circle: int = 256) -> np.ndarray:
    """Boundary of a sign shape in normalised plate coordinates (k, 2), a right and b up in [-1, 1]."""
    if shape == "rectangle":
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    if shape == "diamond":
        return np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float)
    if shape == "triangle":
        return np.array([[-1, -1], [1, -1], [0, 1]], float)
    if shape == "octagon":
        k = np.sqrt(2) - 1
        return np.array([[-k, -1], [k, -1], [1, -k], [1, k], [k, 1], [-k, 1], [-1, k], [-1, -k]], float)
    ang = np.linspace(0, 2 * np.pi, n_circle, endpoint=False)
    return np.stack([np.cos(ang), np.sin(ang)], -1)


def polygon_shape(poly: np.ndarray, box) -> str:
    """The sign shape a mask's convex outline polygon (k, 2) suggests: "triangle" (3 vertices), "diamond"
    (4 near the middles of its box's sides), "rectangle" (4 near the corners), "circle" (5 or more:
    circles and octagons share the aspect), "" when unclear."""
    poly = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    u1, v1, u2, v2 = box
    if len(poly) == 3:
        return "triangle"
    if len(poly) >= 5:
        return "circle"
    if len(poly) != 4 or u2 - u1 <= 0 or v2 - v1 <= 0:
        return ""
    a = (poly[:, 0] - (u1 + u2) / 2) / (u2 - u1) * 2  # box-normalised, corners at (+-1, +-1)
    b = (poly[:, 1] - (v1 + v2) / 2) / (v2 - v1) * 2
    corner = np.mean(np.minimum(np.abs(np.abs(a) - 1), 1) + np.minimum(np.abs(np.abs(b) - 1), 1))
    return "rectangle" if corner < 0.5 else "diamond" if corner > 0.8 else ""


def sign_shape(cls: str, poly: np.ndarray | None, box) -> str:
    """A sign's shape from the detector's class where it names one, checked against the mask outline
    (a class whose aspect family the outline contradicts gives ""); from the outline alone otherwise."""
    seen = polygon_shape(poly, box) if poly is not None and len(poly) else ""
    if cls not in SHAPE_ASPECT and cls != "rectangle":
        return seen
    if seen and (seen in SHAPE_ASPECT) != (cls in SHAPE_ASPECT):
        return ""
    return cls


def outline_aspect(P: np.ndarray, centre: np.ndarray, yaw, shape: str, height: float) -> np.ndarray:
    """Width / height of the 2D extent of an upright sign outline of the given shape and height centred
    at `centre`, for each yaw (perspective and the sign's bearing included)."""
    ax, ay, _ = box_axes(np.atleast_1d(yaw))
    o = shape_outline(shape, 64)
    pts = (centre + o[:, None, :1] * ax[None] * SHAPE_ASPECT[shape] * height / 2
           - o[:, None, 1:] * ay[None] * height / 2)  # (k, n_yaw, 3); plate up is -y
    uv = project(P, pts)
    return np.ptp(uv[..., 0], axis=0) / np.maximum(np.ptp(uv[..., 1], axis=0), 1e-9)


def box_axes(yaw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit axes (width, height, normal) of boxes with the given yaw, each (..., 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s, zero, one = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw), np.ones_like(yaw)
    return (np.stack([c, zero, -s], -1), np.stack([zero, one, zero], -1), np.stack([s, zero, c], -1))


def box_corners(box: np.ndarray) -> np.ndarray:
    """(..., 7) boxes [x y z w h t yaw] -> (..., 8, 3) corners in the reference camera frame."""
    box = np.asarray(box, dtype=np.float64)
    ax, ay, an = box_axes(box[..., 6])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) / 2
    half = signs * box[..., None, 3:6]
    return (box[..., None, :3] + half[..., 0:1] * ax[..., None, :] + half[..., 1:2] * ay[..., None, :]
            + half[..., 2:3] * an[..., None, :])


def project(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Points (..., 3) in the reference frame -> pixels (..., 2) with a 3x4 projection matrix."""
    h = xyz @ P[:, :3].T + P[:, 3]
    return h[..., :2] / h[..., 2:3]


def reproject_box(P: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The 2D box (..., 4) [u1 v1 u2 v2] that encloses the projected corners of a 3D box."""
    uv = project(P, box_corners(box))
    return np.concatenate([uv.min(-2), uv.max(-2)], -1)


def backproject(calib: StereoCalib, u, v, z) -> np.ndarray:
    """Pixels of the left colour camera at depth z -> points (..., 3) in the reference frame."""
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    cam2 = np.stack([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z], -1)
    return cam2 - calib.t2


def box_from_2d(calib: StereoCalib, uv_box, z: float, thickness: float) -> np.ndarray:
    """A fronto-parallel 3D box whose face spans the 2D box at depth z (pinhole back-projection of its corners)."""
    u1, v1, u2, v2 = uv_box
    c1, c2 = backproject(calib, np.array([u1, u2]), np.array([v1, v2]), np.array([z, z]))
    centre = (c1 + c2) / 2
    return np.array([*centre, c2[0] - c1[0], c2[1] - c1[1], thickness, 0.0])


def box_columns(prefix: str, boxes: np.ndarray, P: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Table columns `<prefix>x .. <prefix>yaw`, corners and (with P) the reprojected 2D box."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    cols = {f"{prefix}{k}": boxes[:, i] for i, k in enumerate(BOX_KEYS)}
    corners = box_corners(boxes)
    for i in range(8):
        for j, a in enumerate("xyz"):
            cols[f"{prefix}c{i}_{a}"] = corners[:, i, j]
    if P is not None:
        rb = reproject_box(P, boxes) if len(boxes) else np.zeros((0, 4))
        for j, k in enumerate(("ru1", "rv1", "ru2", "rv2")):
            cols[f"{prefix}{k}"] = rb[:, j]
    return cols


def boxes_of(rows: list[dict], prefix: str = "") -> np.ndarray:
    return np.array([[r[f"{prefix}{k}"] for k in BOX_KEYS] for r in rows], dtype=np.float64).reshape(-1, 7)


def wrap_angle(a):
    """Angles to (-pi/2, pi/2]: a plane's normal and its opposite give the same sign yaw."""
    return (np.asarray(a) + np.pi / 2) % np.pi - np.pi / 2
