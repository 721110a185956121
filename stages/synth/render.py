"""Render a survey drive through a RoadScene: a pinhole camera moving along the road centreline.

Each pixel is one ray cast into the scene mesh (open3d RaycastingScene, built once per drive);
ground hits take the scene's albedo baked into a 2 cm road-coordinate raster and filtered over
the pixel's footprint (GroundTexture: mip-mapped, a few taps along the long axis), with the hit's
(s, t) blended from its triangle's corners; objects (cars, poles, plants) take the scene's albedo
at the hit point. Lambert shading from the mesh normals is view-independent, so multi-view
photometric consistency holds. Two frames render at once on a thread pool. Poses and intrinsics
are exact: they are the truth the SfM, dense and scale stages are measured against.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

SUN = np.array([0.35, -0.25, 0.90]) / np.linalg.norm([0.35, -0.25, 0.90])
SKY_TOP = np.array([120.0, 160.0, 215.0])
SKY_HORIZON = np.array([200.0, 215.0, 230.0])
# an overcast sky: grey, brighter towards the horizon, no blue to tell its mirror image from the road by
OVERCAST_TOP = np.array([168.0, 172.0, 178.0])
OVERCAST_HORIZON = np.array([212.0, 213.0, 215.0])
RENDER_THREADS = 2
ASPHALT_MEAN = np.array([92.0, 92.0, 94.0], np.float32)  # about the mean of the scene's asphalt albedo
# the road ahead of a drive's last camera that its figures count (the coverage reach): the scene must hold it,
# or the world's edge, where the road and its texture stop, is densified as a row of holes across the road
VIEW_AHEAD_M = 8.0


@dataclass(frozen=True)
class RenderParams:
    width: int = 640
    height: int = 360
    fps: float = 30.0
    duration_s: float = 10.0
    speed_mps: float = 5.0
    start_s: float = 3.0  # distance along the road at the first frame
    camera_height_m: float = 1.5  # above the road surface under the camera
    pitch_deg: float = -15.0  # to the road under the car (the car pitches with the grade); negative looks down
    lateral_offset_m: float = -0.6  # from the centreline, + is left (right lane, clear of parked cars)
    hfov_deg: float = 70.0
    mesh_res_m: float = 0.05
    noise_sigma: float = 1.0  # sensor noise, grey levels
    texture_res_m: float = 0.02  # ground albedo raster for filtered texture lookups
    texture_ahead_m: float = 40.0  # the raster covers the drive and this far beyond it
    crf: int = 16
    seed: int = 0
    # traps of real footage, all off by default (the drives rendered before are unchanged):
    backdrop: bool = False  # a city skyline at infinity on the horizon: strong corners that never move
    letterbox_px: int = 0  # black bars of this height above and below the picture (the video is taller)
    watermark: str = ""  # text burnt in at a fixed place: in the lower bar when letterboxed, else bottom right
    water_mirror: bool = False  # standing water mirrors the sky and what stands around it (else a dark surface)
    overcast: bool = False  # a grey sky (mirrored grey in standing water) instead of a blue one
    asphalt_contrast: float = 1.0  # the carriageway's grain and blotches at this share of their contrast (paint kept)
    bonnet_px: int = 0  # the car's bonnet over the bottom of the picture, this many rows high at its middle
    shake_blur_px: float = 0.0  # a random quarter of the frames smeared by camera shake over this many pixels


def intrinsics(p: RenderParams) -> dict:
    """Pinhole intrinsics, COLMAP pixel convention (pixel (0,0) covers [0,1]x[0,1])."""
    fx = p.width / 2 / np.tan(np.radians(p.hfov_deg) / 2)
    return {"fx": float(fx), "fy": float(fx), "cx": p.width / 2, "cy": p.height / 2,
            "width": p.width, "height": p.height}


def video_intrinsics(p: RenderParams) -> dict:
    """Intrinsics of the video frame as written (the picture's, moved down by a letterbox bar)."""
    intr = intrinsics(p)
    if p.letterbox_px:
        intr.update(cy=intr["cy"] + p.letterbox_px, height=p.height + 2 * p.letterbox_px)
    return intr


def _skyline(direction: np.ndarray) -> np.ndarray:
    """Colours of a city skyline at infinity along world ray directions (N, 3); NaN above the roofs.

    Blocks of buildings over 360 degrees of azimuth, up to ~4 degrees above the horizon, with a
    grid of lit windows: high-contrast corners whose image position depends on the camera's
    rotation only, never on where it is.
    """
    az = np.arctan2(direction[:, 1], direction[:, 0])
    el = np.arcsin(np.clip(direction[:, 2] / np.linalg.norm(direction, axis=1), -1, 1))
    block = np.floor((az + np.pi) / np.radians(2.5)).astype(np.int64)
    roof = np.radians(1.0 + 3.0 * ((block * 7919) % 97) / 96.0)
    col = np.full((len(az), 3), np.nan, np.float32)
    inside = (el < roof) & (el > -np.radians(2.0))
    shade = 60.0 + 60.0 * ((block * 104729) % 5) / 4.0
    win = ((np.floor(el / np.radians(0.35)) % 2 == 0)
           & (np.floor((az + np.pi) / np.radians(0.3)) % 3 == 1))
    grey = np.where(win, 235.0, shade)
    col[inside] = np.column_stack([grey, grey * 0.95, grey * 0.85])[inside]
    return col


def bonnet(img: np.ndarray, rows: int) -> np.ndarray:
    """The car's bonnet over the bottom of the picture: a dark, smoothly shaded body whose top edge bows up to
    `rows` at the middle, with a static highlight along it. Never moves: a static overlay to be masked."""
    h, w = img.shape[:2]
    x = (np.arange(w) + 0.5) / w - 0.5
    edge = h - rows * (1.0 - 1.6 * x ** 2)  # top edge per column
    v = np.arange(h)[:, None] + 0.5
    below = v - edge[None, :]
    inside = below >= 0
    shade = 45.0 + 25.0 * np.exp(-below / max(rows, 1) * 3.0) + 70.0 * np.exp(-((below - 0.18 * rows) / 2.5) ** 2)
    body = np.stack([shade * 0.9, shade * 0.95, shade * 1.05], -1)
    return np.where(inside[..., None], np.clip(body, 0, 255), img).astype(np.uint8)


def shake(img: np.ndarray, p: RenderParams, frame: int) -> np.ndarray:
    """Camera shake in one frame of four (seeded per frame): a linear smear of `shake_blur_px` at a random angle."""
    rng = np.random.default_rng([p.seed, frame, 31])
    if rng.uniform() >= 0.25:
        return img
    n = max(3, int(round(p.shake_blur_px)) | 1)
    kernel = np.zeros((n, n), np.float32)
    kernel[n // 2] = 1.0
    rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
    kernel = cv2.warpAffine(kernel, rot, (n, n))
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def overlay(img: np.ndarray, p: RenderParams) -> np.ndarray:
    """The rendered picture as a badly prepared clip shows it: a bonnet in view, letterbox bars, a watermark."""
    if p.bonnet_px:
        img = bonnet(img, p.bonnet_px)
    if p.letterbox_px:
        img = np.pad(img, ((p.letterbox_px, p.letterbox_px), (0, 0), (0, 0)))
    if p.watermark:  # white text with a dark outline, as broadcasters and dash cams burn them in
        h, w = img.shape[:2]
        scale = max(0.45, w / 1000)
        (tw, th), _ = cv2.getTextSize(p.watermark, cv2.FONT_HERSHEY_SIMPLEX, scale, 2)
        y = h - max(3, (p.letterbox_px - th) // 2) if p.letterbox_px else h - 10
        img = np.ascontiguousarray(img)
        for colour, thickness in (((20, 20, 20), 5), ((235, 235, 235), 2)):
            cv2.putText(img, p.watermark, (w - tw - 12, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness,
                        cv2.LINE_AA)
    return img


def n_frames(p: RenderParams) -> int:
    return int(round(p.duration_s * p.fps))


def camera_poses(scene, p: RenderParams) -> list[dict]:
    """Per-frame exact camera pose: cam_from_world (quaternion + t) and camera centre, OpenCV axes."""
    from scipy.spatial.transform import Rotation

    t = np.arange(n_frames(p)) / p.fps
    s = p.start_s + p.speed_mps * t
    if len(s) and s[-1] + VIEW_AHEAD_M > scene.s_max:
        raise ValueError(f"the drive ends at s={s[-1]:.1f} m, within {VIEW_AHEAD_M:g} m of the road's end "
                         f"(s={scene.s_max:g} m): lengthen the road (length_m, margin_m) or start or stop sooner")
    cl_x, cl_y, heading = scene.centerline(s)
    x, y = scene.to_world(s, np.full_like(s, p.lateral_offset_m))
    z = scene.height(x, y) + p.camera_height_m
    intr = intrinsics(p)
    # the camera is mounted on a car, which pitches with the road: its pitch is to the line between the wheels
    wheelbase = 2.7
    ahead = scene.undamaged_height(*scene.to_world(s + wheelbase / 2, np.full_like(s, p.lateral_offset_m)))
    behind = scene.undamaged_height(*scene.to_world(s - wheelbase / 2, np.full_like(s, p.lateral_offset_m)))
    grade = np.arctan((ahead - behind) / wheelbase)
    pitch = np.radians(p.pitch_deg)
    rows = []
    for i in range(len(t)):
        level = np.array([np.cos(heading[i]), np.sin(heading[i]), 0.0])
        f = np.cos(grade[i]) * level + np.array([0.0, 0.0, np.sin(grade[i])])
        up = np.cross(np.cross(f, [0.0, 0.0, 1.0]), f)
        z_axis = np.cos(pitch) * f + np.sin(pitch) * up
        y_axis = np.sin(pitch) * f - np.cos(pitch) * up
        x_axis = np.cross(y_axis, z_axis)
        R_wc = np.column_stack([x_axis, y_axis, z_axis])
        C = np.array([x[i], y[i], z[i]])
        R_cw = R_wc.T
        tcw = -R_cw @ C
        qx, qy, qz, qw = Rotation.from_matrix(R_cw).as_quat()
        rows.append({"frame": i, "t_s": float(t[i]), "s_m": float(s[i]), "qw": qw, "qx": qx, "qy": qy, "qz": qz,
                     "tx": tcw[0], "ty": tcw[1], "tz": tcw[2], "cx": C[0], "cy": C[1], "cz": C[2],
                     "fx": intr["fx"], "fy": intr["fy"], "ppx": intr["cx"], "ppy": intr["cy"],
                     "width": p.width, "height": p.height})
    return rows


class Renderer:
    """Holds the ray-casting scene so that frames render without rebuilding it."""

    def __init__(self, scene, p: RenderParams):
        import open3d as o3d

        self.scene, self.p = scene, p
        self.sky_colours = (OVERCAST_TOP, OVERCAST_HORIZON) if p.overcast else (SKY_TOP, SKY_HORIZON)
        verts, tris, _, owner = scene.mesh_parts(p.mesh_res_m)
        self.texture = _drive_texture(scene, p)
        self.on_ground = np.asarray(owner) < 0
        self.on_water = np.zeros(len(self.on_ground), bool)  # ground triangles lying on standing water
        if p.water_mirror:
            wet = np.isfinite(scene.water_surface(verts[:, 0], verts[:, 1]))
            self.on_water = self.on_ground & wet[np.asarray(tris)].all(1)
        # road coordinates of every vertex: a ground hit's (s, t) is the barycentric blend of its
        # triangle's (the map is affine to ~1e-5 m over a mesh cell), no per-hit Newton solve
        tex, tris = self.texture, np.asarray(tris, np.int64)
        vuv = (np.column_stack(scene.to_road(verts[:, 0], verts[:, 1])) - (tex.s0, tex.t0)) / tex.res
        o = vuv[tris[:, 0]]  # per triangle: texel coords of corner 0 and the two edges, one gather per hit
        self.tri_uv = np.concatenate([o, vuv[tris[:, 1]] - o, vuv[tris[:, 2]] - o], 1).astype(np.float32)
        self.uv_zero = ((0.0 - tex.s0) / tex.res, (0.0 - tex.t0) / tex.res)  # road (0, 0): off-scene pixels
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(np.asarray(verts, np.float32)),
                              o3d.core.Tensor(np.asarray(tris, np.uint32)))
        intr = intrinsics(p)
        u, v = np.meshgrid(np.arange(p.width) + 0.5, np.arange(p.height) + 0.5)
        self.rays_cam = np.stack([(u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"],
                                  np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
        rows = np.arange(p.height)[:, None] / max(p.height - 1, 1)
        top, horizon = self.sky_colours
        sky = (horizon + (top - horizon) * (1 - rows)).astype(np.float32)
        self.sky = np.broadcast_to(sky[:, None, :], (p.height, p.width, 3)).reshape(-1, 3)
        self.timings = {"raycast_s": 0.0, "shade_s": 0.0}  # summed over frames (and threads)
        self._lock = threading.Lock()

    def render(self, pose: dict) -> np.ndarray:
        """One RGB uint8 frame for a pose row from `camera_poses`."""
        import open3d as o3d
        from scipy.spatial.transform import Rotation

        p = self.p
        R_wc = Rotation.from_quat([pose["qx"], pose["qy"], pose["qz"], pose["qw"]]).as_matrix().T
        C = np.array([pose["cx"], pose["cy"], pose["cz"]])
        rays = np.empty((len(self.rays_cam), 6), np.float32)  # per call: frames render on two threads
        rays[:, :3] = C
        R = R_wc.astype(np.float32)  # broadcast products: a (N,3)x(3,3) BLAS call is slow under load
        rc = self.rays_cam
        rays[:, 3:] = rc[:, :1] * R[:, 0] + rc[:, 1:2] * R[:, 1] + R[:, 2]
        t0 = time.perf_counter()
        ans = self.rc.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t1 = time.perf_counter()
        t_hit = ans["t_hit"].numpy()
        hit = np.flatnonzero(np.isfinite(t_hit))
        normals = ans["primitive_normals"].numpy()[hit]
        prim = ans["primitive_ids"].numpy()[hit]
        ground = self.on_ground[prim]
        obj = np.flatnonzero(~ground)
        st = np.empty((len(hit), 2), np.float32)  # texel coordinates in the ground raster
        T = self.tri_uv[prim[ground]]
        uv = ans["primitive_uvs"].numpy()[hit[ground]]
        st[ground] = T[:, :2] + uv[:, :1] * T[:, 2:4] + uv[:, 1:] * T[:, 4:]
        col = np.empty((len(hit), 3), np.float32)
        if len(obj):  # objects carry the scene's own surface texture (plain colours give no features)
            xyz = C + rays[hit[obj], 3:] * t_hit[hit[obj], None].astype(np.float64)
            tex = self.texture
            st[obj] = (np.column_stack(self.scene.to_road(xyz[:, 0], xyz[:, 1])) - (tex.s0, tex.t0)) / tex.res
            col[obj] = self.scene.albedo(xyz)
        col[ground] = self._ground_colour(st, hit, ground)
        mirror = np.flatnonzero(self.on_water[prim])
        if len(mirror):
            col[mirror] = self._reflection(C + rays[hit[mirror], 3:] * t_hit[hit[mirror], None], rays[hit[mirror], 3:])
        normals *= np.where(normals[:, 2:3] < 0, -1.0, 1.0).astype(np.float32)  # light the visible side
        lit = normals[:, 0] * SUN[0] + normals[:, 1] * SUN[1] + normals[:, 2] * SUN[2]
        shade = 0.55 + 0.45 * np.clip(lit, 0, 1)
        img = self.sky.copy()
        if p.backdrop:
            sky = np.flatnonzero(~np.isfinite(t_hit))
            far = _skyline(rays[sky, 3:])
            seen = np.isfinite(far[:, 0])
            img[sky[seen]] = far[seen]
        img[hit] = col * shade[:, None]
        if p.noise_sigma > 0:
            rng = np.random.default_rng([p.seed, int(pose.get("frame", 0))])  # per frame: order-free
            img += p.noise_sigma * rng.standard_normal(img.shape, dtype=np.float32)
        img = np.clip(img, 0, 255).astype(np.uint8).reshape(p.height, p.width, 3)
        if p.shake_blur_px > 0:
            img = shake(img, p, int(pose.get("frame", 0)))
        img = overlay(img, p)
        with self._lock:
            self.timings["raycast_s"] += t1 - t0
            self.timings["shade_s"] += time.perf_counter() - t1
        return img

    def _reflection(self, xyz: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Colour of still water at xyz seen along `direction`: 85% the mirror image of what the reflected ray
        meets (the sky, the skyline, a car or a pole: nothing of the water's own, and it moves with the
        viewpoint), 15% dark water. Divided by the shading the caller applies to the flat surface."""
        import open3d as o3d

        d = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        d[:, 2] = np.abs(d[:, 2])  # mirrored in the horizontal surface: the ray goes up again
        rays = np.column_stack([xyz + 1e-3 * d, d]).astype(np.float32)
        ans = self.rc.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        el = np.arcsin(np.clip(d[:, 2], 0, 1))
        seen = np.clip(el / np.radians(30.0), 0, 1)[:, None]
        top, horizon = self.sky_colours
        out = (horizon + (top - horizon) * seen).astype(np.float32)
        if self.p.backdrop:
            far = _skyline(d)
            ok = np.isfinite(far[:, 0])
            out[ok] = far[ok]
        hit = np.flatnonzero(np.isfinite(t_hit))
        if len(hit):
            p_hit = rays[hit, :3].astype(np.float64) + d[hit] * t_hit[hit, None]
            normals = ans["primitive_normals"].numpy()[hit]
            lit = np.clip(np.abs(normals @ SUN.astype(np.float32)), 0, 1)
            out[hit] = self.scene.albedo(p_hit) * (0.55 + 0.45 * lit)[:, None]
        flat_shade = 0.55 + 0.45 * SUN[2]
        return (0.85 * out + 0.15 * np.array([40.0, 48.0, 58.0], np.float32)) / flat_shade

    def _ground_colour(self, st_hit, hit, ground) -> np.ndarray:
        """Ground albedo filtered over each pixel's footprint, taken from neighbouring rays' hits."""
        p = self.p
        st = np.empty((p.height * p.width, 2), np.float32)
        st[:] = self.uv_zero
        st[hit] = st_hit
        st = st.reshape(p.height, p.width, 2)
        gx, gy = np.gradient(st, axis=1), np.gradient(st, axis=0)
        sel = hit[ground]
        return self.texture.sample_texels(st.reshape(-1, 2)[sel], gx.reshape(-1, 2)[sel], gy.reshape(-1, 2)[sel])


def _drive_texture(scene, p: RenderParams) -> GroundTexture:
    """Texture raster over the stretch of road the drive can see."""
    s_end = p.start_s + p.speed_mps * p.duration_s + p.texture_ahead_m
    s_range = (p.start_s - 5, max(min(s_end, scene.s_max + 1.0), p.start_s))  # no texels past the road's end
    return GroundTexture(scene, s_range, (-scene.t_extent, scene.t_extent), p.texture_res_m, p.asphalt_contrast)


class GroundTexture:
    """The scene's ground albedo baked into a road-coordinate (s, t) raster with a mip pyramid.

    Point-sampling the procedural albedo aliases its millimetre grain differently in every view,
    which breaks the photometric consistency SfM and dense matching rely on (and no real camera
    does it: a pixel integrates its footprint). Baking the albedo at `res` and filtering it over
    each pixel's footprint (trilinear mip-mapping with a few taps along the footprint's long axis,
    as GPU texture units do) gives images that agree between views.
    """

    TAPS = 4

    def __init__(self, scene, s_range: tuple[float, float], t_range: tuple[float, float], res: float,
                 contrast: float = 1.0):
        self.res = res
        self.s0, self.t0 = s_range[0], t_range[0]
        S, T = np.meshgrid(np.arange(s_range[0], s_range[1], res) + res / 2,
                           np.arange(t_range[0], t_range[1], res) + res / 2)
        from concurrent.futures import ThreadPoolExecutor

        def bake(rows: slice) -> np.ndarray:
            s, t = S[rows].ravel(), T[rows].ravel()
            x, y = scene.to_world(s, t)
            z = scene.water_surface(x, y)  # NaN off water, where the albedo ignores z
            rgb = scene.ground_albedo_st(s, t, x, y, z).astype(np.float32)
            if contrast != 1.0:  # worn, dusty asphalt: the grain fades, the paint stays
                grey = rgb.mean(1)
                fade = (np.abs(t) <= scene.half_width) & (grey < 180.0)
                rgb[fade] = ASPHALT_MEAN + contrast * (rgb[fade] - ASPHALT_MEAN)
            return rgb.reshape(S[rows].shape + (3,))

        step = max(1, -(-S.shape[0] // 8))  # row blocks on two threads (numpy releases the GIL)
        with ThreadPoolExecutor(max_workers=2) as pool:
            blocks = list(pool.map(bake, [slice(i, i + step) for i in range(0, S.shape[0], step)]))
        self.levels = [np.concatenate(blocks, 0)]
        while min(self.levels[-1].shape[:2]) >= 4 and len(self.levels) < 10:
            a = self.levels[-1]
            h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
            a = a[:h, :w]
            self.levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))

    def _bilinear(self, lv: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear lookups in level lv at (u, v), in units of the full-resolution texel from (s0, t0)."""
        img = self.levels[lv]
        scale = np.float32(2.0 ** -lv)
        u = np.clip(u * scale - 0.5, 0, img.shape[1] - 1.001)
        v = np.clip(v * scale - 0.5, 0, img.shape[0] - 1.001)
        if max(img.shape[:2]) < 32000:  # cv2.remap's size limit (SHRT_MAX)
            n, w = len(u), 4096
            rows = -(-n // w)
            mu, mv = np.zeros(rows * w, np.float32), np.zeros(rows * w, np.float32)
            mu[:n], mv[:n] = u, v
            out = cv2.remap(img, mu.reshape(rows, w), mv.reshape(rows, w), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
            return out.reshape(-1, 3)[:n]
        i, j = v.astype(np.int64), u.astype(np.int64)
        fu, fv = (u - j)[:, None], (v - i)[:, None]
        return ((img[i, j] * (1 - fu) + img[i, j + 1] * fu) * (1 - fv)
                + (img[i + 1, j] * (1 - fu) + img[i + 1, j + 1] * fu) * fv)

    def sample(self, st: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Colour at road coordinates st whose pixel footprints span gx, gy (metres per pixel)."""
        return self.sample_texels(((st - (self.s0, self.t0)) / self.res).astype(np.float32),
                                  (gx / self.res).astype(np.float32), (gy / self.res).astype(np.float32))

    def sample_texels(self, st: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """`sample` in float32 texel units: st from the raster origin (s0, t0), footprints in texels."""
        n_lv = len(self.levels)
        lx, ly = np.hypot(gx[:, 0], gx[:, 1]), np.hypot(gy[:, 0], gy[:, 1])
        major = np.where((lx >= ly)[:, None], gx, gy)
        size = np.maximum(np.maximum(lx, ly) / self.TAPS, np.minimum(lx, ly))
        lod = np.clip(np.log2(np.maximum(size, 1e-9)), 0, n_lv - 1.001)
        lo = lod.astype(np.int64)
        frac = (lod - lo)[:, None]
        out = np.empty((len(st), 3), np.float32)
        offsets = ((np.arange(self.TAPS, dtype=np.float32) + 0.5) / self.TAPS - 0.5)
        for lv in np.flatnonzero(np.bincount(lo, minlength=n_lv)):
            idx = np.flatnonzero(lo == lv)
            pts = st[idx][None] + offsets[:, None, None] * major[idx][None]  # (taps, n, 2)
            u, v = pts[..., 0].ravel(), pts[..., 1].ravel()
            a = self._bilinear(lv, u, v).reshape(self.TAPS, len(idx), 3).sum(0)
            b = self._bilinear(min(lv + 1, n_lv - 1), u, v).reshape(self.TAPS, len(idx), 3).sum(0)
            f = frac[idx]
            out[idx] = ((1 - f) * a + f * b) / self.TAPS
        return out


def render_frames(scene, p: RenderParams, poses: list[dict] | None = None,
                  timings: dict | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """(t_s, RGB frame) per pose; `timings`, when given, is updated with the renderer's parts."""
    t0 = time.perf_counter()
    renderer = Renderer(scene, p)
    if timings is not None:
        timings["render_setup_s"] = time.perf_counter() - t0
        renderer.timings = timings
        timings.update(raycast_s=0.0, shade_s=0.0)
    # two frames in flight: numpy, cv2 and open3d release the GIL, so shading uses both cores
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=RENDER_THREADS) as pool:
        pending: deque = deque()
        for pose in poses or camera_poses(scene, p):
            pending.append((pose["t_s"], pool.submit(renderer.render, pose)))
            if len(pending) > RENDER_THREADS:
                t_s, fut = pending.popleft()
                yield t_s, fut.result()
        while pending:
            t_s, fut = pending.popleft()
            yield t_s, fut.result()


def write_video(path: str | os.PathLike, frames: Iterator[np.ndarray], fps: float, crf: int = 16,
                timings: dict | None = None, preset: str = "ultrafast") -> Path:
    """H.264 MP4 through PyAV, atomically; frames are RGB uint8 of equal size (`timings`: encode_s)."""
    from fractions import Fraction

    import av

    from storage.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as out:
            stream, encode_s = None, 0.0
            for rgb in frames:
                if stream is None:
                    stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                    stream.width, stream.height = rgb.shape[1], rgb.shape[0]
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf), "preset": preset}  # ultrafast: same PSNR at this crf, 3x faster
                t0 = time.perf_counter()
                for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                    out.mux(packet)
                encode_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            if stream is not None:
                for packet in stream.encode():
                    out.mux(packet)
            encode_s += time.perf_counter() - t0
    if timings is not None:
        timings["encode_s"] = encode_s
    return path
