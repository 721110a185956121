"""Sampling a RoadScene as a reconstructed point cloud, the way a survey would see it.

Two sensors:

* "photogrammetry" (default): what SfM/MVS gives from a camera driving along the road. Point
  density falls with lateral distance from the camera path (1 / (1 + (d / falloff)^2)), every
  point carries isotropic Gaussian noise (sigma default 3 mm), a fraction of outliers (default
  1 %: floaters in the air and near-surface blunders), holes where the road is occluded (under
  and behind parked cars, from three viewpoints along the path) or failed to reconstruct
  (dropouts), water either as a flat surface or a hole, and clutter above the road (cars, cones,
  poles, vegetation, overhanging tree crowns).
* "lidar": a spinning multi-ring scanner moved along the same path, ray cast against the scene
  mesh (open3d), ground hits refined onto the exact surface, range noise along each ray.

The cloud can be written in an arbitrary rigid (or similarity) frame as SfM would, and in other
units; `meta["truth_world_from_cloud"]` is the exact 4x4 that maps cloud coordinates back to the
world frame in metres. Per point, `extra["label"]` (see LABELS) and `extra["feature_id"]` (the
pothole/dip/patch whose footprint the point lies in, -1 elsewhere) are the truth for scoring.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from stages.geometry.transform import apply
from stages.synth.road import RoadScene, SceneObject
from storage.pointcloud import Cloud

LABELS = {0: "road", 1: "curb", 2: "verge", 3: "pothole", 4: "dip", 5: "patch", 6: "water", 7: "car",
          8: "pole", 9: "vegetation", 10: "cone", 11: "outlier"}
# labels of the distresses a road has only when asked for (so the labels of other clouds stay as they were)
MORE_LABELS = {12: "manhole", 13: "rut", 14: "depression"}
OPTIONAL_COUNTS = ("n_manholes", "n_ruts", "n_depressions")
LABEL_IDS = {v: k for k, v in {**LABELS, **MORE_LABELS}.items()}
_OBJECT_LABEL = {"car": 7, "pole": 8, "bush": 9, "tree": 9, "cone": 10}
UNIT_SCALE = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "ft": 1.0 / 0.3048}
CURB_BAND_M = 0.2


@dataclass(frozen=True)
class CloudParams:
    n_points: int = 2_000_000  # about this many points in all (photogrammetry mode)
    sensor: str = "photogrammetry"  # "photogrammetry" | "lidar"
    seed: int = 0
    noise_m: float = 0.003  # Gaussian sigma per axis (photogrammetry) or along the ray (lidar)
    noise_growth_per_m: float = 0.0  # photogrammetry: sigma x (1 + growth x lateral distance from the drive)
    outlier_fraction: float = 0.01
    camera_t_m: float | None = None  # lateral offset of the drive; None: middle of the right lane
    camera_height_m: float = 1.5
    s_start_m: float = 0.0
    s_end_m: float | None = None  # None: the road length
    falloff_m: float = 4.0  # lateral distance at which the point density has halved
    lateral_extent_m: float | None = None  # None: carriageway plus verges
    water: str = "surface"  # "surface" (flat water points) | "hole" (no points)
    n_dropouts: int = 3  # reconstruction holes off the potholes
    clutter: bool = True  # sample cars, poles, vegetation, cones
    clutter_in_range: bool = False  # only the objects standing in [s_start_m, s_end_m) (one piece of a long drive)
    frame: str = "world"  # "world" | "local" (random yaw + origin, z up) | "sfm" (random rotation + origin)
    frame_seed: int | None = None  # None: derived from seed
    scale: float = 1.0  # similarity scale of the "sfm" frame (1: metric)
    units: str = "m"  # "m" | "cm" | "mm" | "ft"
    lidar_rings: int = 32
    lidar_spacing_m: float = 1.0
    lidar_azimuth_step_deg: float = 0.4
    lidar_height_m: float = 1.8
    lidar_max_range_m: float = 40.0

    def validate(self) -> None:
        if self.sensor not in ("photogrammetry", "lidar"):
            raise ValueError(f"sensor must be photogrammetry or lidar, got {self.sensor!r}")
        if self.n_points < 1000 and self.sensor == "photogrammetry":
            raise ValueError(f"n_points must be >= 1000, got {self.n_points}")
        if self.noise_m < 0 or not math.isfinite(self.noise_m):
            raise ValueError(f"noise_m must be >= 0, got {self.noise_m}")
        if self.noise_growth_per_m < 0:
            raise ValueError(f"noise_growth_per_m must be >= 0, got {self.noise_growth_per_m}")
        if not 0 <= self.outlier_fraction < 0.5:
            raise ValueError(f"outlier_fraction must be in [0, 0.5), got {self.outlier_fraction}")
        if self.water not in ("surface", "hole"):
            raise ValueError(f"water must be surface or hole, got {self.water!r}")
        if self.frame not in ("world", "local", "sfm"):
            raise ValueError(f"frame must be world, local or sfm, got {self.frame!r}")
        if self.units not in UNIT_SCALE:
            raise ValueError(f"units must be one of {', '.join(UNIT_SCALE)}, got {self.units!r}")
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")
        if self.falloff_m <= 0:
            raise ValueError(f"falloff_m must be > 0, got {self.falloff_m}")


def camera_offset(scene: RoadScene, params: CloudParams) -> float:
    """Lateral offset of the drive: the given one, or the middle of the rightmost lane."""
    if params.camera_t_m is not None:
        return float(params.camera_t_m)
    lanes = max(scene.params.lanes, 1)
    return -scene.half_width + 0.5 * scene.params.width_m / lanes


def s_range(scene: RoadScene, params: CloudParams) -> tuple[float, float]:
    s1 = scene.params.length_m if params.s_end_m is None else params.s_end_m
    s0 = params.s_start_m
    if not scene.s_min <= s0 < s1 <= scene.s_max:
        raise ValueError(f"s range {s0}..{s1} is outside the scene ({scene.s_min}..{scene.s_max})")
    return s0, s1


def camera_path(scene: RoadScene, params: CloudParams, step_m: float = 5.0) -> np.ndarray:
    """(n, 3) world positions of the camera along the drive (height above the undamaged road)."""
    s0, s1 = s_range(scene, params)
    s = np.append(np.arange(s0, s1, step_m), s1)
    t = np.full_like(s, camera_offset(scene, params))
    x, y = scene.to_world(s, t)
    z = scene._undamaged_st(s, t) + params.camera_height_m
    return np.column_stack([x, y, z])


def ground_labels(scene: RoadScene, s: np.ndarray, t: np.ndarray, ids: np.ndarray) -> np.ndarray:
    e = np.abs(t) - scene.half_width
    label = np.where(e <= 0, 0, np.where(e < CURB_BAND_M, 1, 2)).astype(np.uint8)
    if scene.potholes:
        kind_label = {"pothole": 3, "dip": 4, "patch": 5, "manhole": 12, "rut": 13, "depression": 14}
        by_id = np.zeros(max(f.pothole_id for f in scene.potholes) + 1, dtype=np.uint8)
        for f in scene.potholes:
            by_id[f.pothole_id] = kind_label[f.kind]
        on = np.flatnonzero(ids >= 0)
        label[on] = by_id[ids[on]]
    return label


# ---------------------------------------------------------------------------------------------
# photogrammetry
# ---------------------------------------------------------------------------------------------


class _Density:
    """Points per m^2 as a function of lateral offset: K / (1 + ((t - t_cam) / falloff)^2)."""

    def __init__(self, t_cam: float, falloff: float, t_lo: float, t_hi: float):
        self.t_cam, self.falloff, self.t_lo, self.t_hi = t_cam, falloff, t_lo, t_hi
        a = math.atan((t_lo - t_cam) / falloff)
        b = math.atan((t_hi - t_cam) / falloff)
        self._a, self._b = a, b
        self.integral = falloff * (b - a)  # int w(t) dt over [t_lo, t_hi]

    def weight(self, t: np.ndarray | float) -> np.ndarray:
        return 1.0 / (1.0 + ((np.asarray(t) - self.t_cam) / self.falloff) ** 2)

    def sample_t(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF of the Cauchy-shaped weight (closed form)."""
        return self.t_cam + self.falloff * np.tan(self._a + u * (self._b - self._a))


def _object_surface(obj: SceneObject, rng: np.random.Generator, n: int, cam: np.ndarray) -> np.ndarray:
    """n points on the part of the object's surface that faces the camera side."""
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    to_cam = cam[:2] - np.array([obj.x, obj.y])
    cam_local = np.array([c * to_cam[0] + s * to_cam[1], -s * to_cam[0] + c * to_cam[1]])
    if obj.shape == "box":
        lx, ly, lz = obj.size
        faces = [("top", lx * ly)]
        faces.append(("+y" if cam_local[1] > 0 else "-y", lx * lz))
        faces += [("+x", ly * lz), ("-x", ly * lz)]
        areas = np.array([a for _, a in faces])
        which = rng.choice(len(faces), size=n, p=areas / areas.sum())
        u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0, 1, n)
        p = np.zeros((n, 3))
        for k, (name, _) in enumerate(faces):
            m = which == k
            if name == "top":
                p[m] = np.column_stack([u[m] * lx, (v[m] - 0.5) * ly, np.full(m.sum(), lz)])
            elif name in ("+y", "-y"):
                p[m] = np.column_stack([u[m] * lx, np.full(m.sum(), (0.5 if name == "+y" else -0.5) * ly), v[m] * lz])
            else:
                p[m] = np.column_stack([np.full(m.sum(), (0.5 if name == "+x" else -0.5) * lx), u[m] * ly, v[m] * lz])
    elif obj.shape == "cylinder":
        r0, r1, h = obj.size
        facing = math.atan2(cam_local[1], cam_local[0])
        ang = facing + rng.uniform(-0.5 * math.pi, 0.5 * math.pi, n)
        z = rng.uniform(0, 1, n) * h
        r = r0 + (r1 - r0) * z / h
        p = np.column_stack([r * np.cos(ang), r * np.sin(ang), z])
    else:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cam_dir = np.array([cam_local[0], cam_local[1], 0.0])
        cam_dir /= max(np.linalg.norm(cam_dir), 1e-9)
        d[:, :2] = np.where((d @ cam_dir < -0.3)[:, None], -d[:, :2], d[:, :2])  # mostly the near side
        shell = rng.uniform(0.85, 1.0, n)[:, None]  # foliage: points a little inside the envelope
        p = d * shell * np.array(obj.size)
    return np.column_stack([obj.x + c * p[:, 0] - s * p[:, 1], obj.y + s * p[:, 0] + c * p[:, 1], obj.z + p[:, 2]])


def _object_area(obj: SceneObject) -> float:
    if obj.shape == "box":
        lx, ly, lz = obj.size
        return lx * ly + lx * lz + 2 * ly * lz
    if obj.shape == "cylinder":
        r0, r1, h = obj.size
        return math.pi * 0.5 * (r0 + r1) * h
    a, b, c = obj.size
    return 2.0 * math.pi * ((a * b) ** 1.6 / 3 + (a * c) ** 1.6 / 3 + (b * c) ** 1.6 / 3) ** (1 / 1.6)


def _occluded_by_boxes(scene: RoadScene, xyz: np.ndarray, s: np.ndarray, t: np.ndarray, t_cam: float,
                       cam_h: float) -> np.ndarray:
    """Ground points under parked cars, or behind them as seen from all of three viewpoints on the path."""
    hidden = np.zeros(len(xyz), dtype=bool)
    boxes = [o for o in scene.objects if o.shape == "box"]
    if not boxes:
        return hidden
    s_tab = np.arange(scene.s_min, scene.s_max + 0.25, 0.25)
    t_tab = np.full_like(s_tab, t_cam)
    cam_x, cam_y = scene.to_world(s_tab, t_tab)
    cam_z = scene._road_profile(s_tab, t_tab) + cam_h
    for obj in boxes:
        so, to = (float(v[0]) for v in scene.to_road(np.array([obj.x]), np.array([obj.y])))
        side = 1.0 if to >= t_cam else -1.0
        near_edge = side * (to - t_cam) - 0.5 * obj.size[1] - 0.05
        # the view straight across (ds = 0) can only be blocked within the car's length (+ yaw slack)
        cand = np.flatnonzero((np.abs(s - so) < 0.5 * obj.size[0] + 0.3) & (side * (t - t_cam) > near_edge))
        if len(cand) == 0:
            continue
        p = xyz[cand]
        hit_all = obj.contains(np.column_stack([p[:, 0], p[:, 1], np.full(len(p), obj.z + 0.01)]))
        if obj.z - float(np.min(p[:, 2])) < 0.5:  # the lower body: what is under it is hidden from anywhere
            hidden[cand[hit_all]] = True
        occluded_all = np.ones(len(cand), dtype=bool)
        for ds in (-5.0, 0.0, 5.0):
            cs = s[cand] + ds
            cam = np.column_stack([np.interp(cs, s_tab, cam_x), np.interp(cs, s_tab, cam_y), np.interp(cs, s_tab, cam_z)])
            occluded_all &= _segment_hits_box(p, cam, obj)
        hidden[cand[occluded_all]] = True
    return hidden


def _segment_hits_box(p: np.ndarray, q: np.ndarray, obj: SceneObject) -> np.ndarray:
    """Slab test: does the segment p->q cross the (yawed) box?"""
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)

    def local(a):
        d = a - np.array([obj.x, obj.y, obj.z])
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])

    a, b = local(p), local(q)
    d = b - a
    lx, ly, lz = obj.size
    lo = np.array([-lx / 2, -ly / 2, 0.0])
    hi = np.array([lx / 2, ly / 2, lz])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - a) / d
        t2 = (hi - a) / d
    tmin = np.nanmax(np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf), axis=1)
    tmax = np.nanmin(np.where(np.isfinite(t1), np.maximum(t1, t2), np.inf), axis=1)
    inside_slab = np.all((d != 0) | ((a >= lo) & (a <= hi)), axis=1)
    return inside_slab & (tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)


def _photogrammetry(scene: RoadScene, params: CloudParams, rng: np.random.Generator):
    s0, s1 = s_range(scene, params)
    t_cam = camera_offset(scene, params)
    t_ext = params.lateral_extent_m if params.lateral_extent_m is not None else scene.half_width + scene.params.verge_width_m
    dens = _Density(t_cam, params.falloff_m, -t_ext, t_ext)
    n_body = int(round(params.n_points * (1.0 - params.outlier_fraction)))
    objects = list(scene.objects) if params.clutter else []
    if params.clutter_in_range:  # the ends are open: what stands before s=0 or past the road's end is in the end pieces
        at = [float(scene.to_road(np.array([o.x]), np.array([o.y]))[0][0]) for o in objects]
        objects = [o for o, so in zip(objects, at) if (so >= s0 or s0 <= 0) and (so < s1 or s1 >= scene.params.length_m)]
    obj_t = [float(scene.to_road(np.array([o.x]), np.array([o.y]))[1][0]) for o in objects]
    obj_weight = np.array([_object_area(o) * float(dens.weight(tt)) for o, tt in zip(objects, obj_t)])
    ground_weight = (s1 - s0) * dens.integral
    per_m2 = n_body / (ground_weight + float(obj_weight.sum()))  # points per m^2 at the camera path
    n_ground = int(round(per_m2 * ground_weight))
    # dropouts: reconstruction holes away from the potholes
    dropouts = []
    for _ in range(params.n_dropouts):
        for _try in range(50):
            ds, dt = float(rng.uniform(s0, s1)), float(rng.uniform(-t_ext, t_ext))
            r = float(rng.uniform(0.3, 1.2))
            dx, dy = scene.to_world(np.array([ds]), np.array([dt]))
            if all(math.hypot(dx[0] - f.x, dy[0] - f.y) > r + f.bound_radius for f in scene.potholes):
                dropouts.append((float(dx[0]), float(dy[0]), r, float(rng.uniform(0.5, 1.0))))
                break

    kept: list[dict] = []
    have, want = 0, n_ground
    for _round in range(3):  # top up what holes removed, so the count is close to n_points
        if have >= want:
            break
        m = int((want - have) * (1.0 if _round == 0 else 1.15)) + 16
        s, t = rng.uniform(s0, s1, m), dens.sample_t(rng.uniform(0.0, 1.0, m))
        x, y = scene.to_world(s, t)
        depth, ids = scene.feature_depth(x, y)
        noise = scene.surface_noise(s, t)
        z = scene._undamaged_st(s, t, noise) - depth
        xyz = np.column_stack([x, y, z])
        drop = _occluded_by_boxes(scene, xyz, s, t, t_cam, params.camera_height_m)
        for dx, dy, r, asp in dropouts:
            drop |= ((x - dx) / r) ** 2 + ((y - dy) / (r * asp)) ** 2 < 1.0
        water = scene.water_surface(x, y)
        wet = np.isfinite(water)
        if params.water == "hole":
            drop |= wet
        else:
            xyz[wet, 2] = water[wet]
        keep = np.flatnonzero(~drop)
        kept.append({"s": s[keep], "t": t[keep], "xyz": xyz[keep], "ids": ids[keep], "wet": wet[keep],
                     **{k: v[keep] for k, v in noise.items()}})
        have += len(keep)
    cols = {k: np.concatenate([part[k] for part in kept])[:want] for k in kept[0]}
    s, t, xyz, ids = cols.pop("s"), cols.pop("t"), cols.pop("xyz"), cols.pop("ids")
    wet = cols.pop("wet") & (params.water == "surface")
    label = ground_labels(scene, s, t, ids)
    label[wet] = LABEL_IDS["water"]
    rgb = scene.ground_albedo_st(s, t, xyz[:, 0], xyz[:, 1], xyz[:, 2], noise=cols).astype(np.float64)
    parts_xyz, parts_rgb, parts_label, parts_ids = [xyz], [rgb], [label], [ids]
    cam = camera_path(scene, params, step_m=1.0)
    for obj, w in zip(objects, obj_weight):
        n = int(rng.poisson(per_m2 * w))
        if n == 0:
            continue
        cam_pt = cam[np.argmin(np.hypot(cam[:, 0] - obj.x, cam[:, 1] - obj.y))]
        pts = _object_surface(obj, rng, n, cam_pt)
        pts = pts[pts[:, 2] > scene.height(pts[:, 0], pts[:, 1])]  # what is buried (bush bottoms, pole feet) is unseen
        n = len(pts)
        shade = 1.0 + 0.12 * rng.uniform(-1, 1, n)
        parts_xyz.append(pts)
        parts_rgb.append(np.array(obj.color, dtype=np.float64)[None, :] * shade[:, None])
        parts_label.append(np.full(n, _OBJECT_LABEL[obj.kind], dtype=np.uint8))
        parts_ids.append(np.full(n, -1, dtype=np.int32))
    xyz = np.vstack(parts_xyz)
    if params.noise_m > 0:
        sigma = params.noise_m
        if params.noise_growth_per_m > 0:  # reconstruction error grows with the distance from the cameras
            _, t_all = scene.to_road(xyz[:, 0], xyz[:, 1])
            sigma = params.noise_m * (1.0 + params.noise_growth_per_m * np.abs(t_all - t_cam))[:, None]
        xyz = xyz + rng.normal(0.0, 1.0, xyz.shape) * sigma
    return xyz, np.vstack(parts_rgb), np.concatenate(parts_label), np.concatenate(parts_ids), {}


# ---------------------------------------------------------------------------------------------
# lidar
# ---------------------------------------------------------------------------------------------


def _lidar(scene: RoadScene, params: CloudParams, rng: np.random.Generator):
    import open3d as o3d

    s0, s1 = s_range(scene, params)
    t_cam = camera_offset(scene, params)
    verts, tris, _, owner = scene.mesh_parts(res_m=0.1)
    if not params.clutter:
        keep = owner < 0
        tris, owner = tris[keep], owner[keep]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    s_pos = np.arange(s0, s1 + 1e-9, params.lidar_spacing_m)
    ox, oy = scene.to_world(s_pos, np.full_like(s_pos, t_cam))
    oz = scene._undamaged_st(s_pos, np.full_like(s_pos, t_cam)) + params.lidar_height_m
    elev = np.radians(np.linspace(-25.0, 3.0, params.lidar_rings))
    azim = np.radians(np.arange(0.0, 360.0, params.lidar_azimuth_step_deg))
    E, A = np.meshgrid(elev, azim, indexing="ij")
    ring = np.repeat(np.arange(params.lidar_rings, dtype=np.uint8), len(azim))
    dirs = np.column_stack([(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()])
    origins = np.repeat(np.column_stack([ox, oy, oz]), len(dirs), axis=0)
    dirs_all = np.tile(dirs, (len(s_pos), 1))
    ring_all = np.tile(ring, len(s_pos))
    rays = np.hstack([origins, dirs_all]).astype(np.float32)
    ans = rc.cast_rays(o3d.core.Tensor(rays))
    r = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(r) & (r < params.lidar_max_range_m)
    origins, dirs_all, r, prim, ring_all = origins[hit], dirs_all[hit], r[hit], prim[hit], ring_all[hit]
    obj_idx = owner[prim]
    ground = obj_idx < 0
    # refine ground hits onto the exact surface (max of ground and water) by secant steps along the ray
    og, dg, rg = origins[ground], dirs_all[ground], r[ground]

    def gap(rr):
        p = og + rr[:, None] * dg
        z = scene.height(p[:, 0], p[:, 1])
        w = scene.water_surface(p[:, 0], p[:, 1])
        return p[:, 2] - np.where(np.isfinite(w), np.maximum(z, np.nan_to_num(w)), z)

    ra = rg
    fa = gap(ra)
    rb = ra - fa / np.where(np.abs(dg[:, 2]) > 1e-3, dg[:, 2], -1e-3)  # first step as if the ground were level
    rb = np.where(np.abs(rb - rg) < 0.5, rb, rg + 0.001)
    fb = gap(rb)
    for _ in range(2):
        denom = np.where(np.abs(fb - fa) > 1e-15, fb - fa, 1e-15)
        rn = rb - fb * (rb - ra) / denom
        rn = np.where(np.isfinite(rn) & (np.abs(rn - rg) < 0.5), rn, rg)
        ra, fa = rb, fb
        rb, fb = rn, gap(rn)
    r[ground] = rb
    xyz = origins + r[:, None] * dirs_all
    if params.noise_m > 0:
        xyz = xyz + dirs_all * rng.normal(0.0, params.noise_m, len(r))[:, None]
    # truth labels and colours
    s, t = scene.to_road(xyz[:, 0], xyz[:, 1])
    _, ids = scene.feature_depth(xyz[:, 0], xyz[:, 1])
    label = ground_labels(scene, s, t, ids)
    water = scene.water_surface(xyz[:, 0], xyz[:, 1])
    label[ground & np.isfinite(water) & (np.abs(xyz[:, 2] - np.nan_to_num(water)) < 5 * params.noise_m + 1e-3)] = 6
    rgb = scene.ground_albedo_st(s, t, xyz[:, 0], xyz[:, 1], xyz[:, 2]).astype(np.float64)
    for k in np.unique(obj_idx[~ground]):
        m = obj_idx == k
        obj = scene.objects[int(k)]
        label[m] = _OBJECT_LABEL[obj.kind]
        rgb[m] = obj.color
        ids[m] = -1
    if params.water == "hole":
        keep = label != 6
        xyz, rgb, label, ids, ring_all = xyz[keep], rgb[keep], label[keep], ids[keep], ring_all[keep]
    intensity = np.clip(rgb.mean(axis=1) * 200.0, 0, 65535).astype(np.uint16)
    return xyz, rgb, label, ids, {"ring": ring_all, "intensity": intensity}


# ---------------------------------------------------------------------------------------------
# outliers, frames, assembly
# ---------------------------------------------------------------------------------------------


def _outliers(scene: RoadScene, rng: np.random.Generator, n: int, xyz: np.ndarray, noise_m: float) -> np.ndarray:
    """Half floaters anywhere in the box up to 3 m above the road, half blunders near the surface."""
    if n == 0 or len(xyz) == 0:
        return np.zeros((0, 3))
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    n_float = n // 2
    floaters = rng.uniform(lo, hi, (n_float, 3))
    floaters[:, 2] = scene.height(floaters[:, 0], floaters[:, 1]) + rng.uniform(0.1, 3.0, n_float)
    base = xyz[rng.integers(0, len(xyz), n - n_float)]
    mag = np.maximum(np.abs(rng.normal(0.0, 0.15, len(base))), 10.0 * max(noise_m, 0.003))
    blunder = base + rng.normal(0.0, 0.05, base.shape)
    blunder[:, 2] = base[:, 2] + mag * rng.choice([-1.0, 1.0], len(base))
    return np.vstack([floaters, blunder])


def random_similarity(rng: np.random.Generator, scale: float, z_up: bool = False) -> np.ndarray:
    """4x4 cloud_from_world: random rotation (uniform, or about z only), origin within +-100 m, scale."""
    if z_up:
        a = rng.uniform(-math.pi, math.pi)
        R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    else:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = rng.uniform(-100.0, 100.0, 3)
    return T


def cloud_from_world(params: CloudParams) -> np.ndarray:
    """The exact 4x4 that takes world metres to cloud coordinates for these params."""
    unit = UNIT_SCALE[params.units]
    if params.frame == "world":
        T = np.eye(4)
        T[:3, :3] *= params.scale
    else:
        fs = params.frame_seed if params.frame_seed is not None else params.seed
        T = random_similarity(np.random.default_rng(np.random.SeedSequence([fs, 7])), params.scale,
                              z_up=params.frame == "local")
    U = np.diag([unit, unit, unit, 1.0])
    return U @ T


def sample_cloud(scene: RoadScene, params: CloudParams | None = None) -> Cloud:
    """A Cloud of the scene with per-point truth labels and the exact frame transform in meta."""
    params = params or CloudParams()
    params.validate()
    rng = np.random.default_rng(np.random.SeedSequence([params.seed, scene.params.seed, 11]))
    if params.sensor == "lidar":
        xyz, rgb, label, ids, extra = _lidar(scene, params, rng)
    else:
        xyz, rgb, label, ids, extra = _photogrammetry(scene, params, rng)
    n_out = int(round(params.outlier_fraction * len(xyz) / max(1.0 - params.outlier_fraction, 1e-9)))
    out = _outliers(scene, rng, n_out, xyz, params.noise_m)
    if len(out):
        xyz = np.vstack([xyz, out])
        rgb = np.vstack([rgb, rng.uniform(40, 200, (len(out), 3))])
        label = np.concatenate([label, np.full(len(out), LABEL_IDS["outlier"], dtype=np.uint8)])
        ids = np.concatenate([ids, np.full(len(out), -1, dtype=np.int32)])
        extra = {k: np.concatenate([v, np.zeros(len(out), dtype=v.dtype)]) for k, v in extra.items()}
    rgb = rgb + rng.integers(-4, 5, rgb.shape)  # sensor colour noise
    order = rng.permutation(len(xyz))  # no tell-tale ordering of outliers or objects
    T = cloud_from_world(params)
    xyz_c = xyz[order] if np.array_equal(T, np.eye(4)) else apply(T, xyz[order])
    path_c = apply(T, camera_path(scene, params))
    unit_known = params.scale == 1.0
    meta = {
        "units": params.units if unit_known else "unknown",
        "frame": params.frame,
        "z_up": params.frame != "sfm",
        "camera_path_xyz": np.round(path_c, 6).tolist(),
        "camera_height": params.camera_height_m * UNIT_SCALE[params.units] * params.scale,
        "truth_world_from_cloud": np.linalg.inv(T).tolist(),
        "truth_cloud_from_world": T.tolist(),
        "labels": {str(k): v for k, v in LABELS.items()} | {str(k): v for k, v in MORE_LABELS.items()
                                                             if any(f.kind == v for f in scene.potholes)},
        "generator": {"name": "roadhealth.synth", "road": {k: v for k, v in asdict(scene.params).items()
                                                            if not (k in OPTIONAL_COUNTS and v == 0)},
                      "cloud": asdict(params)},
    }
    if params.frame != "sfm":
        meta["camera_path_xy"] = np.round(path_c[:, :2], 6).tolist()
    extra_cols = {"label": label[order].astype(np.uint8), "feature_id": ids[order].astype(np.int32)}
    extra_cols.update({k: v[order] for k, v in extra.items()})
    return Cloud(xyz=xyz_c, rgb=np.clip(rgb[order], 0, 255).astype(np.uint8), extra=extra_cols, meta=meta)
