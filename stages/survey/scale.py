"""Metric scale and a levelled road frame for a monocular reconstruction.

Monocular SfM is defined up to a similarity. The camera's mounting height above the road (from
drive.json) fixes it: around each camera's foot point the dense road surface gives a local plane,
and the camera-to-plane distance is that height in SfM units. A calibrated stereo rig fixes it too:
when both cameras of a pair are in one reconstruction (shared intrinsics), the distance between
their centres is the calibrated baseline (drive.json `stereo_baseline_m` and `stereo_pairs`, input
frame indices left/right). GNSS distance travelled is the last resort. The cloud is then rotated so
the mean road normal is +z, x points along the drive and the origin is the first camera's foot
point; the method, scale and its uncertainty are recorded. Close-range views whose foot points
see no road (a camera looking steeply down at a pothole) take the normal of the cloud's dominant
plane instead.

Monocular SfM also drifts in scale along a drive (on a rendered drive by +-0.4% over 10-20 m:
+-7 mm of road height at a 1.5 m camera height). With camera-height scale the mounting height is
known at every camera, so the smoothed per-camera scale corrects the reconstruction locally (as
ground-plane scale correction does in monocular driving odometry, Song & Chandraker 2014): each
stretch of the track and the cloud around it is rescaled about the track.

With GNSS fixes on the keyframes, the metric frame is also put on the map: a 2-D similarity from
the camera track to the fixes in the drive's UTM zone, kept as meta `georef` on the cloud (and so on
every pothole table after it), which gives each pothole its lat/lon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.msac import fit_plane
from stages.geometry.road_up import road_up_vectors
from stages.geometry.transform import umeyama
from stages.survey.sfm import camera_matrices, read_cameras
from storage.pointcloud import read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table

METHODS = ("auto", "camera_height", "stereo_baseline", "gnss")


@dataclass(frozen=True)
class ScaleParams:
    method: str = "auto"  # auto: camera height when known, else a stereo baseline when known, else GNSS
    camera_height_m: float = 0.0  # 0 = from the drive metadata
    baseline_m: float = 0.0  # stereo rig baseline; 0 = drive.json stereo_baseline_m
    stereo_pairs: tuple[tuple[int, int], ...] = ()  # (left, right) input frame indices; () = drive.json stereo_pairs
    foot_radius: float = 1.0  # road disk around each camera's foot point, in camera heights
    min_points: int = 50
    model: int = 0
    # camera_height method: correct scale drift along the track, the per-camera scale smoothed by a
    # Gaussian of this many camera heights (after a running median of drift_median cameras); 0 = one global scale
    drift_sigma: float = 2.0
    drift_median: int = 5


def camera_heights(cloud_xyz: np.ndarray, centres: np.ndarray, ups: np.ndarray, unit: float, p: ScaleParams
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per camera: distance to the local road plane under it (SfM units) and that plane's normal."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cloud_xyz)
    heights, normals = [], []
    for c, up in zip(centres, ups):
        foot = c - unit * up
        idx = tree.query_ball_point(foot, p.foot_radius * unit)
        if len(idx) < p.min_points:
            heights.append(np.nan)
            normals.append(up)
            continue
        fit = fit_plane(cloud_xyz[idx], max_distance=0.01 * unit, seed=0)
        n = fit.normal if fit.normal @ up > 0 else -fit.normal
        d = fit.d if fit.normal @ up > 0 else -fit.d
        heights.append(float(c @ n + d))
        normals.append(n)
    return np.array(heights), np.array(normals)


def drift_profile(centres: np.ndarray, per_cam: np.ndarray, ok: np.ndarray, unit: float, p: ScaleParams
                  ) -> np.ndarray:
    """Per camera, local scale / global scale: a running median then a Gaussian along the track."""
    from scipy.ndimage import gaussian_filter1d, median_filter

    tau = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    rel = per_cam / np.median(per_cam[ok])
    filled = np.interp(tau, tau[ok], rel[ok])
    filled = median_filter(filled, size=max(1, p.drift_median), mode="nearest")
    step = max(float(np.median(np.diff(tau))), 1e-12)
    return gaussian_filter1d(filled, p.drift_sigma * unit / step, mode="nearest")


def undrift(xyz: np.ndarray, centres: np.ndarray, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and camera centres with each stretch of track rescaled by rel about the track.

    Centres are re-chained with each step scaled by its local factor; a point follows its nearest
    position on the track (on one of the two segments at its nearest camera), and its offset from
    there is scaled by the factor at that position.
    """
    from scipy.spatial import cKDTree

    steps = np.diff(centres, axis=0)
    new_centres = np.vstack([centres[:1], centres[0] + np.cumsum(steps * ((rel[1:] + rel[:-1]) / 2)[:, None], 0)])
    k = cKDTree(centres).query(xyz)[1]

    def foot(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = steps[seg]
        a = np.clip(((xyz - centres[seg]) * d).sum(1) / np.maximum((d * d).sum(1), 1e-24), 0.0, 1.0)
        return seg, a, np.linalg.norm(xyz - centres[seg] - a[:, None] * d, axis=1)

    before, after = foot(np.clip(k - 1, 0, len(steps) - 1)), foot(np.clip(k, 0, len(steps) - 1))
    nearer = before[2] < after[2]
    seg, a = np.where(nearer, before[0], after[0]), np.where(nearer, before[1], after[1])
    on_old = centres[seg] + a[:, None] * steps[seg]
    on_new = new_centres[seg] + a[:, None] * (new_centres[seg + 1] - new_centres[seg])
    r = rel[seg] + a * (rel[seg + 1] - rel[seg])
    return on_new + r[:, None] * (xyz - on_old), new_centres


def _gnss_scale(frames: list[dict], centres_by_kf: dict[int, np.ndarray]) -> tuple[float, float] | None:
    """Scale from a 2-D similarity of camera centres to GNSS east/north, and its relative uncertainty."""
    rows = [r for r in frames if r.get("east_m") is not None and r["keyframe"] in centres_by_kf]
    if len(rows) < 3:
        return None
    gnss = np.array([[r["east_m"], r["north_m"]] for r in rows])
    cams = np.array([centres_by_kf[r["keyframe"]] for r in rows])
    # project the SfM track onto its best-fit plane before the 2-D fit (the road is nearly level)
    mu = cams.mean(0)
    _, _, Vt = np.linalg.svd(cams - mu)
    flat = (cams - mu) @ Vt[:2].T
    s, R, t = umeyama(flat, gnss)
    if np.linalg.det(R) < 0:
        flat[:, 1] *= -1
        s, R, t = umeyama(flat, gnss)
    resid = gnss - (s * flat @ R.T + t)
    length = float(np.linalg.norm(np.diff(gnss, axis=0), axis=1).sum())
    if length <= 0:
        return None
    return s, float(np.sqrt((resid ** 2).sum(1).mean()) / length)


def _stereo_scale(frames: list[dict], centres_by_kf: dict[int, np.ndarray], baseline_m: float,
                  pairs) -> tuple[float, float | None, int] | None:
    """Scale from calibrated stereo pairs: baseline / centre distance, pairs used, and the relative
    uncertainty from the spread between pairs (None from one pair: nothing to compare it with)."""
    kf_of = {r["frame_index"]: r["keyframe"] for r in frames}
    dist = [float(np.linalg.norm(centres_by_kf[kf_of[a]] - centres_by_kf[kf_of[b]])) for a, b in pairs
            if kf_of.get(a) in centres_by_kf and kf_of.get(b) in centres_by_kf]
    dist = np.array([d for d in dist if d > 0])
    if baseline_m <= 0 or len(dist) == 0:
        return None
    per_pair = baseline_m / dist
    s = float(np.median(per_pair))
    rel_unc = float(per_pair.std(ddof=1) / s / np.sqrt(len(dist))) if len(dist) > 1 else None
    return s, rel_unc, len(dist)


def _cloud_up(cloud_xyz: np.ndarray, centres: np.ndarray, unit: float) -> tuple[np.ndarray, np.ndarray]:
    """Normal of the cloud's dominant plane, pointing to the cameras, and each camera's height above it."""
    fit = fit_plane(cloud_xyz, max_distance=0.01 * unit, seed=0)
    sign = 1.0 if float(np.median(centres @ fit.normal + fit.d)) > 0 else -1.0
    return sign * fit.normal, sign * (centres @ fit.normal + fit.d)


def levelled_frame(centres: np.ndarray, up: np.ndarray, foot0: np.ndarray) -> np.ndarray:
    """4x4 rotation+translation (metric units already applied) that puts the road normal on +z."""
    z = up / np.linalg.norm(up)
    travel = centres[-1] - centres[0]
    x = travel - (travel @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ foot0
    return T


def scale(io: StageIO, params: ScaleParams) -> None:
    """Scale the dense cloud and cameras to metres in a levelled road frame."""
    if params.method not in METHODS:
        raise StageError(f"scale: unknown method {params.method!r}; use one of {', '.join(METHODS)}")
    cloud = read_cloud(io.input("cloud"))
    cams = read_cameras(io.input("cameras"), params.model)
    if len(cams) < 2 or len(cloud) == 0:
        raise StageError("scale: need at least 2 cameras and a non-empty cloud")
    frames_path = io.inputs.get("frames")
    frames = read_rows(frames_path) if frames_path else []
    drive = (table_meta(frames_path).get("drive") or {}) if frames_path else {}
    height_m = params.camera_height_m or float(drive.get("camera_height_m") or 0)
    mats = [camera_matrices(r) for r in cams]
    centres = np.array([-R.T @ t for _, R, t in mats])
    ups = road_up_vectors([R for _, R, _ in mats], centres)
    unit = float(cloud.meta.get("scene_unit") or np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    h_sfm, normals = camera_heights(cloud.xyz, centres, ups, unit, params)
    ok = np.isfinite(h_sfm) & (h_sfm > 0)
    baseline_m = params.baseline_m or float(drive.get("stereo_baseline_m") or 0)
    pairs = params.stereo_pairs or tuple(tuple(p) for p in drive.get("stereo_pairs") or ())
    centres_by_kf = {r["keyframe"]: c for r, c in zip(cams, centres)}
    method = _resolve_method(params.method, height_m, ok, baseline_m, pairs)
    if method == "camera_height":
        if height_m <= 0:
            raise StageError("scale: camera height unknown: pass --camera-height M (roadhealth survey) or "
                             "-p scale.camera_height_m=M, or write camera_height_m in drive.json")
        if ok.sum() < 3:
            raise StageError(f"scale: only {int(ok.sum())} camera(s) have enough road under them to fit a plane")
        per_cam = np.where(ok, height_m / np.where(ok, h_sfm, 1.0), np.nan)
        s = float(np.median(per_cam[ok]))
        mad = 1.4826 * float(np.median(np.abs(per_cam[ok] - s)))
        rel_unc = mad / s / np.sqrt(ok.sum())
        io.metric("camera_height_sfm_units", float(np.median(h_sfm[ok])))
        if params.drift_sigma > 0 and ok.sum() >= 3:
            rel = drift_profile(centres, per_cam, ok, unit, params)
            xyz, centres = undrift(cloud.xyz, centres, rel)
            cloud = cloud.subset(np.arange(len(cloud)))
            cloud.xyz = xyz
            mats = [(K, R, -R @ c) for (K, R, _), c in zip(mats, centres)]
            h_sfm = h_sfm * rel
            io.metric("drift_range_pct", 100 * float(rel.max() - rel.min()))
    elif method == "stereo_baseline":
        found = _stereo_scale(frames, centres_by_kf, baseline_m, pairs)
        if found is None:
            raise StageError(f"scale: stereo_baseline needs baseline_m > 0 (got {baseline_m}) and a stereo pair "
                             f"with both cameras registered (pairs {list(pairs)})")
        s, rel_unc, n_pairs = found
        io.metric("stereo_pairs_used", n_pairs)
    else:
        found = _gnss_scale(frames, centres_by_kf)
        if found is None:
            raise StageError("scale: no camera height and no GNSS track: metric scale cannot be set; pass --camera-height M "
                             "(roadhealth survey) or -p scale.camera_height_m=M, or write camera_height_m in drive.json")
        s, rel_unc = found
    T = _sfm_to_metric(cloud.xyz, centres, h_sfm, normals, ok, unit, s)
    _write_metric(io, cloud, cams, mats, T, s, method, rel_unc, frames)
    io.metric("cameras_with_plane", int(ok.sum()))
    _record_cameras(io, T, frames_path)


def _resolve_method(method: str, height_m: float, ok: np.ndarray, baseline_m: float, pairs) -> str:
    """auto: the camera height when it is known and 3+ cameras see road, else a stereo baseline, else GNSS."""
    if method != "auto":
        return method
    return "camera_height" if height_m > 0 and ok.sum() >= 3 else \
        "stereo_baseline" if baseline_m > 0 and pairs else "gnss"


def _sfm_to_metric(cloud_xyz: np.ndarray, centres: np.ndarray, h_sfm: np.ndarray, normals: np.ndarray,
                   ok: np.ndarray, unit: float, s: float) -> np.ndarray:
    """4x4 SfM -> metric levelled frame: up from the road planes under the cameras (else the cloud), origin
    at the first camera's foot point, then scaled by `s`."""
    if ok.any():
        up = np.median(normals[ok], axis=0)
        up /= np.linalg.norm(up)
        foot0 = centres[0] - (h_sfm[0] if ok[0] else float(np.median(h_sfm[ok]))) * up
    else:
        up, above = _cloud_up(cloud_xyz, centres, unit)
        foot0 = centres[0] - above[0] * up
    T = levelled_frame(centres, up, foot0)
    T[:3, :] *= s  # rotate, then scale: x_m = s * (R x + t)
    return T


def _write_metric(io: StageIO, cloud, cams: list[dict], mats, T: np.ndarray, s: float, method: str,
                  rel_unc: float, frames: list[dict]) -> None:
    """The metric cloud and cameras (on the map when the keyframes have GNSS fixes), and the scale's metrics."""
    metric = cloud.transformed(T)
    metric_cams = _transform_cameras(cams, mats, T, s)
    metric.meta = {**cloud.meta, "units": "m", "frame": "levelled road frame (z up along the road normal)",
                   "scale": s, "scale_method": method, "scale_rel_uncertainty": rel_unc,
                   "sfm_to_metric": T.tolist()}
    georef = gnss_georef(frames, metric_cams)
    if georef is not None:
        metric.meta["georef"] = georef
        io.metric("georef_crs", georef["crs"])
        io.metric("georef_rms_m", georef["rms_m"])
    write_las(io.output("cloud", "metric.laz", kind="pointcloud"), metric)
    write_table(io.output("cameras", "cameras_metric.parquet", kind="cameras"),
                metric_cams, meta={"units": "m", "sfm_to_metric": T.tolist(), "scale": s, "scale_method": method,
                                   **({"georef": georef} if georef else {})})
    io.metric("scale", s)
    io.metric("scale_method", method)
    io.metric("scale_rel_uncertainty", rel_unc)
    io.rec.points("cloud/metric", metric.xyz, metric.rgb)


def _record_cameras(io: StageIO, T: np.ndarray, frames_path) -> None:
    """The SfM frame tied to the metric one, the metric camera path, and one camera entity with each
    keyframe's pose, pinhole and image on the `frame` timeline."""
    io.rec.frame("sfm", T)
    cams = read_rows(io.outputs["cameras"])
    io.rec.lines3d("camera/path", [np.array([[r["cx"], r["cy"], r["cz"]] for r in cams])], colors=[(0, 160, 255)])
    frames = {r["keyframe"]: r for r in read_rows(frames_path)} if frames_path else {}
    for row in cams:
        if row["keyframe"] in frames:
            frame = frames[row["keyframe"]]
            K, R, t = camera_matrices(row)
            io.rec.set_frame(frame["frame_index"])
            io.rec.camera("camera", K, (R, t), (row["width"], row["height"]),
                          image=frames_path.parent / frame["image"])


def gnss_georef(frames: list[dict], metric_cams: list[dict], min_track_m: float = 5.0) -> dict | None:
    """The metric frame on the map: a 2-D similarity from the keyframes' metric centres to their GNSS
    fixes (geo.fit_georef); None without 3 fixes or over a track too short to fix the heading."""
    from stages.geometry.geo import fit_georef

    fix = {r["keyframe"]: r for r in frames if r.get("lat") is not None and np.isfinite(r["lat"])}
    pairs = [(c, fix[c["keyframe"]]) for c in metric_cams if c["keyframe"] in fix]
    if len(pairs) < 3:
        return None
    xy = np.array([[c["cx"], c["cy"]] for c, _ in pairs])
    if float(np.linalg.norm(xy.max(0) - xy.min(0))) < min_track_m:
        return None
    return fit_georef(xy, [f["lat"] for _, f in pairs], [f["lon"] for _, f in pairs])


def _transform_cameras(cams: list[dict], mats, T: np.ndarray, s: float) -> list[dict]:
    """Camera rows in the metric frame (same columns as cameras.parquet)."""
    from scipy.spatial.transform import Rotation

    Rm = T[:3, :3] / s
    out = []
    for row, (_, R, t) in zip(cams, mats):
        C = -R.T @ t
        Cm = T[:3, :3] @ C + T[:3, 3]
        R_new = R @ Rm.T
        t_new = -R_new @ Cm
        qx, qy, qz, qw = Rotation.from_matrix(R_new).as_quat()
        out.append({**row, "qw": qw, "qx": qx, "qy": qy, "qz": qz, "tx": t_new[0], "ty": t_new[1], "tz": t_new[2],
                    "cx": Cm[0], "cy": Cm[1], "cz": Cm[2]})
    return out


STAGE = Stage(name="scale", fn=scale, params=ScaleParams, inputs=("cloud", "cameras"), outputs=("cloud", "cameras"),
              optional_inputs=("frames",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
