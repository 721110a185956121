"""Isolate the road surface automatically: keep the smooth, connected ground sheet around the road axis.

In the levelled frame the cloud is binned on a coarse grid. A smooth ground surface is fitted through
the cells near z = 0 (robustly, re-fitting without cells far off it). Road cells are those that sit on
that surface and are smooth (low height spread): curbs, verges behind them, cars, poles and vegetation
stand off the surface or are rough. The largest connected sheet of road cells is the road; its holes are
filled and its outline closed, so a pothole's interior is never cut out even though it sits below the
surface. Points are kept if their cell is road and they are not clutter above the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages.road_grid import Grid, apply, read_transform, robust_surface
from storage.pointcloud import read_cloud, write_las
from storage.stage import Stage, StageError, StageIO, stage_main


@dataclass(frozen=True)
class RoadIsolateParams:
    cell_m: float = 0.1
    surface_sigma_m: float = 1.0
    start_band_m: float = 0.3  # cells this close to the levelled plane seed the ground surface
    height_band_m: float = 0.04  # a road cell's mean is this close to the ground surface
    max_spread_m: float = 0.03  # and its points' height std is below this
    above_max_m: float = 0.05  # points higher than this above the surface are clutter
    below_max_m: float = 0.5  # points deeper than this below the surface are noise, not potholes
    close_m: float = 0.3
    min_area_m2: float = 1.0


def road_mask(levelled: np.ndarray, params: RoadIsolateParams) -> tuple[Grid, np.ndarray, np.ndarray]:
    """(grid, road cells (ny, nx) bool, ground surface height per cell)."""
    grid = Grid.covering(levelled[:, :2], params.cell_m)
    flat = grid.flat_index(levelled[:, :2])
    counts = grid.counts(flat)
    z = levelled[:, 2]
    mean = grid.mean(flat, z, counts)
    spread = np.sqrt(np.maximum(grid.mean(flat, z * z, counts) - mean * mean, 0.0))
    valid = counts > 0
    sigma = params.surface_sigma_m / params.cell_m
    seed = valid & (np.abs(mean) <= params.start_band_m) & (spread <= 3 * params.max_spread_m)
    surface, _ = robust_surface(mean, seed, sigma, (0.1, params.height_band_m))
    road = seed & (np.abs(mean - surface) <= params.height_band_m) & (spread <= params.max_spread_m)
    labels, n = ndimage.label(road, structure=np.ones((3, 3)))
    if n == 0:
        return grid, np.zeros(grid.shape, bool), surface
    sizes = np.bincount(labels.ravel())[1:]
    road = labels == (int(np.argmax(sizes)) + 1)
    r = max(1, int(round(params.close_m / params.cell_m)))
    disk = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    road = ndimage.binary_closing(np.pad(road, r), structure=disk)[r:-r, r:-r]
    road = ndimage.binary_fill_holes(road)
    return grid, road, surface


def road_isolate(io: StageIO, params: RoadIsolateParams) -> None:
    """Keep the road surface (with its potholes) and drop curbs, verges, vehicles, poles and vegetation."""
    cloud = read_cloud(io.input("cloud"))
    matrix = read_transform(io.input("transform"))
    levelled = apply(matrix, cloud.xyz)
    grid, road, surface = road_mask(levelled, params)
    area = float(road.sum()) * params.cell_m**2
    if area < params.min_area_m2:
        raise StageError(f"road_isolate: no road found (largest smooth ground sheet is {area:.2f} m^2)")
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
