"""Tiles along the road's long axis: static (the MATLAB baseline's) or sliding windows with overlap.

Each tile is a window [x0, x1) in the levelled frame used for one plane fit, and owns the core
[core_x0, core_x1): the part of the road whose potholes are measured against that tile's plane.
For static tiles the core is the window; for sliding windows it is the central stride, so a pothole
seen by two overlapping windows is measured once (duplicates from overlaps are merged by ownership).
The last tile takes the remainder of the road, between a quarter and one and a quarter strides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.geometry.transform import apply
from stages.potholes.road_grid import read_transform
from storage.pointcloud import read_cloud
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table

MODES = ("static", "sliding")
MIN_TAIL = 0.25


@dataclass(frozen=True)
class TilesParams:
    mode: str = "static"
    length_m: float = 5.0
    overlap: float = 0.5  # sliding windows: fraction of a window shared with the next
    min_points: int = 200


def make_tiles(x: np.ndarray, params: TilesParams) -> list[dict]:
    if params.mode not in MODES:
        raise StageError(f"tiles: unknown mode {params.mode!r}; use static or sliding")
    if not params.length_m > 0 or not 0 <= params.overlap < 1:
        raise StageError(f"tiles: need length_m > 0 and 0 <= overlap < 1, got {params.length_m}, {params.overlap}")
    lo, hi = float(x.min()), float(x.max())
    span = max(hi - lo, 1e-9)
    stride = params.length_m if params.mode == "static" else params.length_m * (1 - params.overlap)
    # a remainder shorter than MIN_TAIL strides joins the last tile: a sliver tile (a millimetre of road
    # when the span is a hair over a whole number of strides, as rounding can make it) gets an
    # unconstrained plane, or none
    n = max(1, math.ceil(span / stride - MIN_TAIL))
    order = np.sort(x)
    rows = []
    for i in range(n):
        core0 = lo + i * stride
        core1 = hi + 1e-9 if i == n - 1 else lo + (i + 1) * stride
        centre = 0.5 * (core0 + core1)
        x0, x1 = (core0, core1) if params.mode == "static" else (min(centre - params.length_m / 2, core0),
                                                                  max(centre + params.length_m / 2, core1))
        count = int(np.searchsorted(order, x1) - np.searchsorted(order, x0))
        rows.append({"tile_id": f"T{i:04d}", "mode": params.mode, "x0": x0, "x1": x1, "core_x0": core0,
                     "core_x1": core1, "n_points": count})
    return rows


def owner_index(x: np.ndarray, tiles: list[dict]) -> np.ndarray:
    """Index of the tile whose core holds each x (clipped to the first/last tile)."""
    edges = np.array([t["core_x0"] for t in tiles[1:]])
    return np.searchsorted(edges, x, side="right")


def tiles(io: StageIO, params: TilesParams) -> None:
    """Cut the road into tiles along x; warn about tiles too sparse for a plane fit."""
    cloud = read_cloud(io.input("cloud"))
    if len(cloud) == 0:
        raise StageError("tiles: the road cloud is empty")
    x = apply(read_transform(io.input("transform")), cloud.xyz)[:, 0]
    rows = make_tiles(x, params)
    sparse = [r["tile_id"] for r in rows if r["n_points"] < params.min_points]
    if sparse:
        io.warn(f"tiles: {len(sparse)} of {len(rows)} tiles have fewer than {params.min_points} points "
                f"({', '.join(sparse[:5])}{'...' if len(sparse) > 5 else ''}); they get no plane")
    write_table(io.output("tiles", "tiles.parquet", kind="table"), rows, meta={"mode": params.mode})
    io.metric("n_tiles", len(rows))
    io.metric("n_sparse_tiles", len(sparse))


STAGE = Stage(name="tiles", fn=tiles, params=TilesParams, inputs=("cloud", "transform"), outputs=("tiles",),
              doc="Static or sliding tiles along the road axis.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
