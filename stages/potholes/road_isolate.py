"""Isolate the road surface automatically: keep the smooth, connected ground sheet around the road axis.

In the levelled frame the cloud is binned on a coarse grid. A smooth ground surface is fitted through
the cells near z = 0 (robustly, re-fitting without cells far off it). Road cells are those that sit on
that surface and are smooth (low height spread): curbs, verges behind them, cars, poles and vegetation
stand off the surface or are rough. The largest connected sheet of road cells is the road; its holes are
filled and its outline closed, so a pothole's interior is never cut out even though it sits below the
surface. Points are kept if their cell is road and they are not clutter above the surface.
A camera sees the far road in patches: a sheet within `close_m` of the road whose cells lie at the road's
own surface carried out to them joins it (a verge behind a curb stands above it), ring after ring, and the
road's edge ring of cells is dropped only where something not road lies beside it.
A road cut by a gap in the cloud (the end of a drive, a missed stretch) or by a line of rough cells
is several sheets along its axis (x of the levelled frame): a sheet of at least `min_sheet_fraction`
of the largest whose centre lies within the largest's central cross-section (10th-90th percentile of
y) continues the road (a rendered drive lost the last 40% of its road, and a pothole in it, to
'the largest sheet only'); verges and pavements beside the road do not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages.geometry.transform import apply
from stages.potholes.road_grid import Grid, masked_plane_smooth, read_transform, robust_surface
from storage.pointcloud import read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main


@dataclass(frozen=True)
class RoadIsolateParams:
    cell_m: float = 0.1
    surface_sigma_m: float = 1.0
    start_band_m: float = 0.3  # cells this close to the levelled plane seed the ground surface
    height_band_m: float = 0.04  # a road cell's mean is this close to the ground surface
    max_spread_m: float = 0.03  # and its points' height std is below this
    step_m: float = 0.05  # a height step this big to a neighbouring cell (a curb) is not road
    above_max_m: float = 0.03  # points higher than this above the surface are clutter
    edge_cells: int = 1  # cells dropped along the road's outer edge
    below_max_m: float = 0.5  # points deeper than this below the surface are noise, not potholes
    overhead_m: float = 1.0  # points this far above their cell's lowest are over the road (a tree's canopy)
    close_m: float = 0.3
    min_area_m2: float = 1.0
    min_sheet_fraction: float = 0.1
    max_patch_rings: int = 20  # patches joined outwards from the road, at most this many steps of close_m


def road_mask(levelled: np.ndarray, params: RoadIsolateParams) -> tuple[Grid, np.ndarray, np.ndarray]:
    """(grid, road cells (ny, nx) bool, ground surface height per cell)."""
    grid = Grid.covering(levelled[:, :2], params.cell_m)
    flat = grid.flat_index(levelled[:, :2])
    z = levelled[:, 2]
    # a cell is judged by what lies at its bottom: the road under a tree is still road (its canopy is clutter)
    lowest = np.full(grid.nx * grid.ny, np.inf)
    np.minimum.at(lowest, flat, z)
    low = z <= lowest[flat] + params.overhead_m
    flat, z = flat[low], z[low]
    counts = grid.counts(flat)
    mean = grid.mean(flat, z, counts)
    spread = np.sqrt(np.maximum(grid.mean(flat, z * z, counts) - mean * mean, 0.0))
    valid = counts > 0
    smooth = valid & (spread <= 3 * params.max_spread_m)
    # a coarse surface first (follows grade changes the single levelled plane does not), then a finer one
    coarse, _ = robust_surface(mean, smooth, 3.0 / params.cell_m, (0.15, 0.08),
                               start=smooth & (np.abs(mean) <= params.start_band_m))
    surface, _ = robust_surface(mean, smooth, params.surface_sigma_m / params.cell_m, (0.1, params.height_band_m),
                                start=smooth & (np.abs(mean - coarse) <= 0.1))
    off = mean - surface
    # a curb is a step between neighbouring cells; it must cut the road off from the verge behind it
    filled = np.where(valid, mean, np.nan)
    step = np.zeros(grid.shape)
    for axis in (0, 1):
        d = np.abs(np.diff(filled, axis=axis))
        d = np.nan_to_num(d, nan=0.0)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        before = np.pad(d, pad)
        pad[axis] = (0, 1)
        after = np.pad(d, pad)
        step = np.maximum(step, np.maximum(before, after))
    kerb = (step > params.step_m) & (off > -params.height_band_m)
    # on the road: not above the surface, and smooth unless below it (pothole walls are rough)
    road = (valid & (off <= params.height_band_m) & (off >= -params.below_max_m)
            & ((spread <= params.max_spread_m) | (off < -params.height_band_m)) & ~kerb)
    r = max(1, int(round(params.close_m / params.cell_m)))
    disk = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    labels, n = ndimage.label(road)  # 4-connected: a one-cell curb line must not leak diagonally
    if n == 0:
        return grid, np.zeros(grid.shape, bool), surface
    sizes = np.bincount(labels.ravel())[1:]
    largest = int(np.argmax(sizes)) + 1
    lo, hi = np.percentile(np.nonzero(labels == largest)[0], [10, 90])
    centre = ndimage.mean(np.indices(grid.shape)[0], labels, index=np.arange(1, n + 1))  # mean row (y)
    big = ((sizes >= max(params.min_sheet_fraction * sizes.max(), params.min_area_m2 / params.cell_m**2))
           & (centre >= lo) & (centre <= hi)) | (np.arange(1, n + 1) == largest)
    road = np.isin(labels, np.flatnonzero(big) + 1)
    road = _with_patches(road, labels, mean, params, disk)
    road = ndimage.binary_closing(np.pad(road, r), structure=disk)[r:-r, r:-r]
    road = ndimage.binary_fill_holes(road)
    # the outermost ring of cells holds the curb foot and gutter: half road, half curb. Only where something
    # that is not road lies beside it: where the cloud just ends (what the camera saw of the far road) the
    # edge cells are road (on the real walk clip, 7% of the road's cells)
    if params.edge_cells > 0:
        beside = ndimage.binary_dilation(valid & ~road, structure=np.ones((3, 3)), iterations=params.edge_cells)
        road &= ~beside
    return grid, road, surface


def _with_patches(road: np.ndarray, labels: np.ndarray, mean: np.ndarray, params: RoadIsolateParams,
                  disk: np.ndarray) -> np.ndarray:
    """The road and the patches of it a camera saw further out: sheets within close_m of it whose cells lie
    at the road's own surface carried out to them (a verge behind a curb stands above it)."""
    level = masked_plane_smooth(mean, road, params.surface_sigma_m / params.cell_m)
    on = np.abs(mean - level) <= params.height_band_m
    joined = np.zeros(labels.max() + 1, bool)
    joined[np.unique(labels[road])] = True
    for _ in range(params.max_patch_rings):
        near = np.unique(labels[ndimage.binary_dilation(road, structure=disk) & (labels > 0)])
        near = near[~joined[near]]
        if not len(near):
            break
        ok = near[ndimage.mean(on, labels, index=near) >= 0.8]  # four cells in five at the road's height
        if not len(ok):
            break
        joined[ok] = True
        road = road | np.isin(labels, ok)
    return road


def road_isolate(io: StageIO, params: RoadIsolateParams) -> None:
    """Keep the road surface (with its potholes) and drop curbs, verges, vehicles, poles and vegetation."""
    cloud = read_cloud(io.input("cloud"))
    matrix = read_transform(io.input("transform"))
    levelled = apply(matrix, cloud.xyz)
    grid, road, surface = road_mask(levelled, params)
    area = float(road.sum()) * params.cell_m**2
    if area < params.min_area_m2:
        raise StageError(f"road_isolate: no road found (the smooth ground sheets cover {area:.2f} m^2)")
    flat = grid.flat_index(levelled[:, :2])
    height = levelled[:, 2] - np.nan_to_num(surface.ravel()[flat])
    keep = road.ravel()[flat] & (height <= params.above_max_m) & (height >= -params.below_max_m)
    out = cloud.subset(keep)
    out.meta["input_to_level"] = matrix.tolist()
    write_las(io.output("cloud", "road.laz", kind="pointcloud"), out)
    io.metric("road_area_m2", area)
    io.metric("n_road_points", int(keep.sum()))
    io.metric("n_removed", int((~keep).sum()))
    io.metric("road_fraction", float(keep.mean()))
    io.rec.points("cloud/road", out.xyz, colors=out.rgb)


STAGE = Stage(name="road_isolate", fn=road_isolate, params=RoadIsolateParams, inputs=("cloud", "transform"),
              outputs=("cloud",), doc="Automatic road surface isolation (ground sheet + connectivity).")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
