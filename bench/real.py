"""Real-sample benchmark: a real pothole against its laser-scanned plaster mould, and
pictures of the real samples in ../shared/data (not pass/fail).

    .venv/bin/python -m bench.real [--samples model3,laila,walk,fox] [--figures docs/figures] [--work DIR]

model3 (pothole_stereo_fan_gtmold): two rectified stereo captures (L3/R3, L4/R4) of one pothole go
through the survey path (ingest -> SfM -> dense -> scale -> pothole stages). The rectified camera
is not readable from the .mat file, so SfM holds an assumed one fixed: focal = the smaller
calibrated fy (the Bouguet/MATLAB rectification convention), principal point at the image centre.
The calibrated baseline between the two cameras of a pair fixes the metric scale
(scale.method=stereo_baseline). SfM puts L3 and L4 (and R3, R4) at the same place, so this is in
effect one stereo pair seen twice; in a rectified pair the focal length scales depth (Z = f B / d)
but not the lateral size (X = x B / d), so an error in the assumed focal shows in depth only. The pothole stages then run with parameters scaled to a ~0.1 m
hole. The mould is a cast of the hole lying flat side (the road level) down on the scanner's
turntable, so its top surface, turned back over (a 180 degree rotation about x, not a mirror),
is the pothole's surface below the rim plane z = 0. It is registered to our levelled cloud by a
yaw search after matching centroids, then point-to-plane ICP (open3d, rigid, no scale). Two
surface figures: the ICP RMS (closest-point distance from the mould to our points, over the mould
points within the 4 mm ICP gate, the figure Fan et al. report) and the height RMS (ours - mould on
a 2 mm grid wherever both have points, no gate). Max depth, area (mould height >= the pothole
stage's edge depth) and volume come from the mould's 1 mm height map and from our potholes table.

laila / walk / fox: the survey path as in bench_survey --real; laila and the walk video have no
camera height or GNSS, so their clouds are scaled with an assumed camera height (printed; the
pothole figures are then only as metric as that guess); fox's camera centres are compared with
the COLMAP poses of transforms.json.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.survey import DATA, _print_table, fox_centres, grid_phase_figures, road_coverage
from flows.pipelines import SURVEY, parse_params
from flows.potholes import detect_potholes
from flows.survey import run_survey
from stages.geometry.msac import fit_plane
from stages.geometry.transform import apply, umeyama
from stages.potholes.heatmap import load_grid
from stages.potholes.road_grid import read_transform
from stages.signs.stereo_depth import StereoDepthParams, sgbm_disparity
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.runner import Session
from storage.tables import read_rows
from storage.tables import table_meta as read_table_meta

MODEL3 = "pothole_stereo_fan_gtmold/model3"
MODEL3_FRAMES = ("left/L3.png", "right/R3.png", "left/L4.png", "right/R4.png")  # left, right of each capture
# close range: every keyframe is a reference matched and checked against the other camera of its rig (the
# two captures of one camera are ~0 baseline apart); fine voxels; matching and consistency thresholds loosened
# until the dark pothole floor stops losing most of its pixels (coverage, not the mould, chose them)
MODEL3_DENSE = {"mode": "fronto", "depth_width": 1040, "ref_stride": 1, "source_offsets": (-1, 1), "n_planes": 64,
                "fine_planes": 13, "window": 9, "voxel": 0.0025, "min_texture": 1.0, "min_zncc": 0.4,
                "consistency_tol": 0.02}
# the pothole stages' road-scale defaults (5 m tiles, 0.1 m road cells, >= 0.1 m potholes) scaled to a 1 m patch
MODEL3_POTHOLES = {
    "tiles": {"length_m": 0.5}, "plane_fit": {"max_distance_m": 0.003},
    "road_isolate": {"cell_m": 0.01, "surface_sigma_m": 0.1, "start_band_m": 0.03, "height_band_m": 0.03,
                     "max_spread_m": 0.01, "step_m": 0.03, "above_max_m": 0.01, "below_max_m": 0.1, "close_m": 0.03,
                     "min_area_m2": 0.05},
    "potholes": {"surface_sigma_m": 0.06, "coarse_sigma_m": 0.2, "min_depth_m": 0.008, "rim_depth_m": 0.003,
                 "edge_depth_m": 0.0025, "max_growth_m": 0.03, "blunder_m": 0.01, "min_diameter_m": 0.03,
                 "ring_m": 0.015}}
MOULD_CELL_M = 0.001


def artifacts(results: dict) -> dict:
    """The pothole steps' artifacts the figures read, by what they are."""
    return {"potholes": results["distresses"].outputs["potholes"], "grid": results["potholes"].outputs["grid"],
            "pothole_cloud": results["distresses"].outputs["cloud"], "transform": results["level"].outputs["transform"]}


def stereo_calibration(path: Path) -> dict:
    """Rectified-camera intrinsics and baseline (m) from stereoParams_extracted.txt (MATLAB stereoParameters)."""
    text = path.read_text()

    def matrix(name: str) -> np.ndarray:
        m = re.search(rf"^{name}\s*=\s*(\[\[.*?\]\])", text, re.M)
        return np.array(json.loads(m.group(1)))

    T = np.array(json.loads(re.search(r"^T\s*~?=\s*(\[.*?\])", text, re.M).group(1)))
    K1, K2 = matrix("K1"), matrix("K2")
    return {"f_px": float(min(K1[1, 1], K2[1, 1])), "baseline_m": float(np.linalg.norm(T)) / 1000.0}  # T in mm


def model3_drive(model3: Path, work: Path) -> Path:
    """A drive folder for model3: the four images as frames (left, right, left, right) and drive.json."""
    import cv2

    drive = work / "model3_drive"
    (drive / "frames").mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(MODEL3_FRAMES):
        link = drive / "frames" / f"{i}_{Path(name).name}"
        if not link.exists():
            link.symlink_to(model3 / name)
    h, w = cv2.imread(str(model3 / MODEL3_FRAMES[0]), cv2.IMREAD_GRAYSCALE).shape
    cal = stereo_calibration(model3 / "stereoParams_extracted.txt")
    meta = {"source": "frames", "stereo_baseline_m": cal["baseline_m"], "stereo_pairs": [[0, 1], [2, 3]],
            "intrinsics": {"fx": cal["f_px"], "fy": cal["f_px"], "cx": w / 2, "cy": h / 2, "width": w, "height": h}}
    (drive / "drive.json").write_text(json.dumps(meta, indent=1))
    return drive


def mould_surface(path: Path) -> np.ndarray:
    """The mould's top surface on a 1 mm grid (highest point per cell), turned back into the pothole:
    (N, 3) metres, rim plane z = 0, the hole below it."""
    xyz = read_cloud(path).xyz.astype(np.float64)
    if np.ptp(xyz, axis=0).max() > 1.0:  # the scanner writes millimetres
        xyz = xyz / 1000.0
    xyz[:, 2] -= xyz[:, 2].min()
    cells = np.floor(xyz[:, :2] / MOULD_CELL_M).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    top = np.full(inverse.max() + 1, -np.inf)
    np.maximum.at(top, inverse, xyz[:, 2])
    centres = np.zeros((len(top), 2))
    np.add.at(centres, inverse, xyz[:, :2])
    centres /= np.bincount(inverse)[:, None]
    surface = np.column_stack([centres, top])
    return surface * np.array([1.0, -1.0, -1.0])  # 180 degrees about x: the cast face points down again


def depth_figures(surface: np.ndarray, edge_depth_m: float) -> dict:
    """Max depth, area and volume of a pothole surface given as cells of MOULD_CELL_M (z < 0 is depth)."""
    d = -surface[:, 2]
    inside = d >= edge_depth_m
    a = MOULD_CELL_M ** 2
    return {"max_depth_m": float(d.max()), "area_m2": float(inside.sum() * a), "volume_m3": float(d[inside].sum() * a)}


def pothole_patch(levelled: np.ndarray, centre_xy: np.ndarray, radius: float, ring: tuple[float, float]) -> np.ndarray:
    """Our points within `radius` of the pothole centre, in a frame whose z = 0 is the rim plane (the
    MSAC plane of the annulus `ring`), z up, origin at the centre."""
    r = np.linalg.norm(levelled[:, :2] - centre_xy, axis=1)
    ann = levelled[(r >= ring[0]) & (r <= ring[1])]
    fit = fit_plane(ann, max_distance=0.002, seed=0)
    n = fit.normal if fit.normal[2] > 0 else -fit.normal
    d = fit.d if fit.normal[2] > 0 else -fit.d
    pts = levelled[r <= radius]
    z = pts @ n + d
    return np.column_stack([pts[:, :2] - centre_xy, z])


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def register_mould(mould: np.ndarray, ours: np.ndarray, max_corr_m: float = 0.004) -> dict:
    """Rigid transform of the mould surface onto our pothole: centroid + yaw search, then ICP."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    tree = cKDTree(ours)
    deep_ours = ours[ours[:, 2] < -0.005]
    deep_mould = mould[mould[:, 2] < -0.005]
    shift = np.r_[deep_ours[:, :2].mean(0) - deep_mould[:, :2].mean(0), 0.0] if len(deep_ours) else np.zeros(3)
    centre = deep_mould.mean(0)
    best = None
    for yaw in np.radians(np.arange(0, 360, 10)):
        moved = (mould - centre) @ _yaw(yaw).T + centre + shift
        dist, _ = tree.query(moved, distance_upper_bound=0.01)
        score = np.mean(np.minimum(dist, 0.01) ** 2)
        if best is None or score < best[0]:
            best = (score, yaw)
    T0 = np.eye(4)
    T0[:3, :3] = _yaw(best[1])
    T0[:3, 3] = centre + shift - _yaw(best[1]) @ centre
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mould))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ours))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.004, max_nn=30))
    icp = o3d.pipelines.registration.registration_icp(
        src, dst, max_corr_m, T0, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
    T = np.asarray(icp.transformation)
    moved = apply(T, mould)
    dist, _ = tree.query(moved)
    near = dist <= max_corr_m
    return {"T": T, "moved": moved, "rms_m": float(np.sqrt(np.mean(dist[near] ** 2))),
            "dz_m": float(moved[:, 2].mean() - mould[:, 2].mean()),  # how far ICP moved the mould off the rim plane
            "matched_fraction": float(near.mean()), "yaw_deg": float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))}


def sgbm_cloud(model3: Path, width: int, num_disparities: int = 256) -> Cloud:
    """The check that skips SfM: L3/R3 through our SGBM (stages.signs.stereo_depth) at `width` pixels, with the same
    assumed rectified camera; points in metres, x right, y forward, z up (the left camera's frame turned)."""
    import cv2

    left, right = (cv2.imread(str(model3 / name)) for name in MODEL3_FRAMES[:2])
    full_width = left.shape[1]
    h = round(left.shape[0] * width / full_width)
    left, right = (cv2.resize(im, (width, h), interpolation=cv2.INTER_AREA) for im in (left, right))
    cal = stereo_calibration(model3 / "stereoParams_extracted.txt")
    disp, valid = sgbm_disparity(left, right, StereoDepthParams(num_disparities=num_disparities))
    f, B = cal["f_px"] * width / full_width, cal["baseline_m"]
    v, u = np.nonzero(valid)
    d = disp[v, u]
    x, y, z = (u + 0.5 - width / 2) * B / d, (v + 0.5 - h / 2) * B / d, f * B / d
    return Cloud(xyz=np.column_stack([x, z, -y]), rgb=left[v, u, ::-1].copy(),
                 meta={"units": "m", "frame": "model3 left camera, turned z up"})


def mould_comparison(data: Path, cloud_xyz: np.ndarray, transform: Path, pothole: dict, prefix: str, row: dict):
    """Register each mould scan to the reconstructed pothole; add the figures to `row`; return the closest scan."""
    row.update({f"{prefix}_max_depth_mm": 1000 * pothole["max_depth_m"], f"{prefix}_area_cm2": 1e4 * pothole["area_m2"],
                f"{prefix}_volume_cm3": 1e6 * pothole["volume_m3"], f"{prefix}_diameter_mm": 1000 * pothole["diameter_m"]})
    levelled = apply(read_transform(transform), cloud_xyz)
    ours = pothole_patch(levelled, np.array([pothole["s_m"], pothole["t_m"]]), 0.09, (0.06, 0.09))
    best = None
    for scan in sorted((data / MODEL3 / "gt").glob("model_*.ply")):
        mould = mould_surface(scan)
        reg = register_mould(mould, ours)
        _, height_rms, overlap = height_difference(ours, reg["moved"])
        key = f"{prefix}_vs_{scan.stem}"
        row.update({f"{key}_icp_rms_mm": 1000 * reg["rms_m"], f"{key}_icp_matched_pct": 100 * reg["matched_fraction"],
                    f"{key}_height_rms_mm": 1000 * height_rms, f"{key}_overlap_pct": 100 * overlap,
                    f"{key}_icp_dz_mm": 1000 * reg["dz_m"]})
        if best is None or reg["rms_m"] < best[1]["rms_m"]:
            best = (scan.stem, reg)
    return ours, best


def run_model3(data: Path, work: Path, figures: Path | None, dense_overrides: dict | None = None) -> dict:
    """model3 through the survey path and the pothole stages, compared with the four mould scans; the same
    pothole stages on a direct SGBM cloud of one pair as a check."""
    drive = model3_drive(data / MODEL3, work)
    o = {"ingest": {"target_motion": 0.0}, "dense": {**MODEL3_DENSE, **(dense_overrides or {})}}
    row: dict = {"input": "model3 (stereo + mould)"}
    edge = MODEL3_POTHOLES["potholes"]["edge_depth_m"]
    mould_stats = {}
    for scan in sorted((data / MODEL3 / "gt").glob("model_*.ply")):
        gt = mould_stats[scan.stem] = depth_figures(mould_surface(scan), edge)
        row.update({f"{scan.stem}_max_depth_mm": 1000 * gt["max_depth_m"], f"{scan.stem}_area_cm2": 1e4 * gt["area_m2"],
                    f"{scan.stem}_volume_cm3": 1e6 * gt["volume_m3"]})
    t0 = time.perf_counter()
    with Session.open(work / "store_model3", survey_id="model3", flow="bench") as session:
        results = run_survey(session, drive, o, until="scale")
        arts = artifacts(detect_potholes(session, results["scale"].outputs["cloud"], MODEL3_POTHOLES))
        row["total_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        sgbm_path = write_las(work / "model3_sgbm.laz", sgbm_cloud(data / MODEL3, MODEL3_DENSE["depth_width"]))
        sgbm_arts = artifacts(detect_potholes(session, sgbm_path, MODEL3_POTHOLES))
        row["sgbm_check_s"] = time.perf_counter() - t1
    row.update({f"{k}_s": r.seconds for k, r in results.items()})
    sm, scm = results["sfm"].metrics, results["scale"].metrics
    row.update(registered=f"{sm['registered']}/{sm['keyframes']}", dense_points=results["dense"].metrics["dense_points"],
               scale_method=scm["scale_method"], scale_rel_unc=scm["scale_rel_uncertainty"])
    panels = []
    for prefix, a, cloud_path in (("ours", arts, results["scale"].outputs["cloud"].path), ("sgbm", sgbm_arts, sgbm_path)):
        found = read_rows(a["potholes"].path)
        row[f"{prefix}_potholes_found"] = len(found)
        if not found:
            continue
        p = max(found, key=lambda r: r["volume_m3"])
        patch, best = mould_comparison(data, read_cloud(cloud_path).xyz, a["transform"].path, p, prefix, row)
        panels.append((prefix, patch, best, p))
    if figures is not None and panels:
        model3_figure(figures / "model3_vs_mould.png", panels, mould_stats)
    return row


def height_grid(pts: np.ndarray, half_width: float = 0.07, cell: float = 0.002) -> np.ndarray:
    """Mean z per cell of a square grid centred on the origin; NaN where no point falls (no interpolation)."""
    n = int(round(2 * half_width / cell))
    ij = np.floor((pts[:, :2] + half_width) / cell).astype(int)
    ok = ((ij >= 0) & (ij < n)).all(1)
    flat = ij[ok, 1] * n + ij[ok, 0]
    counts = np.bincount(flat, minlength=n * n)
    sums = np.bincount(flat, weights=pts[ok, 2], minlength=n * n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan).reshape(n, n)


def height_difference(ours: np.ndarray, mould: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(ours - mould on the 2 mm grid, its RMS where both have data, the mould cells with ours present)."""
    a, b = height_grid(ours), height_grid(mould)
    both = np.isfinite(a) & np.isfinite(b)
    diff = np.where(both, a - b, np.nan)
    return diff, float(np.sqrt(np.nanmean(diff ** 2))), float(both.sum() / np.isfinite(b).sum())


MODEL3_LABELS = {"ours": "ours: SfM + dense, stereo-baseline scale", "sgbm": "check: SGBM on L3/R3, no SfM"}


def model3_figure(path: Path, panels: list[tuple[str, np.ndarray, tuple, dict]], mould_stats: dict) -> None:
    """Per reconstruction (ours, the SGBM check): its depth map around the pothole, the registered mould's, and
    their difference (2 mm cells, blank = no data)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(len(panels), 3, figsize=(12, 0.4 + 3.6 * len(panels)), constrained_layout=True, squeeze=False)
    ext = [-70, 70, -70, 70]
    for row, (prefix, patch, (key, reg), pothole) in zip(ax, panels):
        diff, rms, _ = height_difference(patch, reg["moved"])
        vmax = 1000 * max(float(-reg["moved"][:, 2].min()), pothole["max_depth_m"])
        gt = mould_stats[key]
        for a, z, title in ((row[0], height_grid(patch), f"{MODEL3_LABELS[prefix]}\nmax depth "
                             f"{1000 * pothole['max_depth_m']:.1f} mm, area {1e4 * pothole['area_m2']:.1f} cm2, "
                             f"volume {1e6 * pothole['volume_m3']:.1f} cm3"),
                            (row[1], height_grid(reg["moved"]), f"laser-scanned mould {key}, registered\nmax depth "
                             f"{1000 * gt['max_depth_m']:.1f} mm, area {1e4 * gt['area_m2']:.1f} cm2, "
                             f"volume {1e6 * gt['volume_m3']:.1f} cm3")):
            im = a.imshow(-1000 * z, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=vmax)
            a.set_title(title, fontsize=8)
        fig.colorbar(im, ax=row[:2].tolist(), label="depth below rim plane (mm)", shrink=0.8)
        im = row[2].imshow(1000 * diff, origin="lower", extent=ext, cmap="RdBu_r", vmin=-8, vmax=8)
        row[2].set_title(f"{prefix} - mould height: RMS {1000 * rms:.1f} mm\n"
                         f"(ICP closest-point RMS {1000 * reg['rms_m']:.1f} mm)", fontsize=8)
        fig.colorbar(im, ax=row[2], label="mm", shrink=0.8)
    for a in ax[-1]:
        a.set_xlabel("mm (levelled road frame)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=72)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.real", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", default="model3", help="comma-separated: model3, " + ", ".join(SURVEYS))
    ap.add_argument("--figures", type=Path, default=None, help="write the PNG figures here (e.g. docs/figures)")
    ap.add_argument("--work", type=Path, default=None, help="keep stores here (reruns are cached)")
    ap.add_argument("--data", type=Path, default=DATA, help=f"the real samples (default {DATA})")
    ap.add_argument("--dense", action="append", default=[], metavar="KEY=VALUE",
                    help="dense parameter overrides for model3, e.g. --dense depth_width=520")
    ap.add_argument("--param", "-p", action="append", default=[], metavar="STAGE.KEY=VALUE",
                    help="stage parameter overrides for laila/walk/fox, e.g. -p dense.depth_width=640")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_real_"))
    work.mkdir(parents=True, exist_ok=True)
    if not args.data.is_dir():
        print(f"real samples not found at {args.data}: skipped (give --data)")
        return 0
    rows = []
    names = [n for n in args.samples.split(",") if n]
    unknown = [n for n in names if n != "model3" and n not in SURVEYS]
    if unknown:
        ap.error(f"unknown sample(s) {', '.join(unknown)}; have model3, {', '.join(SURVEYS)}")
    for name in names:
        if name == "model3":
            rows.append(run_model3(args.data, work, args.figures, dict(kv.split("=", 1) for kv in args.dense)))
        else:
            rows.append(run_sample(name, args.data, work, args.figures, args.param))
        _print_table(rows[-1:])
    print(f"\nwork folder: {work}")
    return 0


# (source under the data root, survey options as in bench_survey --real, assumed camera height m or None);
# laila and walk run on the defaults; fox is no road (fronto) and keeps all 50 photos
SURVEYS = {
    "laila": ("pothole_road_seq_laila/Scene2", [], 1.0),
    "walk": ("pothole_videos/damaged_road_walk_prabhakarsharma.mp4", [], 1.2),
    "fox": ("sfm_fox_instantngp/images", ["ingest.target_motion=0.0", "dense.mode=fronto", "sfm.max_height_change=0"],
            None),
    # the "a letterboxed, watermarked clip behaves like the same clip uncropped", on real footage: the walk
    # re-encoded as it is, and re-encoded (same encoder) in a 4:3 letterbox with a watermark over the picture and a
    # caption in the lower bar, both written into the work folder
    "walk_reencoded": ("pothole_videos/damaged_road_walk_prabhakarsharma.mp4", [], 1.2),
    "walk_letterboxed": ("pothole_videos/damaged_road_walk_prabhakarsharma.mp4", [], 1.2),
}
LETTERBOX_PX = 60
REENCODED = {"walk_reencoded": False, "walk_letterboxed": True}  # sample -> in a letterbox


def reencoded(source: Path, out: Path, letterbox: bool) -> Path:
    """`source` written again with libx264 (crf 17, libx264's default preset), in a black letterbox with static overlays
    when asked: a watermark over the picture (the generator's `overlay` burns one into the bar only) and a caption
    in the lower bar."""
    import av
    import cv2

    from stages.synth.render import write_video

    if out.is_file():
        return out

    def frames(src):
        for frame in src.decode(src.streams.video[0]):
            rgb = frame.to_ndarray(format="rgb24")
            if letterbox:
                h = rgb.shape[0]
                rgb = np.pad(rgb, ((LETTERBOX_PX, LETTERBOX_PX), (0, 0), (0, 0)))
                cv2.putText(rgb, "(c) StreetCam", (12, LETTERBOX_PX + 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8,
                            (235, 235, 235), 2, cv2.LINE_AA)
                cv2.putText(rgb, "SURVEY 2026-12-24  CAM 1", (12, h + LETTERBOX_PX + 38), cv2.FONT_HERSHEY_SIMPLEX,
                            0.7, (200, 200, 200), 1, cv2.LINE_AA)
            yield rgb

    with av.open(str(source)) as src:
        return write_video(out, frames(src), float(src.streams.video[0].average_rate), crf=17, preset="medium")


def run_sample(name: str, data: Path, work: Path, figures: Path | None, extra: list[str] = ()) -> dict:
    """A real sample through the survey path; laila and walk on to potholes with an assumed camera height."""
    source, overrides, height_m = SURVEYS[name]
    source = data / source
    if name in REENCODED:
        source = reencoded(source, work / f"{name}.mp4", letterbox=REENCODED[name])
    overrides = [*overrides, *extra]
    metric = height_m is not None
    if metric:
        overrides = [*overrides, f"scale.camera_height_m={height_m}", "scale.method=camera_height"]
    o = parse_params(SURVEY, overrides)
    row: dict = {"input": name, "camera_height_assumed_m": height_m}
    t0 = time.perf_counter()
    with Session.open(work / f"store_{name}", survey_id=name, flow="bench") as session:
        results = run_survey(session, source, o, until=None if metric else "dense")
        arts = artifacts(results) if metric else None
        if metric:
            row["candidates_rejected"] = results["potholes"].metrics["n_rejected"]
    row["total_s"] = time.perf_counter() - t0
    row.update({f"{k}_s": results[k].seconds for k in ("ingest", "sfm", "dense", "scale") if k in results})
    sm = results["sfm"].metrics
    row.update(registered=f"{sm['registered']}/{sm['keyframes']}", off_road_keyframes=sm.get("off_road_keyframes", 0),
               n_models=sm["n_models"], mapping=sm.get("mapping"),
               registered_per_model=str(read_table_meta(results["sfm"].outputs["cameras"].path)
                                        .get("registered_per_model")),
               dense_points=results["dense"].metrics["dense_points"],
               consistent_pct=100 * results["dense"].metrics["consistent_fraction"],
               crop=str(results["ingest"].metrics.get("crop")),
               masked_pct=100 * results["ingest"].metrics.get("masked_fraction", 0.0))
    if metric:
        found = read_rows(arts["potholes"].path)
        row.update(scale_rel_unc_pct=100 * results["scale"].metrics["scale_rel_uncertainty"], potholes_found=len(found),
                   pothole_depths_mm=" ".join(f"{1000 * p['max_depth_m']:.0f}" for p in found),
                   potholes_water_filled=sum(bool(p["water_filled"]) for p in found))
        row.update(road_coverage(results))
        row.update(grid_phase_figures(results, work / f"grid_phase_{name}", o))
        if figures is not None:
            survey_figure(figures / f"{name}_top_view.png", name, height_m, results["scale"].outputs["cloud"].path, arts)
    if name == "fox":
        ours, ref = fox_centres(results, source)
        row.update(fox_matched_cameras=len(ours))
        if len(ours) >= 3:
            s, R, t = umeyama(ours, ref)
            aligned = s * ours @ R.T + t
            err = np.linalg.norm(aligned - ref, axis=1)
            radius = float(np.linalg.norm(ref - ref.mean(0), axis=1).mean())
            row["fox_centre_rms_pct_of_radius"] = 100 * float(np.sqrt((err ** 2).mean())) / radius
            if figures is not None:
                fox_figure(figures / "fox_poses.png", aligned, ref, row["fox_centre_rms_pct_of_radius"])
    return row


def survey_figure(path: Path, name: str, height_m: float, cloud_path: Path, arts: dict) -> None:
    """Top view of a metric survey cloud (colour) over the pothole stage's elevation grid, potholes outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = read_transform(arts["transform"].path)
    cloud = read_cloud(cloud_path)
    xyz = apply(T, cloud.xyz)
    elevation, _, (x0, y0, cell) = load_grid(arts["grid"].path)
    found = read_rows(arts["potholes"].path)
    ny, nx = elevation.shape
    ext = (x0, x0 + nx * cell, y0, y0 + ny * cell)
    fig, ax = plt.subplots(2, 1, figsize=(8, 1.2 + 13 * ny / max(nx, 1)), constrained_layout=True)
    # the cloud's colours averaged on the elevation grid's cells (a raster: small PNG, same cells as below)
    ij = np.floor((xyz[:, :2] - [x0, y0]) / cell).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    flat = ij[ok, 1] * nx + ij[ok, 0]
    n = np.bincount(flat, minlength=nx * ny)
    rgb = np.stack([np.bincount(flat, weights=cloud.rgb[ok, k].astype(float), minlength=nx * ny) for k in range(3)], -1)
    colour = np.where(n[:, None] > 0, rgb / np.maximum(n, 1)[:, None] / 255.0, 1.0).reshape(ny, nx, 3)
    ax[0].imshow(colour, origin="lower", extent=ext, interpolation="nearest")
    ax[0].set_title(f"{name}: dense cloud, top view ({len(xyz)} points; scale from an ASSUMED camera height "
                    f"of {height_m} m)", fontsize=9)
    im = ax[1].imshow(1000 * elevation, origin="lower", extent=ext, cmap="RdBu", vmin=-40, vmax=40,
                      interpolation="nearest")
    ax[1].set_facecolor("0.85")
    ax[1].set_title(f"elevation relative to the fitted road surface; {len(found)} pothole(s) found", fontsize=9)
    fig.colorbar(im, ax=list(ax), label="elevation (mm)", shrink=0.6)
    for p in found:
        ring = np.array([[float(v) for v in pt.split()] for pt in p["outline_wkt"][10:-2].split(",")])
        ring = apply(T, np.column_stack([ring, np.full(len(ring), p["z"])]))
        for a in ax:
            a.plot(ring[:, 0], ring[:, 1], "k-", lw=0.8)
        ax[1].annotate(f"{p['pothole_id']} {1000 * p['max_depth_m']:.0f} mm", (p["s_m"], p["t_m"]), fontsize=7,
                       xytext=(0, 8), textcoords="offset points", ha="center")
    for a in ax:
        a.set_xlim(ext[0], ext[1])
        a.set_ylim(ext[2], ext[3])
        a.set_aspect("equal")
        a.set_ylabel("m")
    ax[1].set_xlabel("m (levelled road frame)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=64)
    plt.close(fig)


def fox_figure(path: Path, ours: np.ndarray, ref: np.ndarray, rms_pct: float) -> None:
    """Our camera centres (similarity-aligned) against the COLMAP centres of transforms.json: top and side views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5), constrained_layout=True)
    for a, (i, j) in zip(ax, ((0, 1), (0, 2))):
        a.plot(ref[:, i], ref[:, j], "o", ms=6, mfc="none", mec="k", label="transforms.json (COLMAP)")
        a.plot(ours[:, i], ours[:, j], ".", ms=5, color="tab:red", label="ours, after a similarity")
        for p, q in zip(ours, ref):
            a.plot([p[i], q[i]], [p[j], q[j]], "-", color="tab:red", lw=0.6)
        a.set_aspect("equal")
        a.set_xlabel("xyz"[i])
        a.set_ylabel("xyz"[j])
    ax[0].legend(fontsize=8)
    fig.suptitle(f"fox: {len(ours)} camera centres, RMS {rms_pct:.2f}% of the ring radius", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)



if __name__ == "__main__":
    raise SystemExit(main())
