"""Render a survey drive through a RoadScene: a pinhole camera moving along the road centreline.

Each pixel is a ray cast into the scene mesh (open3d RaycastingScene); ground hits take the
scene's full-detail procedural albedo at the exact hit point (so texture is not limited by the
mesh resolution), objects (cars, poles, plants) the scene's albedo too, all with view-independent
Lambert shading from the mesh normals
so multi-view photometric consistency holds exactly. Poses and intrinsics are exact: they are
the truth the SfM, dense and scale stages are measured against.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUN = np.array([0.35, -0.25, 0.90]) / np.linalg.norm([0.35, -0.25, 0.90])
SKY_TOP = np.array([120.0, 160.0, 215.0])
SKY_HORIZON = np.array([200.0, 215.0, 230.0])


@dataclass(frozen=True)
class RenderParams:
    width: int = 640
    height: int = 360
    fps: float = 30.0
    duration_s: float = 10.0
    speed_mps: float = 5.0
    start_s: float = 3.0  # distance along the road at the first frame
    camera_height_m: float = 1.5  # above the road surface under the camera
    pitch_deg: float = -15.0  # negative looks down
    lateral_offset_m: float = -0.6  # from the centreline, + is left (right lane, clear of parked cars)
    hfov_deg: float = 70.0
    mesh_res_m: float = 0.05
    noise_sigma: float = 1.0  # sensor noise, grey levels
    texture_res_m: float = 0.02  # ground albedo raster for filtered texture lookups
    texture_ahead_m: float = 40.0  # the raster covers the drive and this far beyond it
    crf: int = 16
    seed: int = 0


def intrinsics(p: RenderParams) -> dict:
    """Pinhole intrinsics, COLMAP pixel convention (pixel (0,0) covers [0,1]x[0,1])."""
    fx = p.width / 2 / np.tan(np.radians(p.hfov_deg) / 2)
    return {"fx": float(fx), "fy": float(fx), "cx": p.width / 2, "cy": p.height / 2,
            "width": p.width, "height": p.height}


def n_frames(p: RenderParams) -> int:
    return int(round(p.duration_s * p.fps))


def camera_poses(scene, p: RenderParams) -> list[dict]:
    """Per-frame exact camera pose: cam_from_world (quaternion + t) and camera centre, OpenCV axes."""
    from scipy.spatial.transform import Rotation

    t = np.arange(n_frames(p)) / p.fps
    s = p.start_s + p.speed_mps * t
    cl_x, cl_y, heading = scene.centerline(s)
    x, y = scene.to_world(s, np.full_like(s, p.lateral_offset_m))
    z = scene.height(x, y) + p.camera_height_m
    intr = intrinsics(p)
    pitch = np.radians(p.pitch_deg)
    rows = []
    for i in range(len(t)):
        f = np.array([np.cos(heading[i]), np.sin(heading[i]), 0.0])
        up = np.array([0.0, 0.0, 1.0])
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
        verts, tris, _, owner = scene.mesh_parts(p.mesh_res_m)
        self.texture = _drive_texture(scene, p)
        self.on_ground = np.asarray(owner) < 0
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(np.asarray(verts, np.float32)),
                              o3d.core.Tensor(np.asarray(tris, np.uint32)))
        intr = intrinsics(p)
        u, v = np.meshgrid(np.arange(p.width) + 0.5, np.arange(p.height) + 0.5)
        self.rays_cam = np.stack([(u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"],
                                  np.ones_like(u)], -1).reshape(-1, 3)
        rows = np.arange(p.height)[:, None] / max(p.height - 1, 1)
        sky = (SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * (1 - rows)).astype(np.float32)
        self.sky = np.broadcast_to(sky[:, None, :], (p.height, p.width, 3)).reshape(-1, 3)
        self.rng = np.random.default_rng(p.seed)

    def render(self, pose: dict) -> np.ndarray:
        """One RGB uint8 frame for a pose row from `camera_poses`."""
        import open3d as o3d
        from scipy.spatial.transform import Rotation

        p = self.p
        R_wc = Rotation.from_quat([pose["qx"], pose["qy"], pose["qz"], pose["qw"]]).as_matrix().T
        C = np.array([pose["cx"], pose["cy"], pose["cz"]])
        dirs = self.rays_cam @ R_wc.T
        rays = np.concatenate([np.broadcast_to(C, dirs.shape), dirs], 1).astype(np.float32)
        ans = self.rc.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        normals = ans["primitive_normals"].numpy()[hit]
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        ground = self.on_ground[prim]
        col = np.empty((len(prim), 3), np.float32)
        col[ground] = self._ground_colour(C, dirs, t_hit, hit, ground)
        if not ground.all():  # objects carry the scene's own surface texture (plain colours give no features)
            col[~ground] = self.scene.albedo(C + dirs[hit][~ground] * t_hit[hit][~ground, None])
        normals *= np.where(normals[:, 2:3] < 0, -1.0, 1.0)  # orientation-free: light the visible side
        shade = 0.55 + 0.45 * np.clip(normals @ SUN, 0, 1)
        img = self.sky.copy()
        img[hit] = col * shade[:, None]
        if p.noise_sigma > 0:
            img += p.noise_sigma * self.rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(img, 0, 255).astype(np.uint8).reshape(p.height, p.width, 3)


    def _ground_colour(self, C, dirs, t_hit, hit, ground) -> np.ndarray:
        """Ground albedo filtered over each pixel's footprint, taken from neighbouring rays' hits."""
        p = self.p
        xyz = C + dirs[hit] * t_hit[hit, None]
        st = np.zeros((p.height * p.width, 2))
        st[hit] = np.column_stack(self.scene.to_road(xyz[:, 0], xyz[:, 1]))
        st = st.reshape(p.height, p.width, 2)
        gx, gy = np.gradient(st, axis=1), np.gradient(st, axis=0)
        sel = hit.reshape(p.height, p.width)
        return self.texture.sample(st[sel][ground], gx[sel][ground], gy[sel][ground])


def _drive_texture(scene, p: RenderParams) -> GroundTexture:
    """Texture raster over the stretch of road the drive can see."""
    s_range = (p.start_s - 5, p.start_s + p.speed_mps * p.duration_s + p.texture_ahead_m)
    return GroundTexture(scene, s_range, (-scene.t_extent, scene.t_extent), p.texture_res_m)


class GroundTexture:
    """The scene's ground albedo baked into a road-coordinate (s, t) raster with a mip pyramid.

    Point-sampling the procedural albedo aliases its millimetre grain differently in every view,
    which breaks the photometric consistency SfM and dense matching rely on (and no real camera
    does it: a pixel integrates its footprint). Baking the albedo at `res` and filtering it over
    each pixel's footprint (trilinear mip-mapping with a few taps along the footprint's long axis,
    as GPU texture units do) gives images that agree between views.
    """

    TAPS = 4

    def __init__(self, scene, s_range: tuple[float, float], t_range: tuple[float, float], res: float):
        self.res = res
        self.s0, self.t0 = s_range[0], t_range[0]
        S, T = np.meshgrid(np.arange(s_range[0], s_range[1], res) + res / 2,
                           np.arange(t_range[0], t_range[1], res) + res / 2)
        x, y = scene.to_world(S.ravel(), T.ravel())
        z = scene.water_surface(x, y)  # NaN off water, where the albedo ignores z
        level = scene.ground_albedo_st(S.ravel(), T.ravel(), x, y, z).astype(np.float32)
        self.levels = [level.reshape(S.shape + (3,))]
        while min(self.levels[-1].shape[:2]) >= 4 and len(self.levels) < 10:
            a = self.levels[-1]
            h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
            a = a[:h, :w]
            self.levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))

    def _bilinear(self, level: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        out = np.empty((len(s), 3), np.float32)
        for lv in np.unique(level):
            m = level == lv
            img = self.levels[lv]
            cell = self.res * 2 ** lv
            u = np.clip((s[m] - self.s0) / cell - 0.5, 0, img.shape[1] - 1.001)
            v = np.clip((t[m] - self.t0) / cell - 0.5, 0, img.shape[0] - 1.001)
            i, j = v.astype(np.int64), u.astype(np.int64)
            fu, fv = (u - j)[:, None], (v - i)[:, None]
            out[m] = ((img[i, j] * (1 - fu) + img[i, j + 1] * fu) * (1 - fv)
                      + (img[i + 1, j] * (1 - fu) + img[i + 1, j + 1] * fu) * fv)
        return out

    def sample(self, st: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Colour at road coordinates st whose pixel footprints span gx, gy (metres per pixel)."""
        lx, ly = np.linalg.norm(gx, axis=1), np.linalg.norm(gy, axis=1)
        major = np.where((lx >= ly)[:, None], gx, gy)
        size = np.maximum(np.maximum(lx, ly) / self.TAPS, np.minimum(lx, ly))
        lod = np.clip(np.log2(np.maximum(size, 1e-9) / self.res), 0, len(self.levels) - 1.001)
        lo = np.floor(lod).astype(np.int64)
        hi = np.minimum(lo + 1, len(self.levels) - 1)
        frac = (lod - lo)[:, None].astype(np.float32)
        out = np.zeros((len(st), 3), np.float32)
        for k in range(self.TAPS):
            pts = st + ((k + 0.5) / self.TAPS - 0.5) * major
            out += (1 - frac) * self._bilinear(lo, pts[:, 0], pts[:, 1]) + frac * self._bilinear(hi, pts[:, 0], pts[:, 1])
        return out / self.TAPS


def render_frames(scene, p: RenderParams, poses: list[dict] | None = None) -> Iterator[tuple[float, np.ndarray]]:
    renderer = Renderer(scene, p)
    for pose in poses or camera_poses(scene, p):
        yield pose["t_s"], renderer.render(pose)


def write_video(path: str | os.PathLike, frames: Iterator[np.ndarray], fps: float, crf: int = 16) -> Path:
    """H.264 MP4 through PyAV, atomically; frames are RGB uint8 of equal size."""
    from fractions import Fraction

    import av

    from storage.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as out:
            stream = None
            for rgb in frames:
                if stream is None:
                    stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                    stream.width, stream.height = rgb.shape[1], rgb.shape[0]
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf), "preset": "veryfast"}
                for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                    out.mux(packet)
            if stream is not None:
                for packet in stream.encode():
                    out.mux(packet)
    return path
