"""Clean a metric road cloud: drop duplicates (or thin to a voxel grid) and statistical outliers.

CloudCompare/PDAL-style statistical outlier removal: a point whose mean distance to its k nearest
neighbours is more than `std_ratio` standard deviations above the cloud's mean is dropped (open3d's
implementation, which is fast enough for 5 M points). Isolated specks above or below the road would
otherwise become false "potholes" or bias the plane fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from storage.pointcloud import read_cloud, write_las
from storage.stage import Stage, StageError, StageIO, stage_main


@dataclass(frozen=True)
class CleanParams:
    k_neighbors: int = 16
    std_ratio: float = 2.0
    voxel_m: float = 0.0  # 0: only exact duplicates (within 0.01 mm) are merged
    min_points: int = 100


def unique_voxels(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Index of the first point in each occupied voxel (sorted), keeping colours and extra columns."""
    q = (xyz - xyz.min(axis=0)) / voxel_m
    cells = np.floor(q).astype(np.int64)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2**62:
        key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, first = np.unique(key, return_index=True)
    else:
        _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first)


def statistical_inliers(xyz: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=k, std_ratio=std_ratio)
    return np.asarray(kept, dtype=np.int64)


def clean(io: StageIO, params: CleanParams) -> None:
    """Remove duplicate points and statistical outliers; counts go into the run record."""
    if params.k_neighbors < 2 or params.std_ratio <= 0:
        raise StageError(f"clean: need k_neighbors >= 2 and std_ratio > 0, got {params.k_neighbors}, {params.std_ratio}")
    cloud = read_cloud(io.input("cloud"))
    finite = np.isfinite(cloud.xyz).all(axis=1)
    if not finite.all():
        io.warn(f"clean: dropped {int((~finite).sum())} points with NaN/inf coordinates")
        cloud = cloud.subset(finite)
    if len(cloud) < params.min_points:
        raise StageError(f"clean: only {len(cloud)} usable points; at least {params.min_points} needed")
    n_in = len(cloud)
    keep = unique_voxels(cloud.xyz, params.voxel_m if params.voxel_m > 0 else 1e-5)
    n_dup = n_in - len(keep)
    cloud = cloud.subset(keep)
    kept = statistical_inliers(cloud.xyz, params.k_neighbors, params.std_ratio)
    n_sor = len(cloud) - len(kept)
    cloud = cloud.subset(kept)
    write_las(io.output("cloud", "clean.laz", kind="pointcloud"), cloud)
    io.metric("n_in", n_in)
    io.metric("n_duplicates_removed", n_dup)
    io.metric("n_outliers_removed", n_sor)
    io.metric("n_out", len(cloud))
    io.rec.points("cloud/clean", cloud.xyz, colors=cloud.rgb)


STAGE = Stage(name="clean", fn=clean, params=CleanParams, inputs=("cloud",), outputs=("cloud",),
              doc="Statistical outlier removal and duplicate/voxel thinning.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
