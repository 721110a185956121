"""Dense multi-view reconstruction in torch: plane sweep, ZNCC, geometric consistency, fusion.

pycolmap's wheels have no dense stereo without CUDA, so this is our own. For every reference
keyframe a family of planes is swept through the scene; each neighbour keyframe is warped onto
the reference through each plane and compared by windowed ZNCC; the best plane per pixel (with
parabolic sub-plane refinement) gives depth, the ZNCC its confidence. Depth maps that agree with
their neighbours' depth maps survive (geometric consistency) and are fused on a voxel grid into
a coloured cloud with per-point confidence.

Road mode sweeps planes parallel to the local road plane (fitted to the sparse SfM points seen by
the reference camera) at heights relative to it: the hypotheses are spent where the road is, and
the vertical sampling (a few mm) is what pothole depths need. Fronto mode sweeps fronto-parallel
planes in inverse depth between the sparse points' depth range, for scenes that are not roads.
Runs on CUDA when torch sees a GPU, else on the CPU threads allowed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

# Before torch loads libgomp (flows/cli.py does the same for the whole command): with the default active
# wait its threads spin for each other, and on a loaded 2-core machine one sweep took 8.9 s on 2 threads
# against 1.2 s on 1; passive waiting made 2 threads 1.45x faster than 1 there.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from stages.geometry.msac import fit_plane
from stages.geometry.road_up import road_up_vectors
from stages.survey.sfm import camera_matrices, read_cameras
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta


@dataclass(frozen=True)
class DenseParams:
    mode: str = "road"  # road | fronto
    # depth maps at this width (keyframes are downscaled to it, never up); at 320 a 0.3 m pothole 4-6 m away
    # is 4 rows tall and vanishes into the 7 px window (rendered drive: found at 640, missed at 320). The
    # rendered 10 s drive's 0.32 m, 106 mm pothole 3.1 m beside the path, seen only 5-6 m away: a 10-17 mm dip
    # at 640 (recall 0.67, at 640x360 and at 1280x720), found at 1280 from the 1280x720 video (recall 1.00,
    # depth error median 7.2 mm; that one at 34 mm, its floor hidden by its near rim), in 3.3x dense's time
    depth_width: int = 640
    source_offsets: tuple[int, ...] = (-2, -1, 1, 2)  # neighbour keyframes (by order) compared with a reference
    best_k: int = 2  # aggregate the best k source costs per pixel (occlusion robust)
    n_planes: int = 32  # coarse sweep
    fine_planes: int = 9  # per-pixel refinement around the best coarse plane (spans +-1 coarse step)
    height_min: float = -0.12  # road mode: sweep from this height (fraction of the camera height) ...
    height_max: float = 0.08  # ... to this one, relative to the local road plane
    # road mode: keep pixels whose road depth is below this many camera heights; the road comes nearer in later
    # keyframes, and farther heights are worse (rendered drive, median |error|: 6 mm below 4.5 m, 8 mm at 6-8 m,
    # 12 mm at 8-11 m, 22 mm beyond)
    max_range: float = 4.0
    # ... and road that no keyframe sees within max_range, out to this many camera heights, in the views nearest to
    # it: the road ahead of the last keyframe and beside the path is seen no closer (0: none). Its dips narrower
    # than the matching window's footprint there are noise (each point's `footprint`; the potholes stage's
    # "unresolved"). Rendered 10 s drive (recall/precision, road covered within 8 m): 0.67/1.00 76% at 0, 0.67/1.00
    # 87% at 7 (0.67/0.75 before the footprint guard: a 0.12 m '43 mm pothole' 3.4 m beside the path); the water,
    # overcast and level traps: precision 1.00, 1.00, 0.60 at 7 (0.75 and 0.50 at 0), road 88%, 84%, 89%; the real
    # walk clip 29% -> 32%
    far_range: float = 7.0
    window: int = 7  # ZNCC window (pixels, odd)
    min_zncc: float = 0.6
    min_texture: float = 2.0  # grey-level std in the window below which a pixel is not matched
    consistency_tol: float = 0.01  # relative depth disagreement allowed between views
    min_consistent: int = 1  # neighbour depth maps that must agree
    voxel: float = 0.008  # fusion voxel, fraction of the median camera height (road) / median depth (fronto)
    ref_stride: int = 2  # every other keyframe is a reference; its neighbours still check its depths ...
    # ... where consecutive keyframes are closer than this many scene units (road: camera heights), else every
    # keyframe is one: only references have depth maps to check each other's, and ±2 keyframes of a sparse clip
    # are far apart (a real 15-frame sequence, 0.9 camera heights apart: 57% of the depths consistent, 80% with
    # every keyframe a reference; a rendered drive's keyframes are 0.34 apart)
    stride_max_spacing: float = 0.5
    # ... and there the sweep keeps road out to this many camera heights instead of max_range: between keyframes
    # that far apart each stretch of road is seen from afar only (the real 15-still sequence: 22% of the road
    # within 8 m covered at max_range 4, 72% at 12); a video's keyframes are closer, and keep max_range
    sparse_max_range: float = 12.0
    threads: int = 2
    model: int = 0  # SfM model to densify


@dataclass
class View:
    keyframe: int
    K: np.ndarray
    R: np.ndarray  # x_cam = R @ x_world + t
    t: np.ndarray
    grey: np.ndarray  # float32 (H, W), grey level - 128 (zero-centred for exact running sums)
    rgb: np.ndarray  # uint8 (H, W, 3)
    scene: np.ndarray | None = None  # bool (H, W): False on ingest's static overlays (watermark, bonnet)

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def load_views(frames_path, cameras_path, p: DenseParams) -> list[View]:
    """Undistorted, rescaled keyframes with their poses, in keyframe order."""
    frames = {r["keyframe"]: r for r in read_rows(frames_path)}
    root = frames_path.parent
    mask_name = table_meta(frames_path).get("mask")
    mask = cv2.imread(str(root / mask_name), cv2.IMREAD_GRAYSCALE) if mask_name else None
    views = []
    for row in read_cameras(cameras_path, p.model):
        K, R, t = camera_matrices(row)
        bgr = cv2.imread(str(root / frames[row["keyframe"]]["image"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise StageError(f"keyframe image {frames[row['keyframe']]['image']} is missing or unreadable")
        if row["k1"]:
            K_cv = K.copy()
            K_cv[:2, 2] -= 0.5  # OpenCV puts pixel centres on integers, COLMAP on halves
            bgr = cv2.undistort(bgr, K_cv, np.array([row["k1"], 0, 0, 0]))
        h, w = bgr.shape[:2]
        f = min(1.0, p.depth_width / w)
        size = (max(8, round(w * f)), max(8, round(h * f)))
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA) if size != (w, h) else bgr
        Ks = K.copy()
        Ks[0] *= size[0] / w
        Ks[1] *= size[1] / h
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        scene = None if mask is None else cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) > 0
        views.append(View(row["keyframe"], Ks, R, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) - 128, rgb,
                          scene))
    return views


def pixel_rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(H, W, 3) camera rays with z = 1 through pixel centres (COLMAP convention)."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def local_road_plane(view: View, sparse_xyz: np.ndarray, up_world: np.ndarray, expected: float | None = None
                     ) -> tuple[np.ndarray, float] | None:
    """Road plane in the reference camera frame: (unit normal towards the camera, camera height).

    The height is the densest band of sparse points below the camera along the prior normal (the
    road dominates the lower image); the normal is then refined by MSAC on that band, and kept only
    if it stays within 8 degrees of the prior (a wall or car side must not become the road).
    With `expected` (the drive's typical camera height: the camera is mounted rigidly) a band more
    than 5% off it is not trusted and the plane is the prior normal at the expected height: where the
    sparse points under a view are few or off the road (the first 10 m of a rendered drive), the
    densest band was up to 0.5 m above the road and that view's sweep missed the road entirely.
    """
    cam = sparse_xyz @ view.R.T + view.t
    h, w = view.grey.shape
    uv = cam[:, :2] / np.maximum(cam[:, 2:3], 1e-9) * [view.K[0, 0], view.K[1, 1]] + view.K[:2, 2]
    seen = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    pts = cam[seen]
    n_prior = view.R @ up_world
    below = -(pts @ n_prior)  # height of the camera above each point along the prior normal
    pts, below = pts[below > 0], below[below > 0]
    if len(pts) < 10:
        return None
    tol = 0.03 * float(expected or np.median(below))
    ordered = np.sort(below)  # points within tol of each: O(N log N); the N x N difference took 24 GB at 1280x720
    counts = np.searchsorted(ordered, below + tol, "left") - np.searchsorted(ordered, below - tol, "right")
    height = float(np.median(below[np.abs(below - below[np.argmax(counts)]) < tol]))
    if expected and abs(height - expected) > 0.05 * expected:
        return n_prior, expected
    band = pts[np.abs(below - height) < 2 * tol]
    n = n_prior
    if len(band) >= 10:
        fit = fit_plane(band, max_distance=tol, seed=0)
        cand = fit.normal if fit.normal @ n_prior > 0 else -fit.normal
        if cand @ n_prior > np.cos(np.radians(8.0)):
            n = cand
            height = float(np.median(-(band[fit.inliers] @ n)))
    return n, height


def _box(x: torch.Tensor, r: int) -> torch.Tensor:
    """Mean over a (2r+1)^2 window by separable running sums, zero-padded at the borders.

    Several times faster than avg_pool2d on the CPU; float32 is exact enough because the images
    are centred on zero (View.grey is grey - 128), so the running sums stay small.
    """
    k = 2 * r + 1
    S = F.pad(x, (r + 1, r)).cumsum(-1)
    x = S[..., k:] - S[..., :-k]
    S = F.pad(x, (0, 0, r + 1, r)).cumsum(-2)
    return (S[..., k:, :] - S[..., :-k, :]) / (k * k)


def _plane_costs(I_r, mu_r, sd_r, n_dot_r, src, off, p: DenseParams):
    """Aggregated matching cost (1 - ZNCC, best k sources) of per-pixel plane offsets off (C, H, W).

    A source pixel is x_s ~ depth * (K_s R_rs ray) + K_s t_rs, so with the per-source rays A
    precomputed a hypothesis costs one multiply-add per coordinate before the warp.
    """
    r = p.window // 2
    depth = off / n_dot_r  # (C, H, W)
    per_src = []
    for I_s, A, Kt, size in src:
        z = depth * A[..., 2] + Kt[2]
        zc = z.clamp_min(1e-6)
        grid = torch.stack([(depth * A[..., 0] + Kt[0]) / zc / size[0], (depth * A[..., 1] + Kt[1]) / zc / size[1]],
                           -1) * 2 - 1
        warped = F.grid_sample(I_s.expand(len(off), -1, -1, -1), grid, mode="bilinear", padding_mode="zeros",
                               align_corners=False)
        inside = (z > 0) & (grid.abs() <= 1).all(-1)
        mu_w = _box(warped, r)
        var_w = (_box(warped * warped, r) - mu_w ** 2).clamp_min(0)
        zncc = ((_box(warped * I_r, r) - mu_w * mu_r) / (var_w.sqrt() * sd_r + 1e-3))[:, 0]
        per_src.append(torch.where(inside & (var_w[:, 0] > p.min_texture ** 2), 1 - zncc, 2.0))
    stacked = torch.stack(per_src, 0)
    return stacked.topk(min(p.best_k, len(src)), dim=0, largest=False).values.mean(0)


def _search(cost_fn, off: torch.Tensor, chunk: int = 8) -> torch.Tensor:
    """Costs of all hypotheses (C, H, W), evaluated in chunks to bound memory."""
    return torch.cat([cost_fn(off[k:k + chunk]) for k in range(0, len(off), chunk)], 0)


def sweep(ref: View, sources: list[View], normal: np.ndarray, offsets: np.ndarray, p: DenseParams, device,
          rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence maps of `ref` from planes {x : normal.x = offset} (reference frame).

    Coarse to fine: the `offsets` are swept for every pixel, then `fine_planes` hypotheses per pixel
    around its best one, with parabolic refinement. Only image rows in `rows` are computed.
    """
    h, w = ref.grey.shape
    r0, r1 = rows or (0, h)
    rays_np = pixel_rays(ref.K, h, w)[r0:r1]
    rays = torch.from_numpy(rays_np.astype(np.float32)).to(device)
    n_dot_r = rays @ torch.from_numpy(normal.astype(np.float32)).to(device)
    r = p.window // 2
    I_r = torch.from_numpy(np.ascontiguousarray(ref.grey[r0:r1])).to(device)[None, None]
    mu_r = _box(I_r, r)
    sd_r = (_box(I_r * I_r, r) - mu_r ** 2).clamp_min(0).sqrt()
    src = []
    for s in sources:
        R_rs = s.R @ ref.R.T
        hs, ws = s.grey.shape
        src.append((torch.from_numpy(s.grey).to(device)[None, None],
                    rays @ torch.from_numpy((s.K @ R_rs).astype(np.float32)).to(device).T,
                    [float(v) for v in s.K @ (s.t - R_rs @ ref.t)], (float(ws), float(hs))))

    def cost_fn(off):
        return _plane_costs(I_r, mu_r, sd_r, n_dot_r, src, off, p)

    shape = (r1 - r0, w)
    coarse = torch.from_numpy(offsets.astype(np.float32)).to(device)[:, None, None].expand(-1, *shape)
    best_coarse = _search(cost_fn, coarse).argmin(0)
    step = float(offsets[1] - offsets[0]) if len(offsets) > 1 else 0.0
    rel = torch.linspace(-1.0, 1.0, p.fine_planes, device=device)[:, None, None] * step
    fine = coarse.gather(0, best_coarse[None])[0][None] + rel  # (F, H, W)
    costs = _search(cost_fn, fine)
    best_cost, best = costs.min(0)
    kc = best.clamp(1, p.fine_planes - 2)
    c0, c1, c2 = (costs.gather(0, (kc + d)[None])[0] for d in (-1, 0, 1))
    denom = c0 - 2 * c1 + c2
    frac = torch.where(denom > 1e-6, 0.5 * (c0 - c2) / denom, torch.zeros_like(denom)).clamp(-0.5, 0.5)
    off_best = fine.gather(0, kc[None])[0] + frac * float(rel[1, 0, 0] - rel[0, 0, 0])
    interior = (best > 0) & (best < p.fine_planes - 1) & (best_coarse > 0) & (best_coarse < len(offsets) - 1)
    depth = off_best / n_dot_r
    conf = 1 - best_cost
    valid = interior & (sd_r[0, 0] > p.min_texture) & (conf >= p.min_zncc) & (depth > 0)
    out_d, out_c = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    out_d[r0:r1] = torch.where(valid, depth, torch.zeros_like(depth)).cpu().numpy()
    out_c[r0:r1] = torch.where(valid, conf, torch.zeros_like(conf)).cpu().numpy()
    return out_d, out_c


def hypotheses(ref: View, up_world: np.ndarray, sparse_xyz: np.ndarray, p: DenseParams,
               expected_height: float | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(plane normal in ref frame, plane offsets, scene unit) for the sweep, or None if unsupported."""
    if p.mode == "road":
        plane = local_road_plane(ref, sparse_xyz, up_world, expected_height)
        if plane is None:
            return None
        n, height = plane
        # a plane at `dh` above the road: n.x + height = dh, i.e. (-n).x = height - dh
        heights = np.linspace(p.height_min, p.height_max, p.n_planes) * height
        return -n, height - heights, height
    if p.mode == "fronto":
        cam = sparse_xyz @ ref.R.T + ref.t
        z = cam[cam[:, 2] > 0, 2]
        if len(z) < 20:
            return None
        lo, hi = np.percentile(z, [2, 98])
        inv = np.linspace(1 / (0.8 * lo), 1 / (1.2 * hi), p.n_planes)
        return np.array([0.0, 0.0, 1.0]), 1 / inv, float(np.median(z))
    raise StageError(f"dense: unknown mode {p.mode!r}; use road or fronto")


def _nearest_view(points: np.ndarray, views: list[View]) -> np.ndarray:
    """Per world point: its distance from the nearest camera that has it in its picture (inf where none has)."""
    best = np.full(len(points), np.inf)
    for v in views:
        cam = points @ v.R.T + v.t
        h, w = v.grey.shape
        uv = cam[:, :2] / np.maximum(cam[:, 2:3], 1e-9) * [v.K[0, 0], v.K[1, 1]] + v.K[:2, 2]
        seen = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        best[seen] = np.minimum(best[seen], np.linalg.norm(cam[seen], axis=1))
    return best


def _road_mask(ref: View, normal: np.ndarray, offset: float, unit: float, views: list[View], p: DenseParams,
               step: int = 4) -> np.ndarray:
    """Pixels worth matching. Road mode: those whose road point is within max_range camera heights; and road that no
    camera sees within max_range (ahead of the last keyframe, beside a short path), up to far_range, in the views
    within max_range of the nearest one that sees it (the best views of it there are, and neighbours to check
    them). Which camera sees a road point nearest is worked out on every `step`-th pixel (a `step` px block each)."""
    h, w = ref.grey.shape
    if p.mode != "road":
        return np.ones((h, w), bool)
    rays = pixel_rays(ref.K, h, w)
    depth = offset / (rays @ normal)
    near = (depth > 0) & (depth < p.max_range * unit)
    far = (depth > 0) & (depth < p.far_range * unit) & ~near
    coarse = far[::step, ::step].copy()
    if coarse.any():
        cam = rays[::step, ::step][coarse] * depth[::step, ::step][coarse, None]
        seen_from = _nearest_view((cam - ref.t) @ ref.R, views)
        dist = np.linalg.norm(cam, axis=1)
        coarse[coarse] = (seen_from > p.max_range * unit) & (dist <= seen_from + p.max_range * unit)
        far &= np.repeat(np.repeat(coarse, step, 0), step, 1)[:h, :w]
    return near | far


def consistent(views: list[View], depths: dict[int, np.ndarray], i: int, neighbours: list[int], p: DenseParams
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of view i's valid pixels, how many neighbour depth maps agree with each, the pixel mask."""
    ref = views[i]
    d = depths[i]
    h, w = d.shape
    valid = d > 0
    cam = pixel_rays(ref.K, h, w)[valid] * d[valid, None]
    world = (cam - ref.t) @ ref.R
    agree = np.zeros(len(world), np.int32)
    for j in neighbours:
        if j not in depths:
            continue
        nb = views[j]
        c = world @ nb.R.T + nb.t
        uv = c[:, :2] / np.maximum(c[:, 2:3], 1e-9) * [nb.K[0, 0], nb.K[1, 1]] + nb.K[:2, 2]
        ui, vi = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (c[:, 2] > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        dn = np.zeros(len(world))
        dn[ok] = depths[j][vi[ok], ui[ok]]
        agree += (ok & (dn > 0) & (np.abs(c[:, 2] - dn) <= p.consistency_tol * dn)).astype(np.int32)
    return world, agree, valid


def footprint(K: np.ndarray, cam: np.ndarray, normal: np.ndarray | None, window: int) -> np.ndarray:
    """Per camera-frame point: the side of the square of road that the matching window spans there (across the
    view: window x range / focal; along it stretched by the grazing angle on the road plane, `normal` in the
    camera frame; fronto mode, no plane: not stretched). A dip narrower than this is averaged into the window,
    and noise correlated over one window looks like a dip this wide: the resolution of the depth at that point."""
    r = np.linalg.norm(cam, axis=1)
    cos = np.abs(cam @ normal) / np.maximum(r, 1e-12) if normal is not None else np.ones(len(cam))
    return window * r / K[0, 0] / np.sqrt(np.maximum(cos, 0.05))


def fuse(points: np.ndarray, rgb: np.ndarray, conf: np.ndarray, views_n: np.ndarray, foot: np.ndarray,
         voxel: float) -> Cloud:
    """Average points, colours and confidence per voxel; keep the per-voxel support and the finest footprint
    any view had of it (a length in the cloud's units: meta `length_columns`)."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    wsum = np.bincount(inverse, weights=conf)

    def wmean(col: np.ndarray) -> np.ndarray:
        return np.bincount(inverse, weights=col * conf) / wsum

    xyz = np.column_stack([wmean(points[:, k]) for k in range(3)])
    colors = np.column_stack([wmean(rgb[:, k].astype(float)) for k in range(3)])
    agree = np.zeros(len(counts), np.int64)
    np.maximum.at(agree, inverse, views_n)
    finest = np.full(len(counts), np.inf)
    np.minimum.at(finest, inverse, foot)
    return Cloud(xyz=xyz, rgb=colors, extra={"confidence": (wsum / counts).astype(np.float32),
                                              "samples": np.minimum(counts, 65535).astype(np.uint16),
                                              "views_agreeing": np.minimum(agree, 255).astype(np.uint8),
                                              "footprint": finest.astype(np.float32)},
                 meta={"length_columns": ["footprint"]})


def dense(io: StageIO, params: DenseParams) -> None:
    """Depth maps for every reference keyframe, checked against neighbours, fused into dense.laz."""
    torch.set_num_threads(max(1, params.threads))
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    frames_path, cameras_path = io.input("frames"), io.input("cameras")
    views = load_views(frames_path, cameras_path, params)
    if len(views) < 2:
        raise StageError(f"dense: SfM model {params.model} has {len(views)} registered keyframe(s); need 2")
    sparse = read_cloud(io.input("sparse"))
    sparse_xyz = sparse.xyz[sparse.extra["model"] == params.model] if "model" in sparse.extra else sparse.xyz
    depths, confs, neighbours, units, normals = _depth_maps(views, sparse_xyz, params, device, io.progress)
    if not depths:
        raise StageError("dense: no reference keyframe had enough sparse points to set up the sweep")
    points, colors, conf, support, foot, n_depth_px = _consistent_points(views, depths, confs, neighbours, normals,
                                                                         params)
    if len(points) == 0:
        raise StageError("dense: no depth survived the consistency check (poses or texture too poor)")
    unit = float(np.median(units))
    cloud = fuse(points, colors, conf, support, foot, params.voxel * unit)
    cloud.meta = {**cloud.meta, "units": "sfm", "frame": "sfm", "mode": params.mode, "scene_unit": unit,
                  "scene_unit_is": "median camera height above road" if params.mode == "road" else "median depth",
                  "cameras": str(cameras_path)}
    write_las(io.output("cloud", "dense.laz", kind="pointcloud"), cloud)
    io.metric("reference_views", len(depths))
    io.metric("depth_pixels", n_depth_px)
    io.metric("consistent_fraction", len(points) / max(n_depth_px, 1))
    io.metric("dense_points", len(cloud))
    io.metric("device", device.type)
    io.rec.frame("sfm")  # tied to the metric road frame by the scale stage
    io.rec.points("sfm/cloud/dense", cloud.xyz, cloud.rgb)
    frame_of = {r["keyframe"]: r["frame_index"] for r in read_rows(frames_path)}
    for i, depth in depths.items():
        io.rec.set_frame(frame_of.get(views[i].keyframe, views[i].keyframe))
        io.rec.camera("sfm/camera", views[i].K, (views[i].R, views[i].t), depth=depth)


def sweep_plan(centres: np.ndarray, camera_height: float | None, params: DenseParams) -> tuple[int, DenseParams]:
    """(every how many keyframes a reference, the params to sweep with): keyframes closer than
    `stride_max_spacing` camera heights (a video) are references by `ref_stride` and keep `max_range`; farther
    apart (stills) every keyframe is one and the road is kept out to `sparse_max_range`."""
    spacing = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1))) / (camera_height or np.inf)
    if spacing < params.stride_max_spacing:
        return max(1, params.ref_stride), params
    return 1, replace(params, max_range=max(params.max_range, params.sparse_max_range))


def _depth_maps(views: list[View], sparse_xyz: np.ndarray, params: DenseParams, device, progress
                ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[int, list[int]], list[float],
                           dict[int, np.ndarray | None]]:
    """Plane-sweep depth and confidence for every `ref_stride`-th view (every view of sparse keyframes), with the
    neighbours each used, its scene unit and its road plane's normal (camera frame; None in fronto mode); views
    without neighbours, sweep hypotheses or road pixels are skipped, and so are the pixels of static overlays."""
    centres = np.array([v.centre for v in views])
    ups = road_up_vectors([v.R for v in views], centres, sparse_xyz)
    depths: dict[int, np.ndarray] = {}
    confs: dict[int, np.ndarray] = {}
    units: list[float] = []
    neighbours: dict[int, list[int]] = {}
    normals: dict[int, np.ndarray | None] = {}
    expected = None
    if params.mode == "road":  # the camera height over the whole drive guards each view's road plane
        planes = [local_road_plane(views[i], sparse_xyz, ups[i]) for i in range(0, len(views), max(1, params.ref_stride))]
        expected = float(np.median([pl[1] for pl in planes if pl is not None])) if any(planes) else None
    stride, params = sweep_plan(centres, expected, params)
    refs = list(range(0, len(views), stride))
    for n_done, i in enumerate(refs):
        progress.update("dense: reference views", n_done, len(refs))
        nb = [i + o for o in params.source_offsets if 0 <= i + o < len(views)]
        hyp = hypotheses(views[i], ups[i], sparse_xyz, params, expected)
        if not nb or hyp is None:
            continue
        normal, offsets, unit = hyp
        keep = _road_mask(views[i], normal, float(offsets[len(offsets) // 2]), unit, views, params)
        if views[i].scene is not None:
            keep &= views[i].scene
        rows_used = np.flatnonzero(keep.any(1))
        if len(rows_used) == 0:
            continue
        depth, conf = sweep(views[i], [views[j] for j in nb], normal, offsets, params, device,
                            rows=(int(rows_used[0]), int(rows_used[-1]) + 1))
        depth, conf = np.where(keep, depth, 0), np.where(keep, conf, 0)
        depths[i], confs[i], neighbours[i] = depth, conf, nb
        normals[i] = normal if params.mode == "road" else None
        units.append(unit)
    progress.update("dense: reference views", len(refs), len(refs))
    return depths, confs, neighbours, units, normals


def _consistent_points(views: list[View], depths: dict[int, np.ndarray], confs: dict[int, np.ndarray],
                       neighbours: dict[int, list[int]], normals: dict[int, np.ndarray | None], params: DenseParams
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The depth pixels that at least `min_consistent` neighbours agree with, as world points with their
    colour, confidence, number of agreeing views and footprint; and how many depth pixels there were in all."""
    pts, cols, cfs, sup, foot = [], [], [], [], []
    n_depth_px = 0
    for i in depths:
        world, agree, valid = consistent(views, depths, i, neighbours[i], params)
        good = agree >= params.min_consistent
        n_depth_px += len(world)
        pts.append(world[good])
        cols.append(views[i].rgb[valid][good])
        cfs.append(confs[i][valid][good])
        sup.append(agree[good])
        foot.append(footprint(views[i].K, world[good] @ views[i].R.T + views[i].t, normals[i], params.window))
    return (np.concatenate(pts), np.concatenate(cols), np.concatenate(cfs), np.concatenate(sup),
            np.concatenate(foot), n_depth_px)


STAGE = Stage(name="dense", fn=dense, params=DenseParams, inputs=("frames", "cameras", "sparse"),
              outputs=("cloud",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
