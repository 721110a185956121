"""Clean a metric road cloud: drop duplicates (or thin to a voxel grid) and statistical outliers.

Isolated specks above or below the road would otherwise become false "potholes" or bias the plane fits.
Three outlier filters:

- ``local``: a point whose mean distance to its k nearest neighbours is more than `local_ratio` times
  the median of its neighbours' own mean distances is dropped (the local-density idea of LOF). A camera
  samples the road ever more sparsely with range, so a threshold for the whole cloud (``sor``) drops the
  far road as outliers for being sparse: on the real walk clip, 20% of the points with a 0.12-0.2 m
  footprint and 58% beyond, a quarter of the 10 cm cells the dense road reached. This one compares a
  point with its own neighbourhood, sparse or dense. ~7 s per million points on 2 cores (scipy's k-d tree;
  5 M points: 34 s, the grid filter 15 s).
- ``sor``: CloudCompare/PDAL-style statistical outlier removal: a point whose mean distance to its
  k nearest neighbours is more than `std_ratio` standard deviations above the cloud's mean is dropped
  (open3d's implementation). For clouds sampled evenly (a scanner's): ~10 s per million points.
- ``grid``: the same idea on a dense voxel grid, O(N): voxels are sized so a surface point expects
  about 4k points in its 3x3x3 voxel block; a point whose block holds fewer than k points (floaters
  in the air, isolated blunders) is dropped. Used for large clouds (``auto``: above 5 M points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from storage.pointcloud import read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main


@dataclass(frozen=True)
class CleanParams:
    k_neighbors: int = 16
    std_ratio: float = 2.0  # sor
    local_ratio: float = 2.0  # local
    voxel_m: float = 0.0  # 0: only exact duplicates (within 0.01 mm) are merged
    min_points: int = 100
    method: str = "auto"  # auto (local up to local_max_points, grid above) | local | sor | grid
    local_max_points: int = 5_000_000
    max_voxels: int = 40_000_000


def unique_voxels(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Index of the first point in each occupied voxel (sorted), keeping colours and extra columns."""
    q = (xyz - xyz.min(axis=0)) / voxel_m
    cells = np.floor(q).astype(np.int64)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2**62:
        key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    else:  # too many voxels for an exact key: a 64-bit hash (a collision is ~N^2 / 2^64 likely)
        c = cells.astype(np.uint64)
        with np.errstate(over="ignore"):
            key = (c[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (c[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) \
                ^ (c[:, 2] * np.uint64(0x165667B19E3779F9))
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def statistical_inliers(xyz: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=k, std_ratio=std_ratio)
    return np.asarray(kept, dtype=np.int64)


def local_inliers(xyz: np.ndarray, k: int, ratio: float) -> np.ndarray:
    """Indices of the points whose mean k-NN distance is at most `ratio` x their neighbours' median one."""
    from scipy.spatial import cKDTree

    tree, k = cKDTree(xyz), min(k, len(xyz) - 1)
    chunks = [slice(i, i + 250_000) for i in range(0, len(xyz), 250_000)]  # the distances a chunk at a time
    spread = np.empty(len(xyz))
    nbr = np.empty((len(xyz), k), np.int32)  # 64 bytes a point
    for c in chunks:
        d, n = tree.query(xyz[c], k=k + 1, workers=-1)
        spread[c], nbr[c] = d[:, 1:].mean(axis=1), n[:, 1:]
    local = np.concatenate([np.median(spread[nbr[c]], axis=1) for c in chunks])
    return np.flatnonzero(spread <= ratio * local)


def sparse_neighbourhood(xyz: np.ndarray, k: int, max_voxels: int) -> np.ndarray:
    """Bool mask of points with fewer than k points in their 3x3x3 voxel block (see module doc)."""
    from scipy import ndimage

    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    ext = np.maximum(hi - lo, 1e-6)
    footprint = max(float(ext[0] * ext[1]), 1e-6)
    density = len(xyz) / footprint  # points per m^2 of (mostly horizontal) surface
    voxel = max(float(np.sqrt(4 * k / (9 * density))), float(np.prod(ext) / max_voxels) ** (1 / 3), 1e-4)
    idx = ((xyz - lo) / voxel).astype(np.int64)
    dims = idx.max(axis=0) + 1
    flat = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    counts = np.bincount(flat, minlength=int(np.prod(dims))).reshape(dims).astype(np.float32)
    block = ndimage.uniform_filter(counts, size=3, mode="constant") * 27.0
    return block.ravel()[flat] < k - 0.5


def clean(io: StageIO, params: CleanParams) -> None:
    """Remove duplicate points and statistical outliers; counts go into the run record."""
    if params.k_neighbors < 2 or params.std_ratio <= 0 or params.local_ratio <= 1:
        raise StageError(f"clean: need k_neighbors >= 2, std_ratio > 0 and local_ratio > 1, got "
                         f"{params.k_neighbors}, {params.std_ratio}, {params.local_ratio}")
    cloud = read_cloud(io.input("cloud"))
    finite = np.isfinite(cloud.xyz).all(axis=1)
    if not finite.all():
        io.warn(f"clean: dropped {int((~finite).sum())} points with NaN/inf coordinates")
        cloud = cloud.subset(finite)
    if len(cloud) < params.min_points:
        raise StageError(f"clean: only {len(cloud)} usable points; at least {params.min_points} needed")
    # the canonical order (by x, then y, then z) for every chain (an imported cloud, a chunk of one, a
    # survey's): each later random subsample (level, MSAC) and keep-the-first choice (duplicates) is then
    # a function of the points, not of the order a file happened to list them in
    cloud = cloud.subset(np.lexsort(cloud.xyz.T[::-1]))
    n_in = len(cloud)
    keep = unique_voxels(cloud.xyz, params.voxel_m if params.voxel_m > 0 else 1e-5)
    n_dup = n_in - len(keep)
    cloud = cloud.subset(keep)
    method = params.method if params.method != "auto" else ("local" if len(cloud) <= params.local_max_points else "grid")
    if method == "local":
        kept = local_inliers(cloud.xyz, params.k_neighbors, params.local_ratio)
    elif method == "sor":
        kept = statistical_inliers(cloud.xyz, params.k_neighbors, params.std_ratio)
    elif method == "grid":
        kept = np.flatnonzero(~sparse_neighbourhood(cloud.xyz, params.k_neighbors, params.max_voxels))
    else:
        raise StageError(f"clean: unknown method {params.method!r}; use auto, local, sor or grid")
    n_sor = len(cloud) - len(kept)
    cloud = cloud.subset(kept)
    write_las(io.output("cloud", "clean.laz", kind="pointcloud"), cloud)
    io.metric("n_in", n_in)
    io.metric("n_duplicates_removed", n_dup)
    io.metric("n_outliers_removed", n_sor)
    io.metric("n_out", len(cloud))
    io.metric("outlier_method", method)
    io.rec.points("cloud/clean", cloud.xyz, colors=cloud.rgb)


STAGE = Stage(name="clean", fn=clean, params=CleanParams, inputs=("cloud",), outputs=("cloud",),
              doc="Statistical outlier removal and duplicate/voxel thinning.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
