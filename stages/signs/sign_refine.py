"""Geometric refinement of each sign's 3D box from the sign's own points.

The points (stereo inside the mask, or LiDAR inside the 2D box) get a robust plane: RANSAC keeps
off the pole and the background, then PCA on the inliers gives the plane from its two largest
eigenvectors and the normal from the smallest. Stereo points are fitted as (u, v, disparity): a
3D plane is a plane there too, and disparity noise is the same at every pixel while depth noise
grows with z squared, so the fit is far better conditioned; the plane then maps back to 3D. The
angle between the normal and the camera's optical axis (theta = arccos |n.z|)
and the normal's direction set the box's yaw; the box is then centred on the plane where the ray
through the previous step's 2D box centre meets it, and shrunk to the sign's extent: sized and
slid within the plane until its reprojection spans that 2D box.

Stereo yaw comes from an upright plane instead (`upright_stereo`): signs stand upright, and an
upright plane's disparity is linear in u alone, so a robust line d(u) gives the yaw without the
vertical tilt a free plane picks up from disparity noise (the free PCA plane still gives the centre,
and stays the whole method for LiDAR). Disparity changes little across a far sign, so this yaw is
weak beyond ~15 m; the shape cue helps there: circles, octagons, diamonds and equilateral triangles
have a known aspect, and an upright sign turned by yaw foreshortens only its width (|yaw| about
arccos(aspect seen / aspect true), relative to the sign's bearing). The shape comes from the
detector's class checked against the mask's outline polygon (or from the outline alone). The two
cues are combined on a grid of yaws by their uncertainties: the mask's aspect (its edge precision)
against the projected outline gives two mirror-image solutions, the stereo slope (least-squares
error, floored by correlated disparity error across the sign) picks the side, and carries the
estimate alone for rectangles and near-frontal signs, where the aspect says little.

SGBM's disparities are integer-ish and noisy at the 0.1-0.3 px level, while a sign turned 25 deg at
20-30 m changes its disparity by about 0.2 px across its width. So the slope is refined on the image
pair itself (`photometric`): the disparity line d = a u + c that best matches the right image to the
left inside the mask (stereo_depth.fit_disparity_plane, all the plate's pixels at once), combined
with SGBM's slope by their variances. A rectangle's top and bottom edges add a monocular cue: an upright
plate's horizontal edges point at their vanishing point on the horizon, cx - fx cot(yaw), so each edge's
image slope, measured to sub-pixel rows per column, gives the yaw (`edge_yaw`, `bottom_edge`; an edge
slope no yaw within `max_abs_yaw_deg` can give is taken for a mask that missed the plate's edge and left
out, and of two edges at odds with each other and the stereo slope, the one the others disagree with
most, `consistent_edges`). The edges' error is about 0.15 px across the plate (`edge_px`).

Far-range guard: the combined cost's 1-sigma span (the yaws within 1 of its minimum) is the yaw's
own uncertainty; wider than `guard_sigma_deg`, or an implausible yaw, and the box keeps yaw 0
(facing along the road, as signs are set up for the traffic) instead of a fit that cannot tell.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.signs.sign_geometry import (
    SHAPE_ASPECT,
    STEPS,
    backproject,
    box_columns,
    boxes_of,
    outline_aspect,
    project,
    reproject_box,
    sign_shape,
)
from stages.signs.sign_mask import load_masks, load_polygons
from stages.signs.sign_project import mask_depths
from stages.signs.stereo_depth import fit_disparity_plane, load_depth
from storage.kitti import KittiStereo, StereoCalib
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table


@dataclass(frozen=True)
class SignRefineParams:
    source: str = "stereo"  # stereo | lidar
    ransac_iters: int = 200
    lidar_inlier_m: float = 0.05  # LiDAR plane inlier threshold
    stereo_inlier_px: float = 0.5  # stereo plane inlier threshold in disparity
    min_points: int = 8
    max_abs_yaw_deg: float = 50.0  # planes turned further than this from the camera are not trusted
    upright_stereo: bool = True  # stereo yaw from an upright plane (disparity linear in u), not the free plane
    shape_yaw: bool = True  # stereo: combine the plane's yaw with the outline's aspect (known shapes)
    mask_edge_px: float = 0.3  # precision of each edge of the mask's tight box (aspect uncertainty)
    aspect_rel_floor: float = 0.005  # ... plus this fraction of the aspect (mask and shape biases)
    stereo_slope_px: float = 0.2  # error of the disparity difference across a sign (correlated errors)
    edge_yaw: bool = True  # stereo: a rectangle's top edge slope (its vanishing point) as a yaw cue
    edge_px: float = 0.15  # error of an edge's height difference across the sign (median 0.14 px on generated scenes)
    bottom_edge: bool = True  # the bottom edge's slope as a second such cue
    edge_outlier_sigma: float = 3.0  # cues this many sigmas apart (best cost above its square) drop an edge
    guard_sigma_deg: float = 15.0  # stereo: a yaw less certain than this (1 sigma) falls back to 0
    photometric: bool = True  # stereo: refine the disparity plane on the image pair inside the mask
    photo_blur_px: float = 0.8
    photo_slope_px: float = 0.1  # error of the photometric disparity difference across a sign (render/optics bias)
    seed: int = 0


def sign_plane(points: np.ndarray, threshold: float, iters: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A sign's plane: the largest RANSAC inlier set, refit by PCA.

    Returns (centroid, unit normal, inlier mask), or None for degenerate point sets. Unlike
    `stages.geometry.msac.fit_plane` (MSAC cost, a `PlaneFit` result) it counts inliers and returns
    the centroid that the sign's box is placed from.
    """
    n = len(points)
    best = None
    for _ in range(iters):
        a, b, c = points[rng.choice(n, 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        inl = np.abs((points - a) @ (normal / norm)) <= threshold
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 3:
        return None
    centroid = points[best].mean(0)
    _, s, vt = np.linalg.svd(points[best] - centroid, full_matrices=False)
    if len(s) < 3 or s[1] < 1e-6 * max(s[0], 1e-12):
        return None
    normal = vt[2]
    inl = np.abs((points - centroid) @ normal) <= threshold
    return centroid, normal * (1 if normal[2] >= 0 else -1), inl


def ray_plane(calib: StereoCalib, u, v, centroid: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Where the left camera's rays through pixels (u, v) meet the plane, in the reference frame."""
    origin = backproject(calib, 0.0 * np.asarray(u), 0.0 * np.asarray(v), 0.0 * np.asarray(u))  # camera centre
    through = backproject(calib, u, v, np.ones_like(np.asarray(u, float)))
    d = through - origin
    t = ((centroid - origin) @ normal) / (d @ normal)
    return origin + t[..., None] * d


def uvd_plane_to_3d(calib: StereoCalib, centroid: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A plane fitted in (u, v, disparity) as a point and unit normal in the reference frame."""
    a, b = -normal[0] / normal[2], -normal[1] / normal[2]  # d = a u + b v + c
    c = centroid[2] - a * centroid[0] - b * centroid[1]
    n3 = np.array([a * calib.fx, b * calib.fy, a * calib.cx + b * calib.cy + c])
    n3 /= np.linalg.norm(n3)
    point = backproject(calib, centroid[0], centroid[1], calib.fx * calib.baseline / centroid[2])
    return point, n3 * (1 if n3[2] >= 0 else -1)


def upright_uvd_fit(points: np.ndarray, threshold: float, iters: int, rng: np.random.Generator,
                    slope_px: float = 0.0) -> tuple[float, float, float, float, float, np.ndarray] | None:
    """An upright plane through stereo (u, v, disparity) points: (uc, vc, disparity there, slope dd/du,
    its standard error, inlier mask), or None.

    An upright plane's disparity is linear in u alone (n_x X + n_z Z = k gives d = a u + c), so the fit
    is a robust line d(u): RANSAC over pairs, then least squares on the inliers, whose slope error
    gives the yaw's. A free 3D plane also fits the disparity's noise along v, which tilts it. Disparity
    errors are correlated over the matching block, so the slope's error is at least `slope_px` (the
    error of the disparity difference across the sign) over the sign's width in pixels.
    """
    u, v, d = points[:, 0], points[:, 1], points[:, 2]
    if len(points) < 3 or np.ptp(u) < 2:
        return None
    best = None
    for _ in range(iters):
        i, j = rng.choice(len(points), 2, replace=False)
        if abs(u[j] - u[i]) < 1:
            continue
        a = (d[j] - d[i]) / (u[j] - u[i])
        inl = np.abs(d - d[i] - a * (u - u[i])) <= threshold
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 3 or np.ptp(u[best]) < 2:
        return None
    uc, vc = u[best].mean(), v[best].mean()
    A = np.column_stack([u[best] - uc, np.ones(int(best.sum()))])
    (a, dc), *_ = np.linalg.lstsq(A, d[best], rcond=None)
    res = d[best] - A @ np.array([a, dc])
    sigma_a = float(np.hypot(np.sqrt((res @ res) / max(len(res) - 2, 1) / max(((u[best] - uc) ** 2).sum(), 1e-9)),
                             slope_px / np.ptp(u[best])))
    return float(uc), float(vc), float(dc), float(a), sigma_a, best


def upright_yaw(calib: StereoCalib, uc: float, vc: float, dc: float, slope: float, sigma_slope: float
                ) -> tuple[np.ndarray, float, float]:
    """The upright plane with disparity dc at pixel (uc, vc) and slope dd/du: (its point there in the
    reference frame, yaw, the yaw's standard error from the slope's)."""
    yaws = []
    for a in (slope, slope - sigma_slope, slope + sigma_slope):
        n = np.array([-a, 0.0, 1.0])
        point, n3 = uvd_plane_to_3d(calib, np.array([uc, vc, dc]), n / np.linalg.norm(n))
        yaws.append(float(np.arctan2(n3[0], n3[2])))
    return backproject(calib, uc, vc, calib.fx * calib.baseline / dc), yaws[0], abs(yaws[2] - yaws[1]) / 2


def top_edge(img: np.ndarray, mask: np.ndarray, origin: tuple[int, int], floor_px: float, trim: float = 0.15
             ) -> tuple[float, float, float, float] | None:
    """The top silhouette edge of a plate as an image line: (slope dv/du, u and v of a point on it, the
    slope's standard error), or None.

    Per column (the outer `trim` of the width left out: corners), the edge row is found to sub-pixel
    precision from the coverage of the two boundary rows, between the background two rows above the
    mask's top and the plate one row inside; a robust line through those rows. The error is floored by
    `floor_px` over the width (the rows' errors are not independent)."""
    x0, y0 = origin
    cols = np.flatnonzero(mask.any(0))
    if len(cols) < 6:
        return None
    lo, hi = cols.min() + trim * np.ptp(cols), cols.max() - trim * np.ptp(cols)
    im = img.astype(np.float64)
    pts = []
    for c in cols[(cols >= lo) & (cols <= hi)]:
        top = int(np.argmax(mask[:, c])) + y0
        u = c + x0
        if top - 2 < 0 or top + 1 >= im.shape[0]:
            continue
        out, inside = im[top - 2, u], im[top + 1, u]
        step = inside - out
        n2 = float(step @ step)
        if n2 < 400:  # no contrast between plate and background here
            continue
        cover = [float(np.clip((im[v, u] - out) @ step / n2, 0, 1)) for v in (top - 1, top)]
        pts.append((u, top - 1.5 + (1 - cover[0]) + (1 - cover[1])))
    if len(pts) < 5:
        return None
    pts = np.array(pts)
    um = pts[:, 0].mean()
    A = np.column_stack([pts[:, 0] - um, np.ones(len(pts))])
    w = np.ones(len(pts))
    for _ in range(5):  # Huber-reweighted least squares
        sol = np.linalg.lstsq(A * w[:, None], pts[:, 1] * w, rcond=None)[0]
        r = pts[:, 1] - A @ sol
        k = 1.5 * (1.4826 * np.median(np.abs(r)) + 0.02)
        w = np.sqrt(np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-9)))
    sigma = np.sqrt((w * r) @ (w * r) / max(len(pts) - 2, 1) / ((w * A[:, 0]) @ (w * A[:, 0])))
    return float(sol[0]), float(um), float(sol[1]), float(np.hypot(sigma, floor_px / np.ptp(pts[:, 0])))


def plate_edges(img: np.ndarray, mask: np.ndarray, origin: tuple[int, int], floor_px: float, bottom: bool
                ) -> list[tuple[float, float, float, float]]:
    """The plate's top edge and, with `bottom`, its bottom edge (`top_edge` on the image turned upside
    down), each an image line (slope, u, v, slope error) in the image's own rows.

    Both horizontal edges point at the same vanishing point, but from different heights above the
    horizon, so the bottom edge is a second, independent measure of the yaw (the pole below the plate
    is a different colour, so the edge keeps its contrast there)."""
    edges = [top_edge(img, mask, origin, floor_px)]
    if bottom:
        flipped = top_edge(img[::-1], mask[::-1], (origin[0], img.shape[0] - origin[1] - mask.shape[0]), floor_px)
        edges.append(None if flipped is None else
                     (-flipped[0], flipped[1], img.shape[0] - 1 - flipped[2], flipped[3]))
    return [e for e in edges if e is not None]


def upright_slope(calib: StereoCalib, centre: np.ndarray, yaw) -> np.ndarray:
    """Disparity slope dd/du of an upright plane through `centre` (reference frame) at each yaw."""
    x, _, z = np.asarray(centre, dtype=np.float64) + calib.t2
    yaw = np.asarray(yaw, dtype=np.float64)
    return calib.baseline * np.sin(yaw) / (x * np.sin(yaw) + z * np.cos(yaw))


def combine_yaw(calib: StereoCalib, box2d, centre: np.ndarray, shape: str, yaw_plane: float, sigma_plane: float,
                p: SignRefineParams, slope: tuple[float, float] | None = None,
                edges: list[tuple[float, float, float, float]] = ()) -> tuple[float, float, float]:
    """The yaw that best agrees with the outline's aspect (the tight 2D box `box2d`, a sign of `shape`
    at `centre`; None or a shape of unknown aspect leaves this cue out), the plane's yaw and a rectangle's
    horizontal `edges` (each slope, point u, v, slope error), each weighted by its uncertainty: (yaw, the aspect-only
    |yaw| relative to the frontal pose or nan where the aspect is uninformative, the yaw's 1-sigma
    half-width), radians.

    The half-width is that of the yaws whose cost is within 1 of the best (a chi-square of one degree of
    freedom): wide where the cues are weak, and spanning both mirror solutions when only the aspect
    speaks; that is what the far-range guard reads."""
    grid = np.radians(np.arange(-75.0, 75.01, 0.25))
    if slope is not None:  # the stereo term where its error is Gaussian: in disparity slope, not yaw
        cost = ((upright_slope(calib, centre, grid) - slope[0]) / slope[1]) ** 2
    else:
        cost = ((grid - yaw_plane) / sigma_plane) ** 2
    edge_terms = []
    for s, um, vm, sigma_s in edges:  # a horizontal plate edge (slope s through (um, vm)) points at its vanishing point
        sn, cs = np.sin(grid), np.cos(grid)
        model = (vm - calib.cy) * sn / ((um - calib.cx) * sn + calib.fx * cs)
        plausible = model[np.abs(grid) <= np.radians(p.max_abs_yaw_deg)]
        if plausible.min() - 2 * sigma_s <= s <= plausible.max() + 2 * sigma_s:  # else not the plate's edge
            edge_terms.append(((model - s) / sigma_s) ** 2)
    cost = cost + consistent_edges(cost, edge_terms, p.edge_outlier_sigma)
    shape_only = float("nan")
    if box2d is not None and shape in SHAPE_ASPECT:
        u1, v1, u2, v2 = box2d
        W, H = u2 - u1, v2 - v1
        seen = W / H
        sigma = seen * (np.hypot(p.mask_edge_px * np.sqrt(2) / W, p.mask_edge_px * np.sqrt(2) / H) + p.aspect_rel_floor)
        model = outline_aspect(calib.P2, centre, grid, shape, H * centre[2] / calib.fy)
        cost = cost + ((model - seen) / sigma) ** 2
        frontal = grid[np.argmax(model)]
        below = model <= seen
        shape_only = float(np.min(np.abs(grid[below] - frontal))) if below.any() else float("nan")
    best = float(grid[np.argmin(cost)])
    within = grid[cost <= cost.min() + 1.0]
    return best, shape_only, float(np.ptp(within) / 2 + np.radians(0.125))


def consistent_edges(cost: np.ndarray, terms: list[np.ndarray], outlier_sigma: float) -> np.ndarray:
    """The sum of the edge cost terms (each over the yaw grid) that agree with the other cues (`cost`): while
    the best combined cost is above `outlier_sigma` squared (the cues cannot all be right), the edge whose
    removal lowers it most is left out.

    A mask that cuts a plate's corner, or a pole or background of the plate's colour beside one edge, bends
    that edge's line by a pixel or more; summed in, it drags the yaw, or widens the cost so that the guard
    gives up, although the other edge and the stereo slope still tell it."""
    terms = list(terms)
    while terms and (cost + sum(terms)).min() > outlier_sigma ** 2:
        terms.pop(int(np.argmin([(cost + sum(terms) - t).min() for t in terms])))
    return sum(terms, np.zeros_like(cost))


def refine_box(calib: StereoCalib, extent2d, points: np.ndarray, threshold: float, p: SignRefineParams,
               rng: np.random.Generator, uvd: bool, thickness: float, shape: str = "",
               tight2d=None, pair: tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]] | None = None,
               rectangular: bool = False) -> tuple[np.ndarray, dict] | None:
    """The box rotated to the sign's plane, centred on it and sized so it spans `extent2d` (the previous
    step's 2D box), and fit figures; None if the fit is unusable.

    `points` are 3D (LiDAR) or (u, v, disparity) rows (stereo, `uvd`). With a `shape` of known aspect
    and the mask's `tight2d` box, the stereo plane's yaw is combined with the outline's aspect. With the
    rectified `pair` (left, right, the sign's mask and its origin), the stereo slope is refined on the images
    and, for a `rectangular` plate, its top and bottom edges give their vanishing point.
    """
    if len(points) < p.min_points:
        return None
    fit = sign_plane(points, threshold, p.ransac_iters, rng)
    info: dict = {}
    if uvd and p.upright_stereo:
        up = upright_uvd_fit(points, threshold, p.ransac_iters, rng, p.stereo_slope_px)
        if up is None:
            return None
        uc, vc, dc, slope, sigma_slope, inl = up
        plane = None
        if pair is not None and p.photometric:
            left, right, mask, (x0, y0) = pair
            mv, mu = np.nonzero(cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)))
            mu, mv = mu + x0, mv + y0
            start = slope * (mu.mean() - uc) + dc  # the SGBM line's disparity at the mask's centre
            plane = fit_disparity_plane(left, right, mu, mv, (slope, 0.0, start), blur_px=p.photo_blur_px)
        if plane is not None:  # both slopes, weighted by their variances (SGBM's is independent of the images')
            sigma_photo = float(np.hypot(plane.sigma[0], p.photo_slope_px / max(np.ptp(mu), 1.0)))
            w_photo, w_sgbm = sigma_photo ** -2, sigma_slope ** -2
            slope = (w_photo * plane.a + w_sgbm * slope) / (w_photo + w_sgbm)
            sigma_slope = float((w_photo + w_sgbm) ** -0.5)
            uc, vc, dc = plane.uc, plane.vc, plane.c
        point, yaw, sigma = upright_yaw(calib, uc, vc, dc, slope, sigma_slope)
        info = {"plane_yaw_deg": float(np.degrees(yaw)), "plane_yaw_sigma_deg": float(np.degrees(sigma)),
                "photometric": plane is not None}
        centroid, normal = uvd_plane_to_3d(calib, *fit[:2]) if fit is not None and abs(fit[1][2]) > 1e-6 \
            else (point, np.array([np.sin(yaw), 0.0, np.cos(yaw)]))
    else:
        if fit is None:
            return None
        centroid, normal, inl = fit
        if uvd:
            if abs(normal[2]) < 1e-6:
                return None
            centroid, normal = uvd_plane_to_3d(calib, centroid, normal)
        yaw = float(np.arctan2(normal[0], normal[2]))
        if abs(normal[1]) > 0.5:
            return None
    if uvd and p.upright_stereo:
        known = p.shape_yaw and shape in SHAPE_ASPECT and tight2d is not None
        tc = point if tight2d is None else ray_plane(
            calib, np.array([(tight2d[0] + tight2d[2]) / 2]), np.array([(tight2d[1] + tight2d[3]) / 2]),
            centroid, np.array([0.0, 0.0, 1.0]))[0]  # the sign's centre at the plane's depth
        edges = plate_edges(pair[0], pair[2], pair[3], p.edge_px, p.bottom_edge) if pair is not None and p.edge_yaw \
            and rectangular else []
        yaw, shape_only, sigma = combine_yaw(calib, tight2d if known else None, tc, shape, yaw, sigma, p,
                                             slope=(slope, sigma_slope), edges=edges)
        info["edge_slope"] = edges[0][0] if edges else float("nan")
        guarded = bool(np.degrees(sigma) > p.guard_sigma_deg or abs(np.degrees(yaw)) > p.max_abs_yaw_deg)
        if guarded:  # the cues cannot tell the yaw (or tell an implausible one): the default pose, facing along the road
            yaw = 0.0
        info.update({"shape_abs_yaw_deg": float(np.degrees(shape_only)), "yaw_sigma_deg": float(np.degrees(sigma)),
                     "yaw_guarded": guarded})
    elif abs(np.degrees(yaw)) > p.max_abs_yaw_deg:
        return None
    vertical = np.array([np.sin(yaw), 0.0, np.cos(yaw)])  # signs stand upright
    u1, v1, u2, v2 = extent2d
    uc, vc = (u1 + u2) / 2, (v1 + v2) / 2
    pts = ray_plane(calib, np.array([uc, u1, u2, uc, uc]), np.array([vc, vc, vc, v1, v2]), centroid, vertical)
    w, h = float(np.linalg.norm(pts[2] - pts[1])), float(np.linalg.norm(pts[4] - pts[3]))
    box = fit_extent(calib, np.array([*pts[0], w, h, thickness, yaw]), extent2d, centroid, vertical)
    theta = float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))
    return box, {"plane_angle_deg": theta, "n_points": int(len(points)), "n_inliers": int(inl.sum()),
                 "shape": shape, **info}


def fit_extent(calib: StereoCalib, box: np.ndarray, target, centroid: np.ndarray, normal: np.ndarray,
               iters: int = 4) -> np.ndarray:
    """Resize the box and slide it within its plane until its reprojection spans the target 2D box
    (a turned box's corners project wider and taller than its face, and the face's own 2D box is
    what the earlier steps measured)."""
    target = np.asarray(target, dtype=np.float64)
    for _ in range(iters):
        rb = reproject_box(calib.P2, box)
        box[3] *= (target[2] - target[0]) / max(rb[2] - rb[0], 1e-6)
        box[4] *= (target[3] - target[1]) / max(rb[3] - rb[1], 1e-6)
        rb = reproject_box(calib.P2, box)
        c = project(calib.P2, box[:3])
        u = c[0] + (target[0] + target[2] - rb[0] - rb[2]) / 2
        v = c[1] + (target[1] + target[3] - rb[1] - rb[3]) / 2
        box[:3] = ray_plane(calib, np.array([u]), np.array([v]), centroid, normal)[0]
    return box


def lidar_points(calib: StereoCalib, scan: np.ndarray, box2d) -> np.ndarray:
    """LiDAR points (reference frame) that project inside the 2D box, front-most depth cluster only.

    The sign is the nearest surface inside its box (background shows through the corners of round
    and triangular plates, the pole is behind), so stereo's depth guess is not needed here.
    """
    xyz = calib.velo_to_ref(scan[:, :3])
    xyz = xyz[xyz[:, 2] > 0.5]
    uvw = xyz @ calib.P2[:, :3].T + calib.P2[:, 3]
    uv = uvw[:, :2] / uvw[:, 2:3]
    u1, v1, u2, v2 = box2d
    xyz = xyz[(uv[:, 0] >= u1) & (uv[:, 0] <= u2) & (uv[:, 1] >= v1) & (uv[:, 1] <= v2)]
    if not len(xyz):
        return xyz
    front = np.percentile(xyz[:, 2], 10)
    return xyz[(xyz[:, 2] >= front - 0.5) & (xyz[:, 2] <= front + 1.5)]


def sign_refine(io: StageIO, params: SignRefineParams) -> None:
    """Refined boxes (sign_boxes_refined.parquet): `refined_*` columns, and x..yaw set to the final box."""
    if params.source not in ("stereo", "lidar"):
        raise StageError(f"source must be stereo or lidar, got {params.source!r}")
    ds = KittiStereo.open(io.input("stereo"))
    rows = read_rows(io.input("boxes"))
    prev = [s for s in STEPS[:-1] if rows and f"{s}_x" in rows[0]][-1:] or ["init"]
    boxes_in = boxes_of(rows, f"{prev[0]}_") if rows else np.zeros((0, 7))
    masks = load_masks(io.input("masks"))[1] if params.source == "stereo" else None
    polys = load_polygons(io.input("masks")) if params.source == "stereo" else None
    rng = np.random.default_rng(params.seed)
    kept, out = 0, []
    cache: dict = {}
    points: dict[str, list] = {}
    for r, box in zip(rows, boxes_in):
        frame = r["frame"]
        calib = ds.calib(frame)
        box2d = (r["u1"], r["v1"], r["u2"], r["v2"])
        if params.source == "stereo":
            if frame not in cache:
                cache = {frame: (*load_depth(io.input("depth"), frame, calib), ds.image(frame, 2), ds.image(frame, 3))}
            depth, valid, left, right = cache[frame]
            z, uv, _ = mask_depths(depth, valid, *masks[r["det_index"]], 1, 200.0)
            pts = np.column_stack([uv, calib.fx * calib.baseline / z]) if z.size else np.zeros((0, 3))
            threshold = params.stereo_inlier_px
            pair = (left, right, *masks[r["det_index"]])
        else:
            if not ds.has_velodyne(frame):
                raise StageError(f"source=lidar but frame {frame} has no velodyne/{frame}.bin")
            pts = lidar_points(calib, ds.velodyne(frame), box2d)
            threshold = params.lidar_inlier_m
            pair = None
        extent2d = [r[f"{prev[0]}_{k}"] for k in ("ru1", "rv1", "ru2", "rv2")]
        shape = sign_shape(r["cls"], polys[r["det_index"]], box2d) if polys is not None else ""
        # a plate the detector calls a rectangle keeps its edge cue when the outline disagrees (sign_shape gives
        # "": a rectangle's outline polygon with a clipped corner reads as another shape)
        rectangular = shape == "rectangle" or (not shape and r["cls"] == "rectangle")
        refined = refine_box(calib, extent2d, pts, threshold, params, rng, uvd=params.source == "stereo",
                             thickness=box[5], shape=shape, tight2d=box2d, pair=pair, rectangular=rectangular)
        xyz = backproject(calib, pts[:, 0], pts[:, 1], calib.fx * calib.baseline / pts[:, 2]) \
            if params.source == "stereo" else pts
        points.setdefault(frame, []).append(xyz)
        row = dict(r)
        if refined is None:
            new_box, info = box, {"plane_angle_deg": float("nan"), "n_points": int(len(pts)), "n_inliers": 0,
                                  "shape": shape}
        else:
            (new_box, info), kept = refined, kept + 1
        row.update({"refine_source": params.source, "refined_ok": refined is not None, "plane_yaw_deg": float("nan"),
                    "plane_yaw_sigma_deg": float("nan"), "shape_abs_yaw_deg": float("nan"), "photometric": False,
                    "yaw_sigma_deg": float("nan"), "yaw_guarded": False, "edge_slope": float("nan"), **info})
        row.update({k: float(v[0]) for k, v in box_columns("refined_", new_box[None], calib.P2).items()})
        row.update({k: float(v[0]) for k, v in box_columns("", new_box[None], calib.P2).items()})
        out.append(row)
    write_table(io.output("boxes", "sign_boxes_refined.parquet", kind="sign_boxes"), out)
    io.metric("n_refined", kept)
    io.metric("n_kept_previous", len(out) - kept)
    _record(io, out, points)


def _record(io: StageIO, rows: list[dict], points: dict[str, list]) -> None:
    """Per frame, in the left camera's reference frame: the signs' points and 3D boxes, a table of their
    measures, and the boxes' 2D extents (RLN's and refined) on the image."""
    for frame in sorted({r["frame"] for r in rows}):
        fr = [r for r in rows if r["frame"] == frame]
        b = boxes_of(fr)
        yaw_half = b[:, 6] / 2  # rotation about the camera y-axis as a quaternion (x, y, z, w)
        quats = np.stack([np.zeros(len(b)), np.sin(yaw_half), np.zeros(len(b)), np.cos(yaw_half)], -1)
        io.rec.set_frame(frame)
        io.rec.boxes3d("/signs/boxes3d", b[:, :3], b[:, 3:6] / 2, quaternions_xyzw=quats,
                       labels=[f"{r['cls']} {r['z']:.1f} m" if "z" in r else r["cls"] for r in fr])
        io.rec.points("/signs/points", np.concatenate([np.reshape(p, (-1, 3)) for p in points.get(frame, [])]
                                                      or [np.zeros((0, 3))]), radii=[0.02])
        io.rec.table("/signs/table", [{"sign": r["sign_id"], "class": r["cls"], "range_m": r["z"], "w_m": r["w"],
                                       "h_m": r["h"], "yaw_deg": float(np.degrees(r["yaw"])),
                                       "refined": r["refined_ok"], "inliers": r.get("n_inliers", "")} for r in fr],
                     title=f"frame {frame}: {len(fr)} sign(s)")
        for name, colour in (("rln", (255, 0, 255)), ("refined", (0, 255, 0))):
            if f"{name}_ru1" in fr[0]:
                io.rec.boxes2d(f"/signs/camera/image/{name}",
                               [[r[f"{name}_{k}"] for k in ("ru1", "rv1", "ru2", "rv2")] for r in fr],
                               labels=[r["cls"] for r in fr], colors=[colour])


STAGE = Stage(name="sign_refine", fn=sign_refine, params=SignRefineParams, inputs=("stereo", "boxes"),
              outputs=("boxes",), optional_inputs=("depth", "masks"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
