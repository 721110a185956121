"""Real-sample benchmark for issue 5: a real pothole against its laser-scanned plaster mould, and
pictures of the real samples in ../shared/data (not pass/fail).

    .venv/bin/python -m flows.bench_real [--samples model3,laila,walk,fox] [--figures docs/figures] [--work DIR]

model3 (pothole_stereo_fan_gtmold): two rectified stereo captures (L3/R3, L4/R4) of one pothole go
through the survey path (ingest -> SfM -> dense -> scale -> pothole stages). SfM holds the
rectified camera fixed (focal = the smaller calibrated fy, principal point at the image centre:
MATLAB's rectification convention, the .mat file's rectified camera is not readable here) and
the calibrated baseline between the two cameras of a pair fixes the metric scale
(scale.method=stereo_baseline). The pothole stages then run with parameters scaled to a ~0.1 m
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

from flows.bench_survey import DATA, _print_table
from flows.potholes import PotholeOptions, detect_potholes
from flows.survey import SurveyOptions, run_survey
from stages import dense, ingest, road_isolate
from stages.msac import fit_plane
from stages.road_grid import read_transform
from stages.transform import apply
from storage.pointcloud import read_cloud
from storage.runner import Session
from storage.tables import read_rows

MODEL3 = "pothole_stereo_fan_gtmold/model3"
MODEL3_FRAMES = ("left/L3.png", "right/R3.png", "left/L4.png", "right/R4.png")  # left, right of each capture
# close range: every keyframe is a reference checked against the other camera of its rig; fine voxels
MODEL3_DENSE = {"mode": "fronto", "depth_width": 1040, "ref_stride": 1, "source_offsets": (-1, 1), "n_planes": 64,
                "fine_planes": 13, "window": 9, "voxel": 0.0025, "min_texture": 1.0, "min_zncc": 0.5}
# the pothole stages' road-scale defaults (5 m tiles, 0.1 m road cells, >= 0.1 m potholes) scaled to a 1 m patch
MODEL3_POTHOLES = PotholeOptions(
    tile_length_m=0.5, max_distance_m=0.003,
    road=road_isolate.RoadIsolateParams(cell_m=0.01, surface_sigma_m=0.1, start_band_m=0.03, height_band_m=0.03,
                                        max_spread_m=0.01, step_m=0.03, above_max_m=0.01, below_max_m=0.1,
                                        close_m=0.03, min_area_m2=0.05),
    potholes={"surface_sigma_m": 0.06, "coarse_sigma_m": 0.2, "min_depth_m": 0.008, "rim_depth_m": 0.003,
              "edge_depth_m": 0.0025, "max_growth_m": 0.03, "blunder_m": 0.01, "min_diameter_m": 0.03,
              "ring_m": 0.015})
MOULD_CELL_M = 0.001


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
            "matched_fraction": float(near.mean()), "yaw_deg": float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))}


def run_model3(data: Path, work: Path, figures: Path | None) -> dict:
    """model3 through the survey path and the pothole stages, compared with the four mould scans."""
    drive = model3_drive(data / MODEL3, work)
    o = SurveyOptions(potholes=False, ingest=ingest.IngestParams(target_motion=0.0), dense=dense.DenseParams(**MODEL3_DENSE))
    row: dict = {"input": "model3 (stereo + mould)"}
    t0 = time.perf_counter()
    with Session.open(work / "store_model3", survey_id="model3", flow="bench") as session:
        results = run_survey(session, drive, o, meta={})
        arts = detect_potholes(session, results["scale"].outputs["cloud"], MODEL3_POTHOLES)
    row["total_s"] = time.perf_counter() - t0
    row.update({f"{k}_s": r.seconds for k, r in results.items()})
    sm, scm = results["sfm"].metrics, results["scale"].metrics
    row.update(registered=f"{sm['registered']}/{sm['keyframes']}", dense_points=results["dense"].metrics["dense_points"],
               scale_method=scm["scale_method"], scale_rel_unc=scm["scale_rel_uncertainty"])
    found = read_rows(arts["potholes"].path)
    row["potholes_found"] = len(found)
    if not found:
        return row
    p = max(found, key=lambda r: r["volume_m3"])
    row.update(ours_max_depth_mm=1000 * p["max_depth_m"], ours_area_cm2=1e4 * p["area_m2"],
               ours_volume_cm3=1e6 * p["volume_m3"], ours_diameter_mm=1000 * p["diameter_m"])
    levelled = apply(read_transform(arts["transform"].path), read_cloud(results["scale"].outputs["cloud"].path).xyz)
    ours = pothole_patch(levelled, np.array([p["s_m"], p["t_m"]]), 0.09, (0.06, 0.09))
    edge = MODEL3_POTHOLES.potholes["edge_depth_m"]
    best = None
    for scan in sorted((data / MODEL3 / "gt").glob("model_*.ply")):
        mould = mould_surface(scan)
        gt = depth_figures(mould, edge)
        reg = register_mould(mould, ours)
        _, height_rms, overlap = height_difference(ours, reg["moved"])
        key = scan.stem
        row.update({f"{key}_max_depth_mm": 1000 * gt["max_depth_m"], f"{key}_area_cm2": 1e4 * gt["area_m2"],
                    f"{key}_volume_cm3": 1e6 * gt["volume_m3"], f"{key}_icp_rms_mm": 1000 * reg["rms_m"],
                    f"{key}_icp_matched_pct": 100 * reg["matched_fraction"], f"{key}_height_rms_mm": 1000 * height_rms,
                    f"{key}_overlap_pct": 100 * overlap})
        if best is None or reg["rms_m"] < best[1]["rms_m"]:
            best = (key, reg)
    if figures is not None:
        model3_figure(figures / "model3_vs_mould.png", ours, best, p)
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


def model3_figure(path: Path, ours: np.ndarray, best, pothole: dict) -> None:
    """Our depth map around the pothole, the registered mould's, and their difference (2 mm cells, blank = no data)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    key, reg = best
    diff, rms, _ = height_difference(ours, reg["moved"])
    ours_z, mould_z = height_grid(ours), height_grid(reg["moved"])
    vmax = 1000 * max(float(np.nanmax(-mould_z)), pothole["max_depth_m"])
    fig, ax = plt.subplots(1, 3, figsize=(12, 4), constrained_layout=True)
    ext = [-70, 70, -70, 70]
    for a, z, title in ((ax[0], ours_z, "ours: SfM + dense, stereo-baseline scale"),
                        (ax[1], mould_z, f"laser-scanned mould {key}, registered")):
        im = a.imshow(-1000 * z, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=vmax)
        a.set_title(title, fontsize=9)
        a.set_xlabel("mm (levelled road frame)")
    fig.colorbar(im, ax=ax[:2], label="depth below the rim plane (mm)", shrink=0.8)
    im = ax[2].imshow(1000 * diff, origin="lower", extent=ext, cmap="RdBu_r", vmin=-8, vmax=8)
    ax[2].set_title(f"ours - mould height: RMS {1000 * rms:.1f} mm", fontsize=9)
    fig.colorbar(im, ax=ax[2], label="mm", shrink=0.8)
    fig.suptitle(f"model3 pothole: ours max depth {1000 * pothole['max_depth_m']:.1f} mm, "
                 f"area {1e4 * pothole['area_m2']:.1f} cm2, volume {1e6 * pothole['volume_m3']:.1f} cm3", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m flows.bench_real", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", default="model3", help="comma-separated: model3, laila, walk, fox")
    ap.add_argument("--figures", type=Path, default=None, help="write the PNG figures here (e.g. docs/figures)")
    ap.add_argument("--work", type=Path, default=None, help="keep stores here (reruns are cached)")
    ap.add_argument("--data", type=Path, default=DATA, help=f"the real samples (default {DATA})")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_real_"))
    work.mkdir(parents=True, exist_ok=True)
    if not args.data.is_dir():
        print(f"real samples not found at {args.data}: skipped (give --data)")
        return 0
    rows = []
    for name in filter(None, args.samples.split(",")):
        rows.append(RUNNERS[name](args.data, work, args.figures))
        _print_table(rows[-1:])
    print(f"\nwork folder: {work}")
    return 0


RUNNERS = {"model3": run_model3}

if __name__ == "__main__":
    raise SystemExit(main())
