"""Stereo traffic-sign scenes in the KITTI layout with exact truth, for Study 2's tests and benchmarks.

Every pixel of both colour cameras is ray-cast against one set of planar patches (road, building
walls, a far backdrop, poles, sign plates), so a sign has exactly the disparity of its plane in
image_2 and image_3, and the 2D boxes, masks and 3D boxes are known exactly. With `backgrounds`
(a user's KITTI folder, read at run time, never copied) only poles and signs are ray-cast and
composited over the real left/right frames with that folder's calibration.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from stages.signs.sign_geometry import project, shape_outline
from storage.kitti import KittiStereo, StereoCalib, write_calib, write_labels, write_velodyne
from storage.stage import StageError
from storage.tables import write_table

SHAPES = ("rectangle", "triangle", "circle", "octagon", "diamond")
_FACE = {  # (fill, border) BGR colours per shape: the usual European sign families
    "rectangle": ((160, 70, 10), (245, 245, 245)),
    "triangle": ((245, 245, 245), (30, 30, 200)),
    "circle": ((245, 245, 245), (30, 30, 200)),
    "octagon": ((40, 30, 190), (245, 245, 245)),
    "diamond": ((20, 200, 240), (245, 245, 245)),
}
VELO_IN_CAM = np.array([0.0, -0.08, -0.27])  # LiDAR origin in the camera frame (KITTI-like mount)
VELO_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # velo (x fwd, z up) -> camera


@dataclass(frozen=True)
class SignSceneParams:
    n_frames: int = 10
    seed: int = 0
    width: int = 1242
    height: int = 375
    fx: float = 721.5377
    baseline_m: float = 0.54
    camera_height_m: float = 1.65
    signs_per_frame: int = 3
    min_range_m: float = 5.0
    max_range_m: float = 60.0
    max_yaw_deg: float = 40.0
    min_width_m: float = 0.5
    max_width_m: float = 1.2
    thickness_m: float = 0.02
    supersample: int = 2
    sign_supersample: int = 0  # rays per pixel side in a window around each sign; 0 = supersample
    lidar: bool = False
    backgrounds: str = ""  # KITTI stereo folder whose frames serve as real backgrounds
    inverted_faces: float = 0.0  # fraction of signs with fill and border colours swapped (detector training)


@dataclass
class Patch:
    """A planar piece of the scene: origin, in-plane axes, half extents, shape and what it is."""

    origin: np.ndarray
    ax_u: np.ndarray
    ax_v: np.ndarray
    half_u: float
    half_v: float
    shape: str  # "rectangle" etc. for signs; "rectangle" for everything else
    kind: str  # ground, wall, far, pole, sign
    sign: int = -1
    colour: tuple = (128, 128, 128)
    border: tuple = (128, 128, 128)
    seed: int = 0

    def corners(self) -> np.ndarray:
        return self.origin + np.array([[su * self.half_u, sv * self.half_v] for su in (-1, 1) for sv in (-1, 1)]) @ \
            np.stack([self.ax_u, self.ax_v])

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.ax_u, self.ax_v)
        return n / np.linalg.norm(n)


def inside_shape(shape: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether normalised plate coordinates (a right, b up, both in [-1, 1]) fall on the shape."""
    box = (np.abs(a) <= 1) & (np.abs(b) <= 1)
    if shape == "rectangle":
        return box
    if shape == "diamond":
        return np.abs(a) + np.abs(b) <= 1
    if shape == "circle":
        return a * a + b * b <= 1
    if shape == "octagon":
        return box & (np.abs(a) + np.abs(b) <= np.sqrt(2))
    if shape == "triangle":
        return (b >= -1) & (b <= 1 - 2 * np.abs(a))
    raise ValueError(f"unknown sign shape {shape!r}; known: {', '.join(SHAPES)}")


def stereo_calib(p: SignSceneParams) -> StereoCalib:
    """KITTI-like rectified pair: the left colour camera is the reference, the right one B to its right."""
    K = np.array([[p.fx, 0, (p.width - 1) / 2], [0, p.fx, (p.height - 1) / 2 * 0.98], [0, 0, 1]])
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = np.hstack([K, (K @ np.array([-p.baseline_m, 0, 0]))[:, None]])
    return StereoCalib(P2=P2, P3=P3, R0_rect=np.eye(3), Tr_velo_to_cam=np.hstack([VELO_R, VELO_IN_CAM[:, None]]))


class _Noise:
    """Tileable multi-octave value noise, sampled by metric plane coordinates."""

    def __init__(self, rng: np.random.Generator, size: int = 256):
        base = rng.random((size, size))
        tile = np.zeros_like(base)
        for octave, weight in ((1, 0.5), (4, 0.3), (16, 0.2)):
            small = rng.random((size // octave, size // octave)) if octave > 1 else base
            tile += weight * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
        self.tile = (tile - tile.min()) / (np.ptp(tile) + 1e-9)

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return map_coordinates(self.tile, [v, u], order=1, mode="grid-wrap")


def _shade(patch: Patch, a: np.ndarray, b: np.ndarray, noise: _Noise) -> np.ndarray:
    """Colours (n, 3) of hits at plate coordinates (a, b) in metres from the patch origin."""
    col = np.array(patch.colour, float)
    if patch.kind == "sign":
        an, bn = a / patch.half_u, b / patch.half_v
        inner = inside_shape(patch.shape, an / 0.82, bn / 0.82)
        out = np.where(inner[:, None], col, np.array(patch.border, float))
        rng = np.random.default_rng(patch.seed)
        glyph = np.zeros_like(an, dtype=bool)
        for _ in range(3):  # a few dark strokes as the sign's symbol, so stereo has texture on the plate
            c0, c1 = rng.uniform(-0.35, 0.35, 2)
            w0, w1 = rng.uniform(0.04, 0.2, 2)
            glyph |= (np.abs(an - c0) < w0) & (np.abs(bn - c1) < w1 * 2.5)
        dark = np.array((30, 30, 30) if patch.shape != "octagon" and patch.shape != "rectangle" else (240, 240, 240))
        out = np.where((glyph & inside_shape(patch.shape, an / 0.6, bn / 0.6))[:, None], dark, out)
        return out * (0.92 + 0.16 * noise(a * 40, b * 40))[:, None]
    scale = {"ground": 12.0, "wall": 6.0, "far": 2.0, "pole": 30.0, "car": 8.0, "post": 30.0}[patch.kind]
    tex = noise(a * scale, b * scale)
    out = col * (0.55 + 0.9 * tex)[:, None]
    an, bn = a / patch.half_u, b / patch.half_v
    if patch.kind == "far":  # foliage with sky showing through: blue blobs that are not signs
        out[noise(a * 1.2 + 50, b * 1.2) > 0.7] = (235, 200, 160)
    elif patch.kind == "car":  # rear of a car: window band, red tail lights, dark bumper
        out[bn > 0.3] = out[bn > 0.3] * 0.35
        out[(np.abs(an) > 0.7) & (np.abs(bn) < 0.2)] = (40, 40, 210)
        out[bn < -0.75] = 35
    elif patch.kind == "post":  # roadside delineator: white with a red reflector band
        out[:] = 230
        out[(bn > 0.5) & (bn < 0.8)] = (30, 40, 220)
    if patch.kind == "ground":  # dashed lane markings at +-1.75 m
        mark = (np.abs(np.abs(a) - 1.75) < 0.07) & ((b % 6.0) < 3.0)
        out[mark] = 225
    elif patch.kind == "wall":  # window grid
        win = ((a % 3.0) < 1.2) & ((b % 3.0) > 1.0) & ((b % 3.0) < 2.2)
        out[win] *= 0.45
    return out


def cast(patches: list[Patch], origin: np.ndarray, dirs: np.ndarray, P: np.ndarray | None = None,
         grid: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest patch hit along each ray: (distance t or inf, patch index or -1).

    With the camera matrix P and the rays' raster `grid` (ascending column and row pixel
    coordinates, rays in row-major order), a patch wholly in front of the camera is only tested
    against the rays inside its projected bounding box (exact: a plane piece projects inside the
    hull of its corners).
    """
    best_t = np.full(len(dirs), np.inf)
    best_i = np.full(len(dirs), -1)
    for i, p in enumerate(patches):
        cand = slice(None)
        if P is not None:
            corners = p.corners()
            if np.all(corners @ P[2, :3] + P[2, 3] > 1e-6):
                box = project(P, corners)
                lo, hi = box.min(0) - 1, box.max(0) + 1
                cols = np.flatnonzero((grid[0] >= lo[0]) & (grid[0] <= hi[0]))
                rows = np.flatnonzero((grid[1] >= lo[1]) & (grid[1] <= hi[1]))
                cand = (rows[:, None] * len(grid[0]) + cols[None, :]).ravel()
        n = p.normal
        d = dirs[cand]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p.origin - origin) @ n) / (d @ n)
        ok = np.isfinite(t) & (t > 0.05) & (t < best_t[cand])
        idx = np.arange(len(dirs))[cand][ok]
        t = t[ok]
        if not idx.size:
            continue
        hit = origin + t[:, None] * dirs[idx]
        a = (hit - p.origin) @ p.ax_u / p.half_u
        b = (hit - p.origin) @ p.ax_v / p.half_v
        keep = inside_shape(p.shape, a, b)
        best_t[idx[keep]] = t[keep]
        best_i[idx[keep]] = i
    return best_t, best_i


def render(patches: list[Patch], P: np.ndarray, width: int, height: int, ss: int, noise: _Noise,
           background: np.ndarray | None = None, sign_ss: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one camera: BGR image (H, W, 3), sign labels (0 = none, k+1 = sign k) and depth (0 = sky).

    With `sign_ss`, a window around each sign (twice its projected size) is cast again with that many
    rays per pixel side: its pixels are those a whole image at sign_ss would have, for a fraction of
    the cost (training data that looks like finely sampled test scenes where it matters).
    """
    img, labels, depth = _render_window(patches, P, (0, 0, width, height), height, ss, noise, background)
    if sign_ss and sign_ss != ss:
        for p in (p for p in patches if p.kind == "sign"):
            box = project(P, p.corners())
            pad = 0.5 * np.ptp(box, 0).max() + 4
            u0, v0 = np.maximum(np.floor(box.min(0) - pad).astype(int), 0)
            u1, v1 = np.minimum(np.ceil(box.max(0) + pad).astype(int), (width, height))
            win = _render_window(patches, P, (u0, v0, u1, v1), height, sign_ss, noise, background)
            for full, part in zip((img, labels, depth), win):
                full[v0:v1, u0:u1] = part
    return img, labels, depth


def _render_window(patches: list[Patch], P: np.ndarray, window: tuple[int, int, int, int], image_height: int, ss: int,
                   noise: _Noise, background: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`render` of the pixels u0 <= u < u1, v0 <= v < v1 of the image."""
    u0, v0, u1, v1 = window
    width, height = u1 - u0, v1 - v0
    K, centre = P[:, :3], -np.linalg.solve(P[:, :3], P[:, 3])
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    us = (np.arange(u0, u1)[:, None] + offs[None]).ravel()
    vs = (np.arange(v0, v1)[:, None] + offs[None]).ravel()
    uu, vv = np.meshgrid(us, vs)
    # rotated grid: each sub-row's samples shifted by a fraction of a sub-pixel step (and each sub-column's
    # vertically), so a pixel's ss x ss samples fall on ss^2 distinct columns and rows; on a plain grid a
    # vertical edge's coverage is quantized to 1/ss px identically on every row, which biases a plate's
    # disparity slope by ~0.2 px across it (rectangles' vertical sides). The shift stays within the
    # pixel's sub-cell, so `cast`'s raster pruning on (us, vs) still holds.
    uu = uu + ((np.arange(len(vs)) % ss + 0.5) / ss - 0.5)[:, None] / ss
    vv = vv + ((np.arange(len(us)) % ss + 0.5) / ss - 0.5)[None, :] / ss
    dirs = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], -1) @ np.linalg.inv(K).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t, idx = cast(patches, centre, dirs, P, (us, vs))
    if background is not None:
        colour = np.repeat(np.repeat(background[v0:v1, u0:u1], ss, 0), ss, 1).reshape(-1, 3).astype(float)
    else:  # sky: a vertical gradient
        colour = np.array([235, 205, 170], float) - 60 * (vv.ravel() / (image_height * ss))[:, None] * np.array([0, 0.5, 1])
    for i, p in enumerate(patches):
        sel = np.flatnonzero(idx == i)
        if not sel.size:
            continue
        hit = centre + t[sel, None] * dirs[sel]
        colour[sel] = _shade(p, (hit - p.origin) @ p.ax_u, (hit - p.origin) @ p.ax_v, noise)
    img = colour.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    sign_of = np.array([p.sign for p in patches] + [-1])
    sign_ids = sign_of[idx].reshape(height, ss, width, ss)
    labels = np.zeros((height, width), np.uint8)
    for k in range(int(sign_of.max()) + 1):
        labels[(sign_ids == k).mean(axis=(1, 3)) >= 0.5] = k + 1
    depth = (t * dirs[:, 2]).reshape(height, ss, width, ss).min(axis=(1, 3))
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return np.clip(img, 0, 255).astype(np.uint8), labels, depth


def _background_patches(rng: np.random.Generator, cam_h: float) -> list[Patch]:
    ex, ey, ez = np.eye(3)
    left, right = rng.uniform(8, 14), rng.uniform(8, 14)
    grey = tuple(int(c) for c in rng.integers(70, 110, 3))
    wall_l = tuple(int(c) for c in rng.integers(60, 170, 3))
    wall_r = tuple(int(c) for c in rng.integers(60, 170, 3))
    return [
        Patch(np.array([0, cam_h, 100.0]), ex, ez, 40.0, 100.0, "rectangle", "ground", colour=grey),
        Patch(np.array([-left, cam_h - 5, 80.0]), ez, -ey, 80.0, 5.0, "rectangle", "wall", colour=wall_l),
        Patch(np.array([right, cam_h - 5, 80.0]), -ez, -ey, 80.0, 5.0, "rectangle", "wall", colour=wall_r),
        Patch(np.array([0, cam_h - 15, 150.0]), ex, -ey, 200.0, 15.0, "rectangle", "far", colour=(60, 110, 80)),
        *_clutter(rng, cam_h),
    ]


def _clutter(rng: np.random.Generator, cam_h: float) -> list[Patch]:
    """Cars ahead and roadside posts: sign-coloured things below the horizon that are not signs
    (signs hang at least 1.8 m up, above the camera's horizon, so these never hide one)."""
    ex, ey = np.eye(3)[0], np.eye(3)[1]
    out = []
    for z in np.sort(rng.uniform(8, 70, int(rng.integers(1, 4)))):
        body = tuple(int(c) for c in rng.choice([(40, 40, 170), (150, 60, 20), (200, 200, 200), (50, 50, 50),
                                                  (30, 160, 220)]))
        half_h = rng.uniform(0.6, 0.75)
        out.append(Patch(np.array([rng.uniform(-3.5, 3.5), cam_h - half_h - 0.15, z]), ex, -ey, rng.uniform(0.8, 0.95),
                         half_h, "rectangle", "car", colour=body))
    for side in (-1.0, 1.0):
        for z in np.arange(rng.uniform(5, 20), 80, rng.uniform(15, 30)):
            out.append(Patch(np.array([side * rng.uniform(4.2, 5.0), cam_h - 0.5, z]), ex, -ey, 0.06, 0.5,
                             "rectangle", "post", colour=(230, 230, 230)))
    return out


def _sign_patches(rng: np.random.Generator, p: SignSceneParams, calib: StereoCalib, cam_h: float,
                  taken: list[np.ndarray], k: int) -> tuple[list[Patch], dict] | None:
    """One sign on its pole at a random admissible pose, or None if it would leave the image or overlap."""
    shape = SHAPES[rng.integers(len(SHAPES))]
    w = rng.uniform(p.min_width_m, p.max_width_m)
    h = {"rectangle": w * rng.uniform(0.5, 1.4), "triangle": w * np.sqrt(3) / 2}.get(shape, w)
    z = rng.uniform(p.min_range_m, p.max_range_m)
    half_fov = (calib.cx - 20) * z / calib.fx
    side = rng.choice([-1.0, 1.0])
    x = side * rng.uniform(min(1.5, 0.5 * half_fov), max(min(7.0, 0.9 * half_fov), min(1.5, 0.5 * half_fov) + 0.1))
    bottom = rng.uniform(1.8, 2.8)
    y = cam_h - bottom - h / 2
    yaw = np.deg2rad(rng.uniform(-p.max_yaw_deg, p.max_yaw_deg))
    centre = np.array([x, y, z])
    box = _sign_box(calib, (p.width, p.height), shape, centre, w, h, yaw)
    if box is None:
        return None
    pad = 4
    for other in taken:
        if box[0] - pad < other[2] and other[0] < box[2] + pad and box[1] - pad < other[3] and other[1] < box[3] + pad:
            return None
    fill, border = _FACE[shape]
    if p.inverted_faces > 0 and rng.random() < p.inverted_faces:  # white plates with a coloured border
        fill, border = border, fill
    patches = _sign_and_pole(shape, centre, w, h, yaw, p.thickness_m, cam_h, k, fill, border, int(rng.integers(1 << 30)))
    truth = {"cls": shape, "u1": box[0], "v1": box[1], "u2": box[2], "v2": box[3], "x": x, "y": y, "z": z,
             "w": w, "h": h, "t": p.thickness_m, "yaw": float(yaw)}
    taken.append(box)
    return patches, truth


def _plate_axis(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), 0, -np.sin(yaw)])


def _sign_box(calib: StereoCalib, size: tuple[int, int], shape: str, centre: np.ndarray, w: float, h: float,
              yaw: float) -> np.ndarray | None:
    """The plate's 2D box in the left image (u1, v1, u2, v2), None if it leaves either image."""
    ax_u, ax_v = _plate_axis(yaw), np.array([0.0, -1.0, 0.0])  # plate "up" is -y in the camera frame
    pts = centre + shape_outline(shape)[:, :1] * ax_u * w / 2 + shape_outline(shape)[:, 1:] * ax_v * h / 2
    if (pts[:, 2] <= 0.5).any():
        return None
    uv = np.concatenate([project(calib.P2, pts), project(calib.P3, pts)])
    if uv[:, 0].min() < 2 or uv[:, 0].max() > size[0] - 3 or uv[:, 1].min() < 2 or uv[:, 1].max() > size[1] - 3:
        return None
    return np.concatenate([project(calib.P2, pts).min(0), project(calib.P2, pts).max(0)])


def _sign_and_pole(shape: str, centre: np.ndarray, w: float, h: float, yaw: float, thickness: float, cam_h: float,
                   k: int, fill: tuple, border: tuple, seed: int) -> list[Patch]:
    """The plate (camera frame) and its pole down to the road, the pole facing the camera."""
    normal = np.array([np.sin(yaw), 0, np.cos(yaw)])
    plate = Patch(centre, _plate_axis(yaw), np.array([0.0, -1.0, 0.0]), w / 2, h / 2, shape, "sign", sign=k,
                  colour=fill, border=border, seed=seed)
    pole_top = centre + normal * (thickness + 0.03)
    pole_len = cam_h - pole_top[1]
    view = pole_top / np.linalg.norm(pole_top)
    pole_u = np.cross(np.array([0.0, -1.0, 0.0]), view)
    pole_u /= np.linalg.norm(pole_u)
    pole = Patch(pole_top + np.array([0, pole_len / 2, 0]), pole_u, np.array([0.0, -1.0, 0.0]), 0.04, pole_len / 2,
                 "rectangle", "pole", colour=(150, 150, 155))
    return [plate, pole]


def lidar_scan(patches: list[Patch], rng: np.random.Generator, sigma_m: float = 0.02) -> np.ndarray:
    """A 96-beam scan (+15 to -25 deg, 0.42 deg apart, like current 128-beam units; an HDL-64's +2 deg top
    beam passes over near signs) of the patches: (N, 4) x, y, z, reflectance in the LiDAR frame."""
    elev = np.deg2rad(np.linspace(15.0, -25.0, 96))
    azim = np.deg2rad(np.arange(-45.0, 45.0, 0.09))
    ee, aa = np.meshgrid(elev, azim, indexing="ij")
    d_velo = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)
    t, idx = cast(patches, VELO_IN_CAM, d_velo @ VELO_R.T)
    ok = np.isfinite(t) & (t < 120)
    r = t[ok] + rng.normal(0, sigma_m, ok.sum())
    pts = d_velo[ok] * r[:, None]
    refl = np.where(np.array([p.kind == "sign" for p in patches])[idx[ok]], 0.9, 0.2)
    return np.hstack([pts, refl[:, None]]).astype(np.float32)


def make_sign_scenes(params: SignSceneParams, out_dir: Path) -> list[dict]:
    """Write `n_frames` stereo scenes under out_dir in the KITTI layout; returns the truth rows."""
    if params.n_frames < 1 or params.supersample < 1 or params.width < 64 or params.height < 48:
        raise StageError("signs synth: need n_frames >= 1, supersample >= 1 and at least 64x48 pixels")
    if not 0 < params.min_range_m < params.max_range_m:
        raise StageError("signs synth: need 0 < min_range_m < max_range_m")
    bg = KittiStereo.open(params.backgrounds) if params.backgrounds else None
    bg_frames = bg.frames() if bg else []
    rng = np.random.default_rng(params.seed)
    noise = _Noise(rng)
    subs = ("image_2", "image_3", "calib", "label_2", "masks_2") + ((), ("depth_2",))[not bg]
    for sub in subs + (("velodyne",) if params.lidar else ()):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    truth: list[dict] = []
    for f in range(params.n_frames):
        frame = f"{f:06d}"
        imgs = None
        if bg:
            src = bg_frames[int(rng.integers(len(bg_frames)))]
            imgs = (bg.image(src, 2), bg.image(src, 3))
            calib = bg.calib(src)
            calib = StereoCalib(calib.P2, calib.P3, np.eye(3), stereo_calib(params).Tr_velo_to_cam)
            hgt, wid = imgs[0].shape[:2]
        else:
            calib, hgt, wid = stereo_calib(params), params.height, params.width
        scene_p = SignSceneParams(**{**asdict(params), "width": wid, "height": hgt})
        cam_h = params.camera_height_m * rng.uniform(0.97, 1.03)
        patches = [] if bg else _background_patches(rng, cam_h)
        taken: list[np.ndarray] = []
        rows = []
        for _ in range(params.signs_per_frame * 30):
            if len(rows) == params.signs_per_frame:
                break
            made = _sign_patches(rng, scene_p, calib, cam_h, taken, len(rows))
            if made:
                patches.extend(made[0])
                rows.append({"frame": frame, "sign_id": len(rows), **made[1]})
        left, labels, depth = render(patches, calib.P2, wid, hgt, params.supersample, noise, imgs[0] if imgs else None,
                                       params.sign_supersample)
        right, _, _ = render(patches, calib.P3, wid, hgt, params.supersample, noise, imgs[1] if imgs else None,
                             params.sign_supersample)
        for r in rows:
            r["mask_pixels"] = int((labels == r["sign_id"] + 1).sum())
        cv2.imwrite(str(out_dir / "image_2" / f"{frame}.png"), left)
        cv2.imwrite(str(out_dir / "image_3" / f"{frame}.png"), right)
        cv2.imwrite(str(out_dir / "masks_2" / f"{frame}.png"), labels)
        if not bg:  # depth truth (KITTI style: uint16, metres x 256); with real backgrounds it is unknown
            cv2.imwrite(str(out_dir / "depth_2" / f"{frame}.png"), np.clip(depth * 256, 0, 65535).astype(np.uint16))
        write_calib(out_dir / "calib" / f"{frame}.txt", calib)
        write_labels(out_dir / "label_2" / f"{frame}.txt", rows)
        if params.lidar:
            write_velodyne(out_dir / "velodyne" / f"{frame}.bin", lidar_scan(patches, rng))
        truth.extend(rows)
    write_table(out_dir / "signs_truth.parquet", truth, meta={"generator": "stages.synth.signs", **asdict(params)})
    (out_dir / "scene.json").write_text(json.dumps(asdict(params), indent=2))
    return truth


@dataclass(frozen=True)
class RouteSign:
    """A sign standing beside a straight road, in the route's world frame (KITTI camera frame of the first
    frame: x right, y down, z ahead); `height_m` 0: the shape's own aspect (rectangles 0.7 of the width)."""

    shape: str
    x: float
    z: float
    bottom_m: float = 2.2  # plate's lower edge above the road
    width_m: float = 0.7
    height_m: float = 0.0
    yaw_deg: float = 0.0


def make_sign_route(params: SignSceneParams, signs: list[RouteSign], out_dir: Path, step_m: float = 2.0
                    ) -> list[dict]:
    """A drive down a straight road past fixed signs: `n_frames` stereo frames `step_m` apart in the KITTI
    layout, their camera-to-world poses (poses.txt, KITTI odometry format with a time column), each frame's
    camera-frame truth (signs_truth.parquet, as make_sign_scenes) and the signs in the world
    (signs_world.parquet). A second survey of the same route is the same call with its signs edited."""
    if params.n_frames < 1 or params.supersample < 1 or step_m <= 0:
        raise StageError("signs synth: need n_frames >= 1, supersample >= 1 and step_m > 0")
    rng = np.random.default_rng(params.seed)
    noise = _Noise(rng)
    calib = stereo_calib(params)
    cam_h = params.camera_height_m
    world = _background_patches(rng, cam_h)
    placed = []
    for k, s in enumerate(signs):
        if s.shape not in SHAPES:
            raise StageError(f"signs synth: shape {s.shape!r} is not one of {', '.join(SHAPES)}")
        h = s.height_m or {"rectangle": 0.7 * s.width_m, "triangle": s.width_m * np.sqrt(3) / 2}.get(s.shape, s.width_m)
        placed.append((k, s, h, np.array([s.x, cam_h - s.bottom_m - h / 2, s.z]), int(rng.integers(1 << 30))))
    for sub in ("image_2", "image_3", "calib", "label_2", "masks_2", "depth_2"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    truth, poses = [], []
    for f in range(params.n_frames):
        frame, cam = f"{f:06d}", np.array([0.0, 0.0, step_m * f])
        patches = [Patch(**{**vars(q), "origin": q.origin - cam}) for q in world]
        rows = []
        for k, s, h, centre, seed in placed:
            yaw = np.deg2rad(s.yaw_deg)
            box = _sign_box(calib, (params.width, params.height), s.shape, centre - cam, s.width_m, h, yaw)
            if box is None or centre[2] - cam[2] < params.min_range_m:
                continue
            fill, border = _FACE[s.shape]
            patches.extend(_sign_and_pole(s.shape, centre - cam, s.width_m, h, yaw, params.thickness_m, cam_h, k,
                                          fill, border, seed))
            x, y, z = centre - cam
            rows.append({"frame": frame, "sign_id": k, "cls": s.shape, "u1": box[0], "v1": box[1], "u2": box[2],
                         "v2": box[3], "x": x, "y": y, "z": z, "w": s.width_m, "h": h, "t": params.thickness_m,
                         "yaw": float(yaw)})
        left, labels, depth = render(patches, calib.P2, params.width, params.height, params.supersample, noise,
                                     sign_ss=params.sign_supersample)
        right, _, _ = render(patches, calib.P3, params.width, params.height, params.supersample, noise,
                             sign_ss=params.sign_supersample)
        for r in rows:
            r["mask_pixels"] = int((labels == r["sign_id"] + 1).sum())
        cv2.imwrite(str(out_dir / "image_2" / f"{frame}.png"), left)
        cv2.imwrite(str(out_dir / "image_3" / f"{frame}.png"), right)
        cv2.imwrite(str(out_dir / "masks_2" / f"{frame}.png"), labels)
        cv2.imwrite(str(out_dir / "depth_2" / f"{frame}.png"), np.clip(depth * 256, 0, 65535).astype(np.uint16))
        write_calib(out_dir / "calib" / f"{frame}.txt", calib)
        write_labels(out_dir / "label_2" / f"{frame}.txt", rows)
        poses.append(" ".join(f"{v:.9g}" for v in [0.1 * f, *np.hstack([np.eye(3), cam[:, None]]).ravel()]))
        truth.extend(rows)
    (out_dir / "poses.txt").write_text("\n".join(poses) + "\n")
    write_table(out_dir / "signs_truth.parquet", truth, meta={"generator": "stages.synth.signs.make_sign_route"})
    write_table(out_dir / "signs_world.parquet",
                [{"sign_id": k, "cls": s.shape, "x": float(c[0]), "y": float(c[1]), "z": float(c[2]), "w": s.width_m,
                  "h": h, "yaw": float(np.deg2rad(s.yaw_deg)),
                  "n_frames": sum(r["sign_id"] == k for r in truth)} for k, s, h, c, _ in placed])
    return truth
