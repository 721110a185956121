"""Potholes from a road cloud: depressions below the road surface, grouped, measured, rated, guarded.

1. Every point's height (above the levelled road plane, or above its tile's plane with
   surface="plane") is averaged on a grid (cell size from the point density). Crown, warp and grade
   changes are not planar, so a smooth surface through the
   cells is fitted robustly (masked Gaussian normalised convolution, re-fitted without cells far below
   or above it) and carried across depressions from their surroundings.
2. Cells deeper than `rim_depth_m` below it form connected components (scipy.ndimage.label on the
   grid: instances are merged across tile borders by construction); a component whose smoothed depth
   reaches `min_depth_m` is a candidate.
3. Each candidate is measured against its *local* surface: a plane fitted (our MSAC) to the ring of
   cells just outside its rim. Max depth is the deepest lightly smoothed cell, area the cells inside
   the rim outline, volume the integral of depth over that area.
4. Guards against false positives from gaps in the data: a candidate whose outline and rim ring are not
   covered by data (holes in the cloud) or whose point density is far below the road's (sparse
   regions) is rejected as "no data" rather than reported as deep. A deep candidate may be less
   covered: a forward camera never sees the floor behind a deep pothole's near wall (rendered drive:
   139 and 64 mm deep, 66-75% covered), while the depressions that noise at a gap's edge makes are
   shallow (15-25 mm). When the cloud comes from our dense stage, each point says how many other
   depth maps agreed with it (`views_agreeing`); a candidate whose points were confirmed by one view
   only, on average, was seen too poorly to be measured (rendered drives: 6 of 9 false positives at
   1.00-1.01, true potholes at 1.10 or more), and each point the road its matching window spanned
   (`footprint`): a candidate narrower than that was below the depth's resolution where it was seen
   ("unresolved"; the far road's correlated noise makes such dips). A candidate whose max depth is under
   `min_depth_snr` times its rim's RMS residual is the road's roughness or the cloud's noise ("noise"); one
   whose rim is not above its
   floor all round is a step in the surface, not a hole ("step"). Confidence combines
   coverage, density and depth-to-noise.
5. Water: standing water in a pothole mirrors the sky, so the cloud has a hole where its surface is. A
   hole in the data enclosed by the road (at least `water_min_area_m2`) joins the candidate around it (or
   is one). It is water when its shore below the local surface (the cells at least `rim_depth_m` deep: the
   near shore is the rim that hid the near wall) is one plane (still water is level; a dry pothole's unseen
   floor leaves a hole whose shore crosses the bowl, deep in the middle, shallow at the sides), twice the
   cloud's noise below the road at least, and nothing visible inside lies much deeper than that waterline;
   and the hole is at least `water_min_share` of the pothole, or, smaller, its shore is at the waterline all
   round it and level within the noise (turbid water gives depths on its surface, its mirrored middle none).
   A water-filled pothole is reported however shallow, the hole not held against its coverage, its depth a
   lower bound (the waterline, not the floor).

`surface="plane"` measures against the tile planes only (the MATLAB baseline's notion of depth), and
its detection (second-plane inliers) is used when the plane table came from `method=report`.
With `surface="local"` the tile planes are not the reference: on a crowned road a tile's plane is
bistable (it lands on either lane's cross slope), so the smooth surface is fitted to the levelled
heights themselves; the planes remain the per-tile record of the road and the baseline's reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import pyarrow as pa
from scipy import ndimage

from stages.geometry.msac import fit_plane
from stages.geometry.transform import apply, invert
from stages.potholes.plane_fit import second_plane_points, tile_planes
from stages.potholes.road_grid import Grid, colour_limit_mm, masked_smooth, read_transform, robust_surface
from stages.potholes.severity import severity_astm, severity_fhwa
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table

SURFACES = ("local", "plane")
_STRINGS = {"pothole_id", "severity_fhwa", "severity_astm", "tile_id", "outline_wkt", "units_assumed"}
COLUMNS = ("pothole_id", "x", "y", "z", "max_depth_m", "mean_depth_m", "area_m2", "volume_m3", "diameter_m",
           "length_m", "width_m", "severity_fhwa", "severity_astm", "n_points", "tile_id", "confidence",
           "outline_wkt", "s_m", "t_m", "coverage", "density_ratio", "rim_rms_m", "resolution_m", "depth_spread_m",
           "units_assumed",
           "water_filled", "lat", "lon")
SCHEMA = pa.schema([(c, pa.string() if c in _STRINGS else pa.int64() if c == "n_points"
                     else pa.bool_() if c == "water_filled" else pa.float64()) for c in COLUMNS])


@dataclass(frozen=True)
class PotholeParams:
    cell_m: float = 0.0  # 0: from the point density (about `points_per_cell` points a cell)
    points_per_cell: float = 4.0
    surface: str = "local"
    surface_sigma_m: float = 0.3
    coarse_sigma_m: float = 1.0
    min_depth_m: float = 0.013  # ASTM D6433's shallowest pothole class
    # candidates seed where the depth smoothed over this fraction of min_diameter_m (a Gaussian's sigma) is at
    # least min_depth_m: a length, not cells, so a sparse cloud's coarse cells keep a small pothole's peak and a
    # dense survey's fine cells smooth its correlated noise as much
    seed_sigma_frac: float = 0.35
    rim_depth_m: float = 0.004  # a depression's cells are at least this deep ...
    edge_depth_m: float = 0.0025  # ... and its outline grows out to where it is this shallow
    max_growth_m: float = 0.15
    blunder_m: float = 0.015  # points this far off their cell's mean are ignored
    min_diameter_m: float = 0.10  # ASTM D6433's narrowest pothole class
    # points deeper than min_depth_m below the rim a pothole needs: in a sparse cloud one blunder that
    # outlier removal left, alone in its cell, would otherwise smooth into a one-cell hole 15-35 mm deep
    min_support_points: int = 3
    # a pothole's max depth at least this many times its rim's RMS residual: the road's own roughness and the
    # cloud's noise make dips of a few of it (a worn real road at 1 m camera height: a '44 mm pothole' with a
    # 21 mm RMS rim). At 4 a true 106 mm pothole that a forward camera saw only from 4-6 m away (measured 20 mm,
    # rim 5.4 mm) went too; water is exempt, its depth is a lower bound
    min_depth_snr: float = 3.0
    ring_m: float = 0.08
    # the road above a pothole's floor all round it (see `enclosed`): in this share of the sectors with rim cells,
    # by this share of its depth, less the drop of a slope of rim_max_grade (grade and crown) out to the rim
    rim_min_sectors: float = 0.8
    rim_min_rise: float = 0.25
    rim_max_grade: float = 0.04
    rim_grade_reach_m: float = 0.5  # ... over at most this distance (a wide 'pothole' is no bowl on a slope)
    min_coverage: float = 0.85
    deep_m: float = 0.04  # candidates at least this deep need only deep_min_coverage
    deep_min_coverage: float = 0.6
    min_views: float = 1.05  # mean views_agreeing of a candidate's points, when the cloud has it
    # a pothole at least this many of its points' footprints across (the road the dense matching window spans
    # there, when the cloud has it): two windows, as a sampled signal needs two samples across a feature; a
    # narrower dip is below the depth's resolution, as the window's correlated noise is. Rendered drives (the
    # plain one and the water, overcast and level traps, far road swept): the true potholes found are 3.1-20
    # footprints across, the false ones 0.3-1.9 (a 0.12 m, 43 mm one 3.4 m beside the path seen through a 0.23 m
    # footprint; two 23-31 mm ones 0.35-0.47 m across ahead of the level drive's last camera, 1.4 and 1.9); the
    # real laila pothole 4.0
    min_resolved: float = 2.0
    min_density_ratio: float = 0.35
    # max depth: the deepest point of the depth surface smoothed over min(depth_sigma_m, depth_sigma_frac x
    # diameter), at least a cell (half a cell for a pothole under 4 cells across). The deepest of a wide
    # pothole's many noisy cells is biased deep by the noise (rendered drive, 1.1-1.6 m potholes 40-60 mm
    # deep: +7..13 mm at one cell, +2..6 mm at 5 cm)
    depth_sigma_m: float = 0.05
    depth_sigma_frac: float = 0.1
    water_min_area_m2: float = 0.03  # a hole in the data this big, enclosed by the road, may be standing water
    # ... and at most this big: a bigger hole is where something stood on the road (a parked car's footprint,
    # 4 m2 on the generated roads; its flat shore's noise read as a 10 mm waterline), not a puddle in a pothole
    water_max_area_m2: float = 2.0
    water_min_share: float = 0.3  # ... of a pothole's area at least, to make it water-filled
    water_sky_chroma: float = 0.12  # water mirroring the sky: bluer than the road around it by this (B - R) / grey
    # ... or, an overcast sky, as grey as the road but brighter by this many grey levels, next to a hole in the
    # data (the mirrored sky's flat middle gives the matcher nothing): the real walk clip's pools
    water_sky_bright: float = 40.0
    # the grid's phase: cells are a lottery of which points share one, and two surveys of a road never share a
    # grid. The candidates are found again with the grid moved by half a cell along, across and both; a pothole
    # is one found at `min_phases` of these `grid_phases` (else "unstable"), its max depth their median and
    # `depth_spread_m` their range. Moving the grid a quarter cell (bench.survey's phase_* figures) moved the
    # real walk clip's calls between 17 and 21 and their max depths 6.1 mm (median) with one phase, 10-13
    # and 4.1 mm with four; the rendered drive's depths 2.5 and 1.5 mm (its 3 calls at every phase); the
    # pothole stages take 2.3x as long (rendered 10 s drive: 14 -> 33 s)
    grid_phases: int = 4
    min_phases: int = 3


@dataclass
class Surface:
    """The gridded road around the potholes, in the levelled frame."""

    grid: Grid
    counts: np.ndarray
    height: np.ndarray  # mean height above the tile plane per cell (NaN: no data)
    surface: np.ndarray  # smooth road surface, same reference
    plane_z: np.ndarray  # levelled z of the tile plane at each cell
    point_cell: np.ndarray  # flat cell index of every point, sorted
    point_height: np.ndarray  # the points' heights in that order
    views: np.ndarray | None = None  # mean views_agreeing per cell, when the cloud has it
    footprint: np.ndarray | None = None  # mean footprint per cell (the dense matching window's), when the cloud has it
    rgb: np.ndarray | None = None  # mean colour per cell (ny, nx, 3), when the cloud has it

    @property
    def valid(self) -> np.ndarray:
        return self.counts > 0

    @cached_property
    def road(self) -> np.ndarray:
        """Cells on the road: with data, or holes enclosed by data (outside the road is not 'no data')."""
        return ndimage.binary_fill_holes(ndimage.binary_closing(self.valid, structure=np.ones((3, 3))))

    @property
    def depth(self) -> np.ndarray:
        return self.surface - self.height

    def holes(self, min_area_m2: float, max_area_m2: float) -> np.ndarray:
        """Holes in the data enclosed by the road, of `min_area_m2` to `max_area_m2` each (water, occlusions)."""
        gap = self.road & ~ndimage.binary_closing(self.valid, structure=np.ones((3, 3)))
        labels, n = ndimage.label(gap)
        if n == 0:
            return gap
        area = np.bincount(labels.ravel())[1:] * self.grid.cell**2
        return np.isin(labels, np.flatnonzero((area >= min_area_m2) & (area <= max_area_m2)) + 1)


def auto_cell(xy: np.ndarray, points_per_cell: float) -> float:
    """Cell size giving about `points_per_cell` points in an occupied cell (density from a 10x coarser grid).
    To two significant digits: a cell a millionth larger shifts the grid a millimetre 20 m down the road,
    which moves a small deep pothole's depth by millimetres, so the cell must not follow every point; from
    an interpolated median, so it follows the density itself and a chunk of a road gets the road's cell."""
    probe = Grid.covering(xy, 0.05 if np.ptp(xy[:, 0]) > 2 else max(float(np.ptp(xy[:, 0])) / 40, 1e-3))
    counts = probe.counts(probe.flat_index(xy))
    density = interpolated_median(counts[counts > 0]) / probe.cell**2
    return float(f"{np.clip(math.sqrt(points_per_cell / density), 0.002, 0.1):.2g}")


def interpolated_median(counts: np.ndarray) -> float:
    """Median of integer counts, interpolated within the median's unit class (grouped-data median).

    The plain median of counts jumps a whole count (a cell size 10-20% off) when a few points cross a
    cell edge, e.g. under 0.1 mm of coordinate rounding; this one moves as little as the counts do.
    """
    freq = np.bincount(counts)
    cum = np.cumsum(freq) / len(counts)
    m = int(np.searchsorted(cum, 0.5))  # the median count: cum[m - 1] < 0.5 <= cum[m]
    below = float(cum[m - 1]) if m > 0 else 0.0
    return m - 0.5 + (0.5 - below) / (float(cum[m]) - below)


def build_surface(levelled: np.ndarray, height: np.ndarray, params: PotholeParams, cell: float,
                  views: np.ndarray | None = None, rgb: np.ndarray | None = None,
                  footprint: np.ndarray | None = None) -> Surface:
    grid = Grid.covering(levelled[:, :2], cell, pad=3)
    flat = grid.flat_index(levelled[:, :2])
    h, counts = grid.robust_mean(flat, height, params.blunder_m)
    plane_z = grid.mean(flat, levelled[:, 2] - height)
    if params.surface == "plane":
        surface = np.where(counts > 0, 0.0, np.nan)
    else:
        # a coarse surface first, so a pothole wider than the fine smoothing cannot drag the surface into
        # itself; cells below it start out excluded from the fine fit (cells above, e.g. the crown, stay)
        valid = counts > 0
        coarse, _ = robust_surface(h, valid, params.coarse_sigma_m / cell, (0.03, 0.01))
        start = valid & (h >= coarse - 0.006)
        surface, _ = robust_surface(h, valid, params.surface_sigma_m / cell, (0.01, 0.006), start=start)
    order = np.argsort(flat, kind="stable")
    cell_views = None if views is None else grid.mean(flat, views.astype(np.float64))
    cell_foot = None if footprint is None else grid.mean(flat, footprint.astype(np.float64))
    cell_rgb = None
    if rgb is not None:
        n_all = grid.counts(flat)
        cell_rgb = np.stack([grid.mean(flat, rgb[:, k].astype(np.float64), n_all) for k in range(3)], axis=-1)
    return Surface(grid, counts, h, surface, plane_z, flat[order], height[order], cell_views, cell_foot, cell_rgb)


def disk(radius: int) -> np.ndarray:
    return np.hypot(*np.mgrid[-radius:radius + 1, -radius:radius + 1]) <= radius


def window_points(surf: Surface, win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points in a window of the grid: (row, col) of each one's cell in the window, and its height."""
    nx = surf.grid.nx
    sy, sx = win
    lo, hi = np.searchsorted(surf.point_cell, [sy.start * nx, sy.stop * nx])
    cells, heights = surf.point_cell[lo:hi], surf.point_height[lo:hi]
    iy, ix = cells // nx - sy.start, cells % nx - sx.start
    keep = (ix >= 0) & (ix < sx.stop - sx.start)
    return iy[keep], ix[keep], heights[keep]


def deep_fraction(points: tuple[np.ndarray, np.ndarray, np.ndarray], local: np.ndarray, level: float) -> np.ndarray:
    """Per cell of the window: the fraction of its points deeper than `level` below the local surface.

    Its 0.5 contour is the `level` iso-line of the true surface, free of the cell-mean blur that pushes
    a low contour of mean depths outward by up to half a cell at a steep wall (and median-unbiased
    under symmetric noise). NaN where a cell has no points. `points`: the window's, from `window_points`.
    """
    iy, ix, heights = points
    shape = local.shape
    lc = iy * shape[1] + ix
    deeper = (local.ravel()[lc] - heights) > level
    n = np.bincount(lc, minlength=local.size)
    k = np.bincount(lc, weights=deeper.astype(np.float64), minlength=local.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, k / np.maximum(n, 1), np.nan).reshape(shape)


def deep_points(points: tuple[np.ndarray, np.ndarray, np.ndarray], local: np.ndarray, cells: np.ndarray,
                level: float) -> int:
    """How many of the window's `points` (`window_points`) in `cells` lie deeper than `level` below the local surface."""
    iy, ix, heights = points
    inside = cells[iy, ix]
    return int(np.count_nonzero(local[iy[inside], ix[inside]] - heights[inside] > level))


def rim_outline(field: np.ndarray, region: np.ndarray, level: float) -> np.ndarray:
    """The rim: the `level` contour of `field` around `region`, as (K, 2) (col, row) cell coordinates,
    interpolated between cell centres (marching squares), so a cell the rim cuts counts only in part.
    Falls back to the region's boundary when the field gives no closed contour."""
    import contourpy

    near = ndimage.binary_dilation(region, disk(1))
    padded = np.pad(np.where(near & np.isfinite(field), field, 0.0), 1)
    lines = [ln for ln in contourpy.contour_generator(z=padded).lines(level) if len(ln) >= 4]
    if not lines:
        lines = contourpy.contour_generator(z=np.pad(region.astype(np.float64), 1)).lines(0.5)
    return (max(lines, key=lambda ln: abs(polygon_area(ln))) - 1.0) if lines else np.zeros((0, 2))


def polygon_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@dataclass
class Candidate:
    label: int
    filled: np.ndarray  # bool mask in the window
    window: tuple[slice, slice]
    hole: np.ndarray | None = None  # the holes in the data it encloses or borders (window mask), if any


def candidates(surf: Surface, params: PotholeParams, report_cells: np.ndarray | None) -> list[Candidate]:
    valid = surf.valid
    depth = np.where(valid, surf.depth, np.nan)
    smooth = np.where(valid, masked_smooth(depth, valid, params.seed_sigma_frac * params.min_diameter_m / surf.grid.cell), np.nan)
    holes = surf.holes(params.water_min_area_m2, params.water_max_area_m2) if report_cells is None else np.zeros(valid.shape, bool)
    if report_cells is not None:
        mask = report_cells
    else:
        mask = valid & (np.nan_to_num(smooth, nan=-1.0) > params.rim_depth_m) | holes
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return []
    peak = ndimage.maximum(np.nan_to_num(smooth, nan=-1.0), labels, index=np.arange(1, n + 1))
    wet = ndimage.maximum(holes, labels, index=np.arange(1, n + 1)) > 0
    keep = np.flatnonzero((peak >= params.min_depth_m) | wet) + 1
    pad = max(3, int(math.ceil((params.ring_m + params.max_growth_m) / surf.grid.cell)) + 2)
    out = []
    slices = ndimage.find_objects(labels)
    ny, nx = labels.shape
    for k in keep:
        sy, sx = slices[k - 1]
        win = (slice(max(sy.start - pad, 0), min(sy.stop + pad, ny)), slice(max(sx.start - pad, 0), min(sx.stop + pad, nx)))
        hole = (labels[win] == k) & holes[win]
        dry = ndimage.binary_fill_holes((labels[win] == k) & ~hole)
        out.append(Candidate(int(k), dry if dry.any() else hole, win, hole if hole.any() else None))
    return out


def measure(surf: Surface, cand: Candidate, params: PotholeParams, median_count: float) -> dict:
    """Depth, area, volume, shape, guards and confidence of one candidate (levelled frame)."""
    g = surf.grid
    win = cand.window
    valid = surf.valid[win]
    height = surf.height[win]
    ring_cells = max(2, int(round(params.ring_m / g.cell)))
    X, Y = (a[win] for a in g.centres())
    filled = cand.filled
    hole = cand.hole if cand.hole is not None else np.zeros(filled.shape, bool)
    growth = disk(max(1, int(round(params.max_growth_m / g.cell))))
    for _ in range(2):  # rim plane outside the outline, then the outline out to where the depth fades
        ring = ndimage.binary_dilation(filled, disk(ring_cells + 1)) & ~ndimage.binary_dilation(filled, disk(1))
        local, rim_rms = rim_surface(X, Y, height, ring & valid, params)
        depth = np.where(valid, local - height, np.nan)
        if params.surface == "plane":
            break
        core = filled & (np.nan_to_num(depth) > params.rim_depth_m)
        if not core.any():
            break
        edge = ndimage.binary_dilation(core, growth) & valid & (np.nan_to_num(depth) > params.edge_depth_m)
        grown = ndimage.binary_propagation(core, mask=edge)
        filled = ndimage.binary_fill_holes(ndimage.binary_opening(grown) | core)
    water, shore_depth = _water_filled(X, Y, height, valid, depth, filled, hole, rim_rms, params)
    mirrored = False
    if water:
        filled = ndimage.binary_fill_holes(filled | hole)
    elif surf.rgb is not None:  # water that gave depths: the mirror image of the sky and the rim, below the water
        water, shore_depth = _sky_in_it(surf.rgb[win], valid, depth, filled, hole, g.cell, params)
        mirrored = water
    ring = ndimage.binary_dilation(filled, disk(ring_cells + 1)) & ~ndimage.binary_dilation(filled, disk(1))
    footprint = (filled | ring) & surf.road[win] & ~(hole & water)
    coverage = float(valid[footprint].mean()) if footprint.any() else 0.0
    inside = filled & valid
    ring_ok = ring & valid
    around = float(surf.counts[win][ring_ok].mean()) if ring_ok.any() else median_count
    density_ratio = float(surf.counts[win][inside].mean() / around) if inside.any() else 0.0
    cell_area = g.cell**2
    points = window_points(surf, win)
    deep = deep_fraction(points, local, params.edge_depth_m)
    if water:  # the water's surface gave no points: it is inside the rim, or the contour may go round another dip
        deep = np.where(hole, 1.0, deep)
    outline = rim_outline(deep, filled, 0.5)
    area = abs(polygon_area(outline)) * cell_area if len(outline) else float(filled.sum()) * cell_area
    diameter = math.sqrt(4 * area / math.pi)
    # a pothole only a few cells across (a sparse cloud's coarse cells) is smoothed less and its floor fitted
    # on 3x3 cells, or its bowl would be averaged with the road around it (0.17 m, 47 mm deep at 7 cm cells: 10 mm)
    across = diameter / g.cell
    sigma = max(float(np.clip(across / 4, 0.5, 1.0)), min(params.depth_sigma_m, params.depth_sigma_frac * diameter) / g.cell)
    smooth = np.where(valid, masked_smooth(depth, valid, sigma), np.nan)
    d_in = np.clip(depth[inside], 0.0, None)
    max_depth = deepest(depth, smooth, inside, max(1 if across < 4 else 2, int(round(sigma)))) if inside.any() else 0.0
    if water:  # the floor is under the water: the waterline is what can be measured, a lower bound
        max_depth = shore_depth if mirrored else max(max_depth, shore_depth)
    volume = float(d_in.sum()) * cell_area * (filled.sum() / max(inside.sum(), 1))
    pts = np.column_stack([X[filled], Y[filled]])
    centre = pts.mean(axis=0)
    if len(pts) >= 3:
        _, vecs = np.linalg.eigh(np.cov((pts - centre).T))
        proj = (pts - centre) @ vecs
        width, length = (np.ptp(proj, axis=0) + g.cell).tolist()
    else:
        width = length = g.cell * len(pts)
    z = float(np.nanmean((surf.plane_z[win] + local)[inside])) if inside.any() else 0.0
    snr = max_depth / max(3 * (rim_rms if math.isfinite(rim_rms) else 0.0), 0.002)
    confidence = coverage * min(1.0, density_ratio) * (1 - math.exp(-snr))
    outline_xy = np.column_stack([X[0, 0] + outline[:, 0] * g.cell, Y[0, 0] + outline[:, 1] * g.cell])
    reasons = []
    if coverage < (params.deep_min_coverage if max_depth >= params.deep_m else params.min_coverage):
        reasons.append("no_data")
    if surf.views is not None and inside.any() and float(np.nanmean(surf.views[win][inside])) < params.min_views:
        reasons.append("one_view")
    if density_ratio < params.min_density_ratio:
        reasons.append("sparse")
    if max_depth < params.min_depth_m and not water:
        reasons.append("shallow")
    if diameter < params.min_diameter_m:
        reasons.append("small")
    resolution = float(np.nanmedian(surf.footprint[win][inside])) if surf.footprint is not None and inside.any() \
        else math.nan
    if diameter < params.min_resolved * resolution:
        reasons.append("unresolved")
    if not water and math.isfinite(rim_rms) and max_depth < params.min_depth_snr * rim_rms:
        reasons.append("noise")
    if not water and deep_points(points, local, inside, params.min_depth_m) < params.min_support_points:
        reasons.append("unsupported")
    floor = inside & (np.nan_to_num(depth) >= 0.5 * max_depth)
    if not water and inside.any() and not enclosed(X, Y, height, ring & valid, floor, max_depth, params):
        reasons.append("step")
    return {"s_m": float(centre[0]), "t_m": float(centre[1]), "z_level": z, "max_depth_m": max_depth,
            "mean_depth_m": float(d_in.mean()) if len(d_in) else 0.0, "area_m2": area, "volume_m3": volume,
            "diameter_m": diameter, "length_m": float(length), "width_m": float(width),
            "coverage": coverage, "density_ratio": density_ratio, "rim_rms_m": rim_rms, "resolution_m": resolution,
            "confidence": float(confidence), "rejected": ",".join(dict.fromkeys(reasons)),
            "outline_level": outline_xy, "local": local, "filled": filled, "water_filled": water}


def compass_sector(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Which of eight 45-degree sectors (0-7) each offset (dx, dy) from a centre falls in."""
    return ((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * 8).astype(int) % 8


def enclosed(X: np.ndarray, Y: np.ndarray, height: np.ndarray, ring: np.ndarray, floor: np.ndarray, max_depth: float,
             params: PotholeParams) -> bool:
    """Whether the road stands above a candidate's floor all round it: in at least `rim_min_sectors` of the
    eight compass sectors around it that have rim cells, the rim's median height is `rim_min_rise` x its max depth
    above the floor's, less what a `rim_max_grade` slope drops over the sector's distance from the floor, up to
    `rim_grade_reach_m` (a shallow wide pothole on a grade: the generated drives' 26 mm one, 1 m across). A
    pothole is a hole in the road; a step in the surface is not (a kerb, or two passes of a hand-held camera that
    SfM left 0.4 m apart: the real walk's '383 mm, 11 m2 pothole' was the lower one, level with its rim on the far
    side). Too few sectors with rim cells (the edge of the data) tell nothing."""
    if not floor.any():
        return True
    cx, cy = X[floor].mean(), Y[floor].mean()
    dx, dy = X[ring] - cx, Y[ring] - cy
    sector = compass_sector(dx, dy)
    floor_z, rim_z, reach = float(np.median(height[floor])), height[ring], np.hypot(dx, dy)
    above = [float(np.median(rim_z[m])) - floor_z
             >= params.rim_min_rise * max_depth - params.rim_max_grade * min(float(np.median(reach[m])),
                                                                             params.rim_grade_reach_m)
             for m in (sector == k for k in range(8)) if m.sum() >= 3]
    return len(above) < 4 or sum(above) >= params.rim_min_sectors * len(above)


def _sky_in_it(rgb: np.ndarray, valid: np.ndarray, depth: np.ndarray, filled: np.ndarray, hole: np.ndarray,
               cell: float, params: PotholeParams) -> tuple[bool, float]:
    """(whether a candidate's inside is sky-coloured water, the depth of its shore): standing water that
    mirrors the sky gives the dense matcher the sky's gradient and the mirrored rim, so it has depths, at or
    below the water (a mirror image lies as far below it as the rim above). Sky-coloured: bluer than the road
    around it by `water_sky_chroma` (blue minus red over grey) and not darker; or, an overcast sky, no bluer
    but brighter by `water_sky_bright` and beside a hole in the data (the grey sky's flat middle), so that a
    lane line or a lid across a dry pothole is no sky. The depth is the shore's, the inside cells' next to
    the rest of the pothole: a lower bound, never the mirror's."""
    grey = rgb.mean(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        chroma = (rgb[..., 2] - rgb[..., 0]) / np.maximum(grey, 1.0)
    ring = ndimage.binary_dilation(filled, disk(4)) & ~ndimage.binary_dilation(filled, disk(1)) & valid
    inside = filled & valid
    if ring.sum() < 8 or inside.sum() < 8:
        return False, 0.0
    road_chroma, road_grey = np.median(chroma[ring]), np.median(grey[ring])
    blue = chroma >= road_chroma + params.water_sky_chroma
    grey_sky = (np.abs(chroma - road_chroma) < params.water_sky_chroma) & (grey >= road_grey + params.water_sky_bright)
    sky = ndimage.binary_opening(inside & blue & (grey >= road_grey))
    overcast, _ = ndimage.label(ndimage.binary_opening(inside & grey_sky))
    beside_hole = np.unique(overcast[ndimage.binary_dilation(hole, disk(2)) & (overcast > 0)])
    sky |= np.isin(overcast, beside_hole[beside_hole > 0])
    # the sky shows in the middle of the water only (at its edge the mirror holds the rim): a smaller share will
    # do; where the water gave no points at all (a hole in the data in or beside it) that is its surface too
    least = params.water_min_area_m2 / cell**2
    if sky.sum() < least or sky.sum() + hole.sum() < max(params.water_min_share / 4 * filled.sum(), least):
        return False, 0.0
    shore = ndimage.binary_dilation(sky, disk(1)) & inside & ~sky
    if shore.sum() < 4:
        return False, 0.0
    return True, float(np.percentile(np.nan_to_num(depth[shore]), 75))


def _water_filled(X: np.ndarray, Y: np.ndarray, height: np.ndarray, valid: np.ndarray, depth: np.ndarray,
                  filled: np.ndarray, hole: np.ndarray, rim_rms: float, params: PotholeParams) -> tuple[bool, float]:
    """(whether the hole in a candidate is standing water, the depth of its waterline): see the module doc.
    The wall seen above the water may reach below the waterline by the cloud's noise (`rim_rms`, the rim's
    residual): its 95th percentile of depth by up to three of it (cells straddling the waterline add to that).
    A waterline within twice that noise of the road is none (a hole in shade on a real walk, 11 mm below a
    7 mm-noise road)."""
    if not hole.any():
        return False, 0.0
    shore = ndimage.binary_dilation(hole, disk(1)) & valid & ~hole
    wet = shore & (np.nan_to_num(depth) >= params.rim_depth_m)  # the near shore is the rim that hid the wall
    if wet.sum() < 6:
        return False, 0.0
    waterline = float(np.median(depth[wet]))
    # still water is a plane (level; the road frame may tilt it by the grade): the shore of a dry pothole's
    # unseen floor crosses its bowl, deep in the middle and shallow at the sides
    a = np.column_stack([X[wet], Y[wet], np.ones(wet.sum())])
    coef, *_ = np.linalg.lstsq(a, height[wet], rcond=None)
    level_rms = float(np.sqrt(np.mean((height[wet] - a @ coef) ** 2)))
    noise = rim_rms if math.isfinite(rim_rms) else 0.0
    level = max(0.003, 0.15 * waterline)
    # a big hole whose shore is level beyond the noise is water (by noise alone a sparse cloud's holes, which are
    # everywhere, have shores as flat as its noise: laila's dry road); so is a hole of any size whose shore is
    # level within the noise and lies at the waterline all round it. Turbid water gives depths on its surface,
    # at the waterline, so only the mirror in its middle is a hole, a small share of the pothole; the hole behind
    # a dry pothole's near wall has that wall's top on one side
    big = hole.sum() >= params.water_min_share * (filled | hole).sum()
    level_ok = ((big and level_rms <= level) or
                (level_rms <= math.hypot(level, noise) and _ringed(X, Y, depth, valid, hole, waterline, params)))
    seen = filled & valid & ~shore
    deepest_seen = float(np.nanpercentile(depth[seen], 95)) if seen.sum() >= 4 else waterline
    water = (level_ok and waterline >= 2.0 * noise
             and deepest_seen <= waterline + max(params.rim_depth_m, 0.25 * waterline, 3.0 * noise))
    return water, waterline


def _ringed(X: np.ndarray, Y: np.ndarray, depth: np.ndarray, valid: np.ndarray, hole: np.ndarray, waterline: float,
            params: PotholeParams) -> bool:
    """Whether one of the hole's pieces (at least `water_min_area_m2`) has its shore at least half the waterline
    deep in `rim_min_sectors` of the eight compass sectors around it that have shore cells (six of them at least)."""
    pieces, n = ndimage.label(hole)
    least = params.water_min_area_m2 / (X[0, 1] - X[0, 0]) ** 2 if X.shape[1] > 1 else 1
    for k in range(1, n + 1):
        piece = pieces == k
        if piece.sum() < least:
            continue
        shore = ndimage.binary_dilation(piece, disk(1)) & valid & ~hole
        sector = compass_sector(X[shore] - X[piece].mean(), Y[shore] - Y[piece].mean())
        d = np.nan_to_num(depth[shore])
        deep = [float(np.median(d[m])) >= 0.5 * waterline for m in (sector == j for j in range(8)) if m.sum() >= 2]
        if len(deep) >= 6 and sum(deep) >= params.rim_min_sectors * len(deep):
            return True
    return False


def deepest(depth: np.ndarray, smooth: np.ndarray, inside: np.ndarray, r: int = 2) -> float:
    """Max depth: a quadratic fitted to the cells around the deepest smoothed cell, at its peak.

    Picking the deepest noisy cell biases the depth up; the deepest smoothed cell biases it down.
    A local least-squares quadric removes both without assuming the bowl's shape elsewhere.
    """
    if not inside.any():
        return 0.0
    s = np.where(inside, smooth, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(s)), s.shape)
    yy, xx = (a.ravel() for a in np.mgrid[max(iy - r, 0):min(iy + r + 1, s.shape[0]),
                                           max(ix - r, 0):min(ix + r + 1, s.shape[1])])
    ok = np.isfinite(depth[yy, xx])
    if ok.sum() < 8:
        return float(smooth[iy, ix])
    u, v, d = (xx[ok] - ix).astype(float), (yy[ok] - iy).astype(float), depth[yy, xx][ok]
    a = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])
    c = np.linalg.lstsq(a, d, rcond=None)[0]
    hess = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
    if np.all(np.linalg.eigvalsh(hess) < 0):
        uv = np.linalg.solve(hess, -c[1:3])
        if np.all(np.abs(uv) <= r):
            return float(c[0] + c[1] * uv[0] + c[2] * uv[1] + c[3] * uv[0] ** 2 + c[4] * uv[0] * uv[1]
                         + c[5] * uv[1] ** 2)
    return float(c[0])


def rim_surface(X: np.ndarray, Y: np.ndarray, height: np.ndarray, ring: np.ndarray, params: PotholeParams
                ) -> tuple[np.ndarray, float]:
    """The local road surface around a depression: our MSAC plane through its rim ring (zero in plane mode)."""
    if params.surface == "plane" or ring.sum() < 8:
        rms = float(np.sqrt(np.nanmean(height[ring] ** 2))) if ring.any() else math.nan
        return np.zeros_like(height), rms
    rim = np.column_stack([X[ring], Y[ring], height[ring]])
    fit = fit_plane(rim, max(0.004, 3 * float(np.std(rim[:, 2]))), seed=0)
    a, b, c = fit.normal
    return -(a * X + b * Y + fit.d) / c, fit.rms


def wkt_polygon(xy: np.ndarray) -> str:
    if len(xy) < 3:
        return "POLYGON EMPTY"
    ring = np.vstack([xy, xy[:1]]) if not np.allclose(xy[0], xy[-1]) else xy
    return "POLYGON ((" + ", ".join(f"{x:.4f} {y:.4f}" for x, y in ring) + "))"


# the meta keys that say where a cloud is on the earth (geo.to_lonlat reads them), kept on the pothole table
GEO_KEYS = ("crs", "crs_source", "input_to_m", "georef")


def add_lonlat(rows: list[dict], meta: dict) -> None:
    """WGS 84 lat/lon of each pothole's centre when the cloud is georeferenced (a CRS, or a survey's GNSS
    fit: geo.to_lonlat), else None."""
    from stages.geometry.geo import georeferenced, to_lonlat

    if not georeferenced(meta) or not rows:
        for r in rows:
            r["lat"] = r["lon"] = None
        return
    lon, lat = to_lonlat(meta, [r["x"] for r in rows], [r["y"] for r in rows])
    for r, a, b in zip(rows, lat, lon):
        r["lat"], r["lon"] = float(a), float(b)


def detect(levelled: np.ndarray, height: np.ndarray, params: PotholeParams, report_points: np.ndarray | None = None,
           views: np.ndarray | None = None, rgb: np.ndarray | None = None, footprint: np.ndarray | None = None
           ) -> tuple[Surface, list[dict], np.ndarray, np.ndarray]:
    """(surface grid, measured candidates (accepted and rejected), per-point pothole index (-1 none),
    per-point depth below the local surface)."""
    if params.surface not in SURFACES:
        raise StageError(f"potholes: unknown surface {params.surface!r}; use local or plane")
    cell = params.cell_m if params.cell_m > 0 else auto_cell(levelled[:, :2], params.points_per_cell)
    surf = build_surface(levelled, height, params, cell, views, rgb, footprint)
    flat = surf.grid.flat_index(levelled[:, :2])
    report_cells = None
    if report_points is not None:
        share = surf.grid.mean(flat, report_points.astype(np.float64), surf.counts)
        report_cells = np.nan_to_num(share) >= 0.5
    median_count = float(np.median(surf.counts[surf.valid]))
    found = [measure(surf, c, params, median_count) | {"cand": c} for c in candidates(surf, params, report_cells)]
    found.sort(key=lambda m: (m["s_m"], m["t_m"]))
    if params.grid_phases > 1:
        settle_by_phase(found, levelled, height, replace(params, cell_m=cell, grid_phases=1), params,
                        report_points, views, rgb, footprint)
    cell_owner = np.full(surf.grid.nx * surf.grid.ny, -1, dtype=np.int64)
    cell_local = np.full(surf.grid.nx * surf.grid.ny, np.nan)
    k = 0
    for m in found:
        if m["rejected"]:
            continue
        c = m["cand"]
        owner2d = cell_owner.reshape(surf.grid.shape)[c.window]
        owner2d[m["filled"] & (owner2d < 0)] = k
        cell_local.reshape(surf.grid.shape)[c.window][m["filled"]] = m["local"][m["filled"]]
        m["index"] = k
        k += 1
    point_owner = cell_owner[flat]
    depth = np.where(point_owner >= 0, cell_local[flat] - height, np.nan)
    return surf, found, point_owner, depth


PHASE_SHIFTS = ((0.5, 0.0), (0.0, 0.5), (0.5, 0.5))  # of a cell, after phase 0


def settle_by_phase(found: list[dict], levelled: np.ndarray, height: np.ndarray, fixed: PotholeParams,
                    params: PotholeParams, *extra) -> None:
    """Each accepted candidate found again at the other grid phases (see PotholeParams.grid_phases): its max
    depth the median over the phases it is found at, depth_spread_m their range, 'unstable' if too few."""
    if not 1 <= params.min_phases <= params.grid_phases <= len(PHASE_SHIFTS) + 1:
        raise StageError(f"potholes: need 1 <= min_phases <= grid_phases <= {len(PHASE_SHIFTS) + 1}, got "
                         f"{params.min_phases}, {params.grid_phases}")
    others = []
    for fx, fy in PHASE_SHIFTS[:params.grid_phases - 1]:
        shift = np.array([fx * fixed.cell_m, fy * fixed.cell_m, 0.0])
        again = detect(levelled + shift, height, fixed, *extra)[1]
        others.append([(m["s_m"] - shift[0], m["t_m"] - shift[1], m["max_depth_m"]) for m in again if not m["rejected"]])
    for m in found:
        m["depth_spread_m"] = 0.0
        if m["rejected"]:
            continue
        reach = max(0.5 * m["diameter_m"], 0.1)
        depths = [m["max_depth_m"]]
        for phase in others:
            near = [(math.hypot(s - m["s_m"], t - m["t_m"]), d) for s, t, d in phase]
            near = [nd for nd in near if nd[0] < reach]
            if near:
                depths.append(min(near)[1])
        m["max_depth_m"] = float(np.median(depths))
        m["depth_spread_m"] = float(np.ptp(depths))
        if len(depths) < params.min_phases:
            m["rejected"] = "unstable"


def pothole_detect(io: StageIO, params: PotholeParams) -> None:
    """Find, measure and rate potholes; write the table, their points and the surface grid."""
    cloud = read_cloud(io.input("cloud"))
    if len(cloud) < 100:
        raise StageError(f"potholes: only {len(cloud)} road points")
    matrix = read_transform(io.input("transform"))
    tiles = read_rows(io.input("tiles"))
    planes = read_rows(io.input("planes"))
    method = table_meta(io.input("planes")).get("method", "msac")
    levelled = apply(matrix, cloud.xyz)
    height, owner = tile_planes(levelled, tiles, planes)
    report_points = second_plane_points(levelled, owner, tiles, planes) if method == "report" else None
    if report_points is not None and params.surface == "local":
        params = PotholeParams(**{**params.__dict__, "surface": "plane"})
        io.warn("potholes: method=report measures depth from the tile planes (surface=plane), as its MATLAB baseline did")
    if params.surface == "local":
        # On a crowned road each tile's plane lands on one lane's cross slope or the other's; the smooth
        # local surface is fitted to the levelled heights directly and carries crown, grade and warp.
        height = levelled[:, 2]
    surf, found, point_owner, depth = detect(levelled, height, params, report_points, cloud.extra.get("views_agreeing"),
                                             cloud.rgb, cloud.extra.get("footprint"))
    back = invert(matrix)
    units = cloud.meta.get("input_units", "m")
    rows, rejected, rejects = [], {}, []
    for m in found:
        if m["rejected"]:
            for reason in m["rejected"].split(","):
                rejected[reason] = rejected.get(reason, 0) + 1
            centre = apply(back, np.array([[m["s_m"], m["t_m"], m["z_level"]]]))[0]
            rejects.append({"x": round(float(centre[0]), 3), "y": round(float(centre[1]), 3), "why": m["rejected"],
                            "max_depth_m": round(m["max_depth_m"], 4), "diameter_m": round(m["diameter_m"], 3),
                            "coverage": round(m["coverage"], 2), "density_ratio": round(m["density_ratio"], 2)})
            continue
        centre = apply(back, np.array([[m["s_m"], m["t_m"], m["z_level"]]]))[0]
        ring = m["outline_level"]
        outline = apply(back, np.column_stack([ring, np.full(len(ring), m["z_level"])]))[:, :2]
        tile = tiles[int(np.searchsorted([t["core_x0"] for t in tiles[1:]], m["s_m"], side="right"))]
        rows.append({
            "pothole_id": f"P{len(rows) + 1:04d}", "x": float(centre[0]), "y": float(centre[1]), "z": float(centre[2]),
            "max_depth_m": m["max_depth_m"], "mean_depth_m": m["mean_depth_m"], "area_m2": m["area_m2"],
            "volume_m3": m["volume_m3"], "diameter_m": m["diameter_m"], "length_m": m["length_m"],
            "width_m": m["width_m"], "severity_fhwa": severity_fhwa(m["max_depth_m"]),
            "severity_astm": severity_astm(m["max_depth_m"], m["diameter_m"]),
            "n_points": int((point_owner == m["index"]).sum()), "tile_id": tile["tile_id"],
            "confidence": m["confidence"], "outline_wkt": wkt_polygon(outline), "s_m": m["s_m"], "t_m": m["t_m"],
            "coverage": m["coverage"], "density_ratio": m["density_ratio"], "rim_rms_m": m["rim_rms_m"],
            "resolution_m": m["resolution_m"] if math.isfinite(m["resolution_m"]) else None,
            "depth_spread_m": m.get("depth_spread_m", 0.0),
            "units_assumed": units, "water_filled": bool(m["water_filled"]),
        })
    add_lonlat(rows, cloud.meta)
    meta = {"units_assumed": units, "units_source": cloud.meta.get("units_source", "unknown"), "method": method,
            "surface": params.surface, "cell_m": surf.grid.cell, "input_to_level": matrix.tolist(),
            **{k: cloud.meta[k] for k in GEO_KEYS if k in cloud.meta}}
    # the candidates: the distress classifier after this stage keeps the potholes among them (kind potholes)
    write_table(io.output("potholes", "potholes.parquet", kind="pothole_candidates"),
                rows, meta=meta, schema=SCHEMA)
    sel = point_owner >= 0
    pts = cloud.subset(sel)
    # the candidates' points (`pothole`: the candidate's row + 1); the classifier keeps the potholes' in potholes.laz
    write_las(io.output("cloud", "candidates.laz", kind="pointcloud"),
              Cloud(pts.xyz, pts.rgb, {"depth_m": depth[sel].astype(np.float32),
                                       "pothole": (point_owner[sel] + 1).astype(np.uint16),
                                       **({"views_agreeing": pts.extra["views_agreeing"]}
                                          if "views_agreeing" in pts.extra else {})}, meta={**cloud.meta, **meta}))
    g = surf.grid
    grid_path = io.output("grid", "surface_grid.npz", kind="grid")
    # the levelled heights and, when the cloud has colour, the mean colour per cell: what the distress
    # classifier after this stage measures on, so it need not read the cloud again
    layers = {"height": surf.height.astype(np.float32)}
    if surf.rgb is not None:
        layers["rgb"] = surf.rgb.astype(np.float32)
    with open(grid_path, "wb") as f:
        np.savez_compressed(f, elevation=(surf.height - surf.surface).astype(np.float32),
                            counts=surf.counts.astype(np.int32), grid=np.array([g.x0, g.y0, g.cell, g.nx, g.ny]),
                            **layers)
    io.metric("units_assumed", units)
    io.metric("n_potholes", len(rows))
    io.metric("n_rejected", rejected)
    io.metric("rejected", sorted(rejects, key=lambda r: -r["max_depth_m"])[:50])
    io.metric("cell_m", g.cell)
    io.metric("n_pothole_points", int(sel.sum()))
    elevation = height - surf.surface.reshape(-1)[surf.grid.flat_index(levelled[:, :2])]
    _record(io, rows, [m for m in found if not m["rejected"]], [m for m in found if m["rejected"]], back)
    io.rec.points("cloud/elevation", cloud.xyz, values=1000 * elevation,
                  limit=colour_limit_mm([r["max_depth_m"] for r in rows]))


def _record(io: StageIO, rows: list[dict], kept: list[dict], rejected: list[dict], back: np.ndarray) -> None:
    """The candidates' outlines and the rejected ones' with their reasons, both hidden: the distress classifier
    after this stage logs the final potholes (`potholes/<id>`) and what the other candidates are."""
    def ring(m: dict) -> np.ndarray:
        xy = m["outline_level"]
        closed = np.column_stack([xy, np.full(len(xy), m["z_level"])])[[*range(len(xy)), 0] if len(xy) else []]
        return apply(back, closed.reshape(-1, 3))

    for entity, found, labels, rgb in (
            ("pothole_candidates", kept, [f"candidate {r['pothole_id']} ({1000 * r['max_depth_m']:.0f} mm)" for r in rows],
             (200, 200, 200)),
            ("potholes/rejected", rejected, [f"rejected: {m['rejected']} ({1000 * m['max_depth_m']:.0f} mm)"
                                             for m in rejected], (120, 120, 255))):
        if found:
            io.rec.lines3d(entity, [ring(m) for m in found], colors=[rgb], radii=[0.005], labels=labels)
            io.rec.hide(entity)


STAGE = Stage(name="potholes", fn=pothole_detect, params=PotholeParams,
              inputs=("cloud", "transform", "tiles", "planes"), outputs=("potholes", "cloud", "grid"),
              doc="Pothole instances: depth/area/volume/severity with false-positive guards.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
