"""One road plane per tile, by our MSAC, by a reproduced MATLAB two-plane procedure, or by Open3D for comparison.

Methods:
- ``msac``: stages.geometry.msac with the Torr–Zisserman truncated quadratic cost, adaptive trials, LS refit.
- ``report``: the MATLAB baseline this project is compared with, reproduced: ``pcfitplane`` (MSAC,
  truncated-linear cost, 99% confidence, at most 1000 trials, no refit) on the tile, then ``pcfitplane``
  again on the first plane's outliers; the second plane's inliers are its "pothole" points (plane index 1).
- ``open3d``: ``PointCloud.segment_plane`` (RANSAC + final refit) with the same threshold and trials.

Planes are fitted in the levelled frame and also given in the input frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from stages.geometry.msac import PlaneFit, fit_plane
from stages.geometry.transform import apply, invert
from stages.potholes.road_grid import read_transform
from stages.potholes.tiles import owner_index
from storage.pointcloud import read_cloud
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table

METHODS = ("msac", "report", "open3d")


@dataclass(frozen=True)
class PlaneFitParams:
    method: str = "msac"
    max_distance_m: float = 0.01  # the MATLAB baseline used 0.071 or 0.01
    confidence: float = 0.99
    max_trials: int = 1000
    cost: str = "quadratic"  # msac only; method=report is always "linear" (pcfitplane)
    seed: int = 0
    min_points: int = 200


def open3d_plane(xyz: np.ndarray, max_distance: float, trials: int, confidence: float) -> PlaneFit:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    model, idx = pcd.segment_plane(distance_threshold=max_distance, ransac_n=3, num_iterations=trials,
                                   probability=confidence)
    normal = np.asarray(model[:3], dtype=np.float64)
    scale = np.linalg.norm(normal)
    normal, d = normal / scale, float(model[3]) / scale
    if normal[2] < 0:
        normal, d = -normal, -d
    inliers = np.zeros(len(xyz), bool)
    inliers[np.asarray(idx, dtype=np.int64)] = True
    r = xyz @ normal + d
    cost = float(np.minimum(r * r, max_distance**2).mean())
    return PlaneFit(normal=normal, d=d, inliers=inliers, cost=cost, trials=-1,
                    rms=float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else float("nan"))


def fit_tile(xyz: np.ndarray, params: PlaneFitParams) -> list[PlaneFit]:
    """The plane(s) of one tile: one for msac/open3d, two for method=report."""
    if params.method == "open3d":
        return [open3d_plane(xyz, params.max_distance_m, params.max_trials, params.confidence)]
    if params.method == "msac":
        return [fit_plane(xyz, params.max_distance_m, confidence=params.confidence, max_trials=params.max_trials,
                          cost=params.cost, seed=params.seed)]
    kw = dict(confidence=params.confidence, max_trials=params.max_trials, cost="linear", refit=False,
              score_sample=None, seed=params.seed)
    first = fit_plane(xyz, params.max_distance_m, **kw)
    rest = xyz[~first.inliers]
    if len(rest) < 3:
        return [first]
    second = fit_plane(rest, params.max_distance_m, **kw)
    inliers = np.zeros(len(xyz), bool)
    inliers[np.flatnonzero(~first.inliers)[second.inliers]] = True
    return [first, PlaneFit(second.normal, second.d, inliers, second.cost, second.trials, second.rms)]


def plane_quad(fit: PlaneFit, pts: np.ndarray) -> np.ndarray:
    """Four corners of the tile's plane over its points' x/y extent (levelled frame), for the recording."""
    (x0, y0), (x1, y1) = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    xy = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    a, b, c = fit.normal
    return np.column_stack([xy, -(a * xy[:, 0] + b * xy[:, 1] + fit.d) / c])


def plane_in_input_frame(normal: np.ndarray, d: float, input_to_level: np.ndarray) -> list[float]:
    r, t = input_to_level[:3, :3], input_to_level[:3, 3]
    return [*(r.T @ normal).tolist(), float(normal @ t + d)]


def plane_fit(io: StageIO, params: PlaneFitParams) -> None:
    """Fit each tile's plane; write coefficients, inliers, MSAC cost, RMS residual and trials per tile."""
    if params.method not in METHODS:
        raise StageError(f"plane_fit: unknown method {params.method!r}; use one of {', '.join(METHODS)}")
    if not params.max_distance_m > 0:
        raise StageError(f"plane_fit: max_distance_m must be positive, got {params.max_distance_m}")
    cloud = read_cloud(io.input("cloud"))
    matrix = read_transform(io.input("transform"))
    tiles = read_rows(io.input("tiles"))
    levelled = apply(matrix, cloud.xyz)
    rows, skipped, seconds = [], [], 0.0
    for tile in tiles:
        sel = (levelled[:, 0] >= tile["x0"]) & (levelled[:, 0] < tile["x1"])
        pts = levelled[sel]
        if len(pts) < params.min_points:
            skipped.append(tile["tile_id"])
            continue
        t0 = time.perf_counter()
        fits = fit_tile(pts, params)
        dt = time.perf_counter() - t0
        seconds += dt
        for k, fit in enumerate(fits):
            a, b, c, d = fit.coefficients
            ai, bi, ci, di = plane_in_input_frame(fit.normal, fit.d, matrix)
            rows.append({"tile_id": tile["tile_id"], "plane": k, "method": params.method, "a": a, "b": b, "c": c,
                         "d": d, "a_input": ai, "b_input": bi, "c_input": ci, "d_input": di,
                         "n_points": len(pts), "n_inliers": int(fit.inliers.sum()), "msac_cost": fit.cost,
                         "rms_m": fit.rms, "trials": fit.trials, "max_distance_m": params.max_distance_m,
                         "seconds": dt})
        back = invert(matrix)
        io.rec.points(f"tiles/{tile['tile_id']}/points", apply(back, pts[fits[0].inliers][::20]))
        residual = min(1.0, fits[0].rms / max(params.max_distance_m, 1e-9))  # green: tight fit .. red: loose
        io.rec.mesh(f"tiles/{tile['tile_id']}/plane", apply(back, plane_quad(fits[0], pts)),
                    np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32),
                    colors=np.array([int(255 * residual), int(200 * (1 - residual)), 60, 110], dtype=np.uint8))
        io.rec.values(f"tiles/{tile['tile_id']}/plane", {"rms_m": fits[0].rms, "n_inliers": int(fits[0].inliers.sum()),
                                                          "n_points": len(pts)})
    if not rows:
        raise StageError(f"plane_fit: no tile has the {params.min_points} points a plane fit needs")
    if skipped:
        io.warn(f"plane_fit: {len(skipped)} tile(s) skipped for too few points: {', '.join(skipped[:5])}")
    write_table(io.output("planes", "plane_fits.parquet", kind="table"), rows, meta={"method": params.method})
    io.metric("n_planes", len(rows))
    io.metric("n_tiles_skipped", len(skipped))
    io.metric("fit_seconds", seconds)
    io.metric("points_per_s", float(len(cloud) / max(seconds, 1e-9)))
    io.metric("median_rms_m", float(np.median([r["rms_m"] for r in rows if r["plane"] == 0])))


def tile_planes(levelled: np.ndarray, tiles: list[dict], planes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Height of each point above the tile road planes, and the index of the tile owning it.

    Heights are blended linearly between neighbouring tile centres, so the reference is continuous
    across tile borders (a crowned road gives each tile a slightly different plane; a step at the
    border would otherwise read as a depression). Sparse tiles borrow the nearest fitted plane.
    """
    coef = np.full((len(tiles), 4), np.nan)
    index = {t["tile_id"]: i for i, t in enumerate(tiles)}
    for row in planes:
        if row["plane"] == 0:
            coef[index[row["tile_id"]]] = [row["a"], row["b"], row["c"], row["d"]]
    fitted = np.flatnonzero(~np.isnan(coef[:, 0]))
    if len(fitted) == 0:
        raise StageError("no tile has a road plane")
    centres = np.array([0.5 * (t["x0"] + t["x1"]) for t in tiles])[fitted]
    coef = coef[fitted]
    x = levelled[:, 0]
    lo = np.clip(np.searchsorted(centres, x) - 1, 0, len(centres) - 1)
    hi = np.minimum(lo + 1, len(centres) - 1)
    span = np.where(centres[hi] > centres[lo], centres[hi] - centres[lo], 1.0)
    w = np.clip((x - centres[lo]) / span, 0.0, 1.0)

    def above(k: np.ndarray) -> np.ndarray:
        c = coef[k]
        return (np.einsum("ij,ij->i", levelled, c[:, :3]) + c[:, 3]) / np.abs(c[:, 2])

    height = (1 - w) * above(lo) + w * above(hi)
    return height, owner_index(x, tiles)


def second_plane_points(levelled: np.ndarray, owner: np.ndarray, tiles: list[dict], planes: list[dict]
                        ) -> np.ndarray:
    """method=report's pothole points: outliers of a tile's road plane lying within the threshold of its second plane."""
    index = {t["tile_id"]: i for i, t in enumerate(tiles)}
    flag = np.zeros(len(levelled), bool)
    by_tile: dict[int, dict[int, dict]] = {}
    for row in planes:
        by_tile.setdefault(index[row["tile_id"]], {})[row["plane"]] = row
    for i, fits in by_tile.items():
        if 1 not in fits:
            continue
        sel = owner == i
        p = levelled[sel]
        r0 = np.abs(p @ np.array([fits[0][k] for k in "abc"]) + fits[0]["d"])
        r1 = np.abs(p @ np.array([fits[1][k] for k in "abc"]) + fits[1]["d"])
        flag[np.flatnonzero(sel)] = (r0 > fits[0]["max_distance_m"]) & (r1 <= fits[1]["max_distance_m"])
    return flag


STAGE = Stage(name="plane_fit", fn=plane_fit, params=PlaneFitParams, inputs=("cloud", "transform", "tiles"),
              outputs=("planes",), doc="Per-tile road planes: our MSAC, the MATLAB pcfitplane baseline, or Open3D.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
