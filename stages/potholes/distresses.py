"""Distresses: what a pavement inspector would call each depression or bump on the road surface.

The pothole stage finds candidates and measures them against their local surface; this stage decides
what each one is and finds the distresses a pothole detector is blind to, on the surface grid the
pothole stage measured on (levelled heights and mean colour per cell, resampled to `cell_m`):

* Straightedges, as ASTM D6433 measures: at every cell the gap under a straightedge centred there,
  resting on the surface (the upper concave envelope of the profile within half its length either
  side). A 3 m straightedge along the road and one across it: a pit shows under both, a rut (long
  along the road) only under the transverse one, the crown and grade under neither. Bumps are the
  same gaps under the surface turned upside down.
* Ruts: cells whose gap under a 1.2 m transverse straightedge is at least `rut_min_depth_m` while
  the longitudinal one sees nothing, grouped along the road; at least `rut_min_length_m` long and
  `rut_min_elongation` times longer than wide. Depth: the mean over the rut's length of the deepest
  straightedge gap in each cross-section (ASTM's mean rut depth).
* Colour, when the cloud has it: cells much darker than the road around them (lids, patches).
* Holes in the data enclosed by the road, whose shoreline lies below the road around them: water.

Every region (pothole candidate, pit, bump, dark area, hole) gets one kind, with the reason logged:

  manhole     a disc or square of 0.5-0.85 m (its outline fills the best disc or square), flat floor or
              top, at, below or above the road; darker than the road when there is colour
  rut         elongated along the road axis (see above); also a pothole candidate lying on one
  patch       a raised or flush area with a sharp, nearly rectangular outline (dark or raised)
  depression  wide, shallow, smooth: no sharp rim, depth/diameter small, same colour as the road
  water       a hole in the data bounded like a puddle
  pothole     every other pothole candidate (potholes keep the pothole stage's measures)

The potholes among the candidates are written as this stage's `potholes` table (the catalog's
`potholes`), so a lid is never a pothole; every distress is a row of `distresses`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from scipy import ndimage

from stages.geometry.transform import apply, invert
from stages.potholes.potholes import SCHEMA as POTHOLE_SCHEMA
from stages.potholes.potholes import add_lonlat
from stages.potholes.road_grid import masked_smooth, read_transform
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table

KINDS = ("pothole", "rut", "depression", "patch", "manhole", "water")
_STRINGS = {"distress_id", "kind", "severity_astm", "outline_wkt", "pothole_id", "reason"}
COLUMNS = ("distress_id", "kind", "x", "y", "z", "depth_m", "length_m", "width_m", "area_m2", "severity_astm",
           "confidence", "outline_wkt", "s_m", "t_m", "pothole_id", "reason", "lat", "lon")
SCHEMA = pa.schema([(c, pa.string() if c in _STRINGS else pa.float64()) for c in COLUMNS])
SEVERITY_RGB = {"none": (150, 150, 150), "low": (240, 200, 0), "medium": (255, 120, 0), "high": (220, 0, 0)}
COLOURS = {"pothole": (230, 40, 30), "rut": (250, 160, 20), "depression": (60, 120, 230), "patch": (120, 120, 120),
           "manhole": (200, 40, 200), "water": (30, 200, 230)}


@dataclass(frozen=True)
class DistressParams:
    cell_m: float = 0.05  # the grid the classifier measures on (the pothole grid is block-averaged to it)
    coarse_m: float = 0.1  # the grid of the straightedge gaps
    long_straightedge_m: float = 4.0  # pits and bumps under straightedges this long both ways (ASTM's 3 m and more)
    rut_straightedge_m: float = 1.2  # ASTM D6433's transverse straightedge for ruts
    rut_min_depth_m: float = 0.003
    rut_min_length_m: float = 4.0
    rut_min_width_m: float = 0.2
    rut_min_elongation: float = 4.0
    rut_max_width_m: float = 1.2
    # a rut's width: where its mean cross-section is at least this fraction of its depth (and this deep): its
    # toes, as far out as the straightedge gap stands above its noise
    rut_width_frac: float = 0.05
    rut_width_floor_m: float = 0.0005
    rut_bridge_m: float = 3.0  # gaps of up to this along a rut (occlusions, holes) are bridged
    rut_smooth_m: float = 0.25  # heights are averaged along the road over this sigma for the rut gaps
    pit_min_depth_m: float = 0.004  # pits and bumps: at least this deep/high under both straightedges
    min_area_m2: float = 0.08
    lid_min_size_m: float = 0.5
    lid_max_size_m: float = 0.85
    lid_min_sharpness: float = 0.6  # cells at 70% of the offset / cells at 25% of it: a lid's edge is a step
    lid_min_fill: float = 0.75  # outline against the best disc or square: intersection over union
    lid_max_floor_rms: float = 0.25  # floor/top rms about its median, as a fraction of the offset (+2 mm)
    dark_levels: float = 18.0  # darker than the road around it by this many grey levels: a lid or a patch
    patch_min_fill: float = 0.8  # patches: region area / its minimum rectangle
    # a sag the pothole stage did not report is a depression from this deep and wide (the road's own
    # unevenness makes 6-8 mm sags under a 4 m straightedge on generated roads)
    depression_min_depth_m: float = 0.008
    depression_min_area_m2: float = 0.3
    depression_ring_inner_m: float = 0.3  # a depression's road: this far around the sag found ...
    depression_ring_outer_m: float = 1.0  # ... out to this far
    depression_edge_frac: float = 0.2  # its outline: where it is this fraction of its depth below that road
    depression_max_depth_m: float = 0.025
    depression_min_diameter_m: float = 0.8
    depression_max_ratio: float = 0.02  # without colour: depth / diameter at most this
    depression_max_ratio_colour: float = 0.04  # with colour: and the interior looks like the road around it
    colour_shift: float = 0.06  # potholes: interior chroma or brightness differs from the road by this much
    water_min_drop_m: float = 0.003  # a hole's shoreline at least this far below the road around it


# ------------------------------------------------------------------------------------------ grid
@dataclass
class Field:
    """The road on the classifier's grid, levelled frame: arrays (ny, nx)."""

    x0: float
    y0: float
    cell: float
    height: np.ndarray  # mean levelled height, NaN without data
    counts: np.ndarray
    grey: np.ndarray | None  # mean grey level, NaN without data; None without colour
    chroma: np.ndarray | None  # (R - B) / grey
    road: np.ndarray  # cells on the road (with data, or holes enclosed by data)
    smooth: np.ndarray | None = None  # heights lightly smoothed (one cell)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.height.shape
        return np.meshgrid(self.x0 + (np.arange(nx) + 0.5) * self.cell, self.y0 + (np.arange(ny) + 0.5) * self.cell)


def load_field(path, cell_m: float) -> Field:
    """The pothole stage's surface grid, block-averaged (count-weighted) to about `cell_m`."""
    with np.load(path) as z:
        if "height" not in z:
            raise StageError("distresses: the surface grid has no heights (written by an older pothole stage)")
        counts, height, g = z["counts"].astype(np.float64), z["height"].astype(np.float64), z["grid"]
        rgb = z["rgb"].astype(np.float64) if "rgb" in z else None
    x0, y0, cell = float(g[0]), float(g[1]), float(g[2])
    f = max(1, int(round(cell_m / cell)))
    ny, nx = counts.shape
    py, px = -ny % f, -nx % f

    def block(a):
        a = np.pad(a, ((0, py), (0, px)))
        return a.reshape(a.shape[0] // f, f, a.shape[1] // f, f).sum(axis=(1, 3))

    w = np.where(np.isfinite(height), counts, 0.0)
    n = block(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.where(n > 0, block(np.nan_to_num(height) * w) / np.maximum(n, 1e-9), np.nan)
        grey = chroma = None
        if rgb is not None:
            wc = np.where(np.isfinite(rgb[..., 0]), counts, 0.0)
            nc = block(wc)
            ch = [np.where(nc > 0, block(np.nan_to_num(rgb[..., k]) * wc) / np.maximum(nc, 1e-9), np.nan) for k in range(3)]
            grey = (ch[0] + ch[1] + ch[2]) / 3.0
            if np.nanstd(grey) < 1.0:  # a constant colour is no colour
                grey = None
            else:
                chroma = (ch[0] - ch[2]) / np.maximum(grey, 1.0)
    valid = n > 0
    road = ndimage.binary_fill_holes(ndimage.binary_closing(valid, structure=np.ones((3, 3))))
    return Field(x0, y0, cell * f, h, n, grey, chroma, road, np.where(valid, masked_smooth(h, valid.astype(float), 1.0),
                                                                       np.nan))


def straightedge_gap(h: np.ndarray, axis: int, half_cells: int, step: int = 1) -> np.ndarray:
    """Per cell, the gap under a straightedge of 2 x half_cells cells centred there along `axis`, resting
    on the profile: max over supports a < i < b of the chord h(a)..h(b) at i, minus h(i). NaN where the
    straightedge finds no support on one side."""
    a = np.moveaxis(h, axis, -1)
    n = a.shape[-1]
    k = half_cells
    pad = np.full(a.shape[:-1] + (k,), np.nan)
    p = np.concatenate([pad, a, pad], axis=-1)
    best = np.full(a.shape, -np.inf)
    for da in range(1, k + 1, step):
        left = p[..., k - da:k - da + n]
        for db in range(1, k + 1, step):
            right = p[..., k + db:k + db + n]
            np.fmax(best, left + (right - left) * (da / (da + db)), out=best)
    with np.errstate(invalid="ignore"):
        gap = np.where(np.isfinite(best) & np.isfinite(a), best - a, np.nan)
    return np.moveaxis(gap, -1, axis)


# ------------------------------------------------------------------------------------------ shapes
def shape_fill(mask: np.ndarray) -> tuple[float, float, float]:
    """(IoU with the best disc, IoU with the best square over 18 orientations, area / minimum rectangle)."""
    yy, xx = np.nonzero(mask)
    if len(xx) < 5:
        return 0.0, 0.0, 0.0
    cx, cy = xx.mean() + 0.5, yy.mean() + 0.5
    area = float(len(xx))
    u, v = xx + 0.5 - cx, yy + 0.5 - cy
    ny, nx = mask.shape
    gy, gx = np.mgrid[0:ny, 0:nx]
    gu, gv = gx + 0.5 - cx, gy + 0.5 - cy
    r = math.sqrt(area / math.pi)
    disc = np.hypot(gu, gv) <= r
    iou_disc = float((disc & mask).sum() / max((disc | mask).sum(), 1))
    best_sq, best_rect = 0.0, 0.0
    half = math.sqrt(area) / 2
    for ang in np.radians(np.arange(0, 90, 5)):
        c, s = math.cos(ang), math.sin(ang)
        pu, pv = c * gu + s * gv, -s * gu + c * gv
        sq = (np.abs(pu) <= half) & (np.abs(pv) <= half)
        best_sq = max(best_sq, float((sq & mask).sum() / max((sq | mask).sum(), 1)))
        ru, rv = c * u + s * v, -s * u + c * v
        best_rect = max(best_rect, area / max((np.ptp(ru) + 1) * (np.ptp(rv) + 1), 1.0))
    return iou_disc, best_sq, best_rect


def outline_xy(mask: np.ndarray, x0: float, y0: float, cell: float) -> np.ndarray:
    """The region's outline as a closed polygon (levelled x, y), from its 0.5 contour."""
    import contourpy

    lines = contourpy.contour_generator(z=np.pad(mask.astype(np.float64), 1)).lines(0.5)
    if not lines:
        return np.zeros((0, 2))
    ln = max(lines, key=len) - 1.0
    return np.column_stack([x0 + (ln[:, 0] + 0.5) * cell, y0 + (ln[:, 1] + 0.5) * cell])


def wkt(xy: np.ndarray) -> str:
    if len(xy) < 3:
        return "POLYGON EMPTY"
    ring = np.vstack([xy, xy[:1]]) if not np.allclose(xy[0], xy[-1]) else xy
    return "POLYGON ((" + ", ".join(f"{x:.4f} {y:.4f}" for x, y in ring) + "))"


def parse_wkt(text: str) -> np.ndarray:
    inner = text.strip()
    if not inner.upper().startswith("POLYGON") or "EMPTY" in inner.upper():
        return np.zeros((0, 2))
    body = inner[inner.index("((") + 2:inner.index(")")]
    return np.array([[float(v) for v in p.split()[:2]] for p in body.split(",")])


# ------------------------------------------------------------------------------------------ severity
def severity(kind: str, depth_m: float) -> str:
    """ASTM D6433 severity of a rut (distress 15), depression (6) or patch (11, by its ride step)."""
    d = abs(depth_m)
    if kind == "rut":
        return "none" if d < 0.006 else "low" if d <= 0.013 else "medium" if d <= 0.025 else "high"
    if kind == "depression":
        return "none" if d < 0.003 else "low" if d <= 0.025 else "medium" if d <= 0.051 else "high"
    if kind == "patch":
        return "low" if d < 0.013 else "medium" if d <= 0.025 else "high"
    return "none"


# ------------------------------------------------------------------------------------------ classify
@dataclass
class Region:
    mask: np.ndarray  # bool over the whole grid
    source: str  # candidate | pit | bump | dark | hole | rut
    candidate: dict | None = None


def regions_from(mask: np.ndarray, min_cells: int, source: str) -> list[Region]:
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return []
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    out = []
    for k, win in enumerate(ndimage.find_objects(labels), start=1):
        if win is None or sizes[k] < min_cells:
            continue
        m = np.zeros(mask.shape, bool)
        m[win] = labels[win] == k
        out.append(Region(m, source))
    return out


def candidate_mask(row: dict, f: Field, matrix: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    ring = parse_wkt(row.get("outline_wkt") or "")
    out = np.zeros(f.height.shape, bool)
    if len(ring) < 3:
        return out
    lev = apply(matrix, np.column_stack([ring, np.full(len(ring), row.get("z") or 0.0)]))[:, :2]
    i0 = max(int((lev[:, 0].min() - f.x0) / f.cell) - 1, 0)
    i1 = min(int((lev[:, 0].max() - f.x0) / f.cell) + 2, out.shape[1])
    j0 = max(int((lev[:, 1].min() - f.y0) / f.cell) - 1, 0)
    j1 = min(int((lev[:, 1].max() - f.y0) / f.cell) + 2, out.shape[0])
    if i1 <= i0 or j1 <= j0:
        return out
    X, Y = np.meshgrid(f.x0 + (np.arange(i0, i1) + 0.5) * f.cell, f.y0 + (np.arange(j0, j1) + 0.5) * f.cell)
    inside = MplPath(lev).contains_points(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    out[j0:j1, i0:i1] = inside
    if not out.any():  # smaller than a cell: the cell of its centre
        j, i = int((row["t_m"] - f.y0) / f.cell), int((row["s_m"] - f.x0) / f.cell)
        if 0 <= j < out.shape[0] and 0 <= i < out.shape[1]:
            out[j, i] = True
    return out


def ring_of(mask: np.ndarray, inner: int, outer: int) -> np.ndarray:
    """Cells more than `inner` and at most `outer` dilations away from the mask."""
    core = ndimage.binary_dilation(mask, iterations=inner) if inner > 0 else mask  # 0 iterations: until it fills
    return ndimage.binary_dilation(mask, iterations=outer) & ~core


def classify(f: Field, candidates: list[dict], matrix: np.ndarray, p: DistressParams) -> list[dict]:
    """Every distress on the grid: kind, measures, confidence and the reason for the call (levelled frame)."""
    cell = f.cell
    valid = f.counts > 0
    # the straightedge gaps are smooth on the scale of their straightedges: computed on a grid about
    # `coarse_m` and carried back to the classifier's grid
    c = max(1, int(round(p.coarse_m / cell)))
    hc, vc = _block(f.height, f.counts, c)
    hs = np.where(vc, masked_smooth(hc, vc.astype(float), 1.0), np.nan)
    k_long = max(2, int(round(p.long_straightedge_m / 2 / (cell * c))))
    pit_xc = straightedge_gap(hs, 1, k_long)
    pit_c = np.fmin(pit_xc, straightedge_gap(hs, 0, k_long))
    bump_c = np.fmin(straightedge_gap(-hs, 1, k_long), straightedge_gap(-hs, 0, k_long))
    # ruts: heights averaged along the road, a transverse straightedge, nothing under the longitudinal one
    hr = np.where(vc, _smooth(hc, vc, (0.5, max(p.rut_smooth_m / (cell * c), 0.5))), np.nan)
    rut_c = straightedge_gap(hr, 0, max(2, int(round(p.rut_straightedge_m / 2 / (cell * c)))))
    shape = f.height.shape
    pit, pit_x, bump, rut_gap = (_unblock(a, c, shape) for a in (pit_c, pit_xc, bump_c, rut_c))
    inner_road = ndimage.binary_erosion(f.road, iterations=max(1, int(round(0.3 / cell))))
    # beside a bump (a raised lid or patch) a transverse straightedge rests on the bump: no rut there
    bumps = np.zeros(shape, bool)
    for reg in regions_from(np.nan_to_num(bump) >= p.pit_min_depth_m, max(3, int(p.min_area_m2 / cell**2)), "bump"):
        # a straightedge from below rests in a sunk lid or a pothole beside it: no bump of its own
        beside_pit = (ndimage.binary_dilation(reg.mask, iterations=max(1, int(round(0.3 / cell))))
                      & (np.nan_to_num(pit) >= p.pit_min_depth_m)).any()
        if not beside_pit and np.ptp(np.flatnonzero(reg.mask.any(axis=0))) * cell <= p.long_straightedge_m:
            bumps |= reg.mask
    near_bump = ndimage.binary_dilation(bumps, iterations=max(1, int(round(0.5 * p.rut_straightedge_m / cell))))
    rut_area = inner_road & (np.nan_to_num(rut_gap) >= p.rut_min_depth_m)
    dark = _dark(f, valid, p) if f.grey is not None else None
    if dark is not None:  # a rut is the road's own surface worn down: dark lids and patches are not part of one
        rut_area &= ~ndimage.binary_dilation(dark, iterations=2)
    # a rut's core shows nothing under the longitudinal straightedge and is not beside a bump; within half its
    # length of a rut's end the longitudinal one does (it rests on the road beyond the end), so the core grows
    # along the road through the rut's area
    rut_core = rut_area & ~near_bump & (np.nan_to_num(pit_x) < 0.5 * np.nan_to_num(rut_gap))
    # where the straightedge has no data (blocks of `coarse_m` without points, stray empty ones aside)
    no_data = ndimage.binary_opening(~np.isfinite(rut_gap), structure=np.ones((3, 3), bool))
    min_cells = max(3, int(p.min_area_m2 / cell**2))
    out: list[dict] = []
    taken = np.zeros(f.height.shape, bool)
    # pothole candidates first: each is classified, ruts among them later joined with their rut
    cand_regions = [Region(candidate_mask(r, f, matrix), "candidate", r) for r in candidates]
    ruts = _ruts(rut_core, rut_area, no_data, rut_gap, f, p)
    for reg in cand_regions:
        d = _judge(reg, f, pit, bump, valid, p)
        on_rut = next((r for r in ruts if (r["mask"] & reg.mask).sum() >= 0.5 * max(reg.mask.sum(), 1)), None)
        if on_rut is not None and d["kind"] != "manhole":
            on_rut.setdefault("pothole_ids", []).append(reg.candidate["pothole_id"])
        else:
            out.append(d)
        taken |= reg.mask
    for r in ruts:
        taken |= r["mask"]
        out.append(_rut_row(r, f, p))
    # pits, bumps and dark areas the pothole stage did not report
    grow = ndimage.binary_dilation(taken, iterations=2)
    extra = []
    extra += regions_from(f.road & valid & (np.nan_to_num(pit) >= p.pit_min_depth_m) & ~grow, min_cells, "pit")
    extra += regions_from(f.road & valid & (np.nan_to_num(bump) >= p.pit_min_depth_m) & ~grow, min_cells, "bump")
    if dark is not None:
        extra += regions_from(dark & ~grow, min_cells, "dark")
    merged = _merge(extra, f.height.shape)
    for reg in merged:
        d = _judge(reg, f, pit, bump, valid, p)
        if d is not None and d["kind"] == "depression":
            sag = _sag(d["mask"], f, valid, p)
            if sag is not None:
                m, depth = sag[0], max(sag[1], d["depth_m"])
                X, Y = f.centres()
                cols, rows_ = np.flatnonzero(m.any(axis=0)), np.flatnonzero(m.any(axis=1))
                d |= {"mask": m, "s_m": float(X[m].mean()), "t_m": float(Y[m].mean()), "depth_m": depth,
                      "length_m": float(np.ptp(cols) + 1) * f.cell, "width_m": float(np.ptp(rows_) + 1) * f.cell,
                      "area_m2": float(m.sum()) * f.cell**2, "severity_astm": severity("depression", depth),
                      "reason": d["reason"] + f"; {1000 * sag[1]:.0f} mm below the road around it, {m.sum() * f.cell**2:.2f} m2"}
        if d is not None:
            out.append(d)
    # holes in the data
    holes = f.road & ~valid & ~ndimage.binary_dilation(taken, iterations=1)
    for reg in regions_from(holes, max(3, int(0.03 / cell**2)), "hole"):
        d = _water(reg, f, valid, p)
        if d is not None:
            out.append(d)
    return out


def _block(values: np.ndarray, counts: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
    """Count-weighted block means of c x c cells, and which blocks have data."""
    if c == 1:
        return values, counts > 0
    ny, nx = values.shape
    w = np.pad(np.where(np.isfinite(values), counts, 0.0), ((0, -ny % c), (0, -nx % c)))
    v = np.pad(np.nan_to_num(values), ((0, -ny % c), (0, -nx % c)))
    shape = (w.shape[0] // c, c, w.shape[1] // c, c)
    n = w.reshape(shape).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (v * w).reshape(shape).sum(axis=(1, 3)) / np.maximum(n, 1e-9), np.nan), n > 0


def _unblock(a: np.ndarray, c: int, shape: tuple[int, int]) -> np.ndarray:
    """A block grid carried back to the fine grid (bilinear between block centres, NaN kept where all are NaN)."""
    if c == 1:
        return a
    iy = (np.arange(shape[0]) + 0.5) / c - 0.5
    ix = (np.arange(shape[1]) + 0.5) / c - 0.5
    coords = np.meshgrid(iy, ix, indexing="ij")
    known = np.isfinite(a)
    num = ndimage.map_coordinates(np.where(known, a, 0.0), coords, order=1, mode="nearest")
    den = ndimage.map_coordinates(known.astype(np.float64), coords, order=1, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0.5, num / np.maximum(den, 1e-9), np.nan)


def _smooth(values: np.ndarray, valid: np.ndarray, sigma: tuple[float, float]) -> np.ndarray:
    w = valid.astype(np.float64)
    num = ndimage.gaussian_filter(np.where(valid, np.nan_to_num(values), 0.0) * w, sigma, mode="nearest", truncate=3.0)
    den = ndimage.gaussian_filter(w, sigma, mode="nearest", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-6, num / den, np.nan)


def _dark(f: Field, valid: np.ndarray, p: DistressParams) -> np.ndarray:
    """Cells much darker than the road around them (the road's grey from a wide robust average)."""
    grey = np.where(valid, f.grey, np.nan)
    c = max(1, int(round(0.2 / f.cell)))  # the road's grey varies slowly: a 1 m average on 20 cm blocks
    sig = 1.0 / (f.cell * c)
    use = valid
    for _ in range(3):
        gb, vb = _block(np.where(use, grey, np.nan), f.counts * use, c)
        ref = _unblock(masked_smooth(gb, vb.astype(float), sig), c, grey.shape)
        use = valid & (np.abs(grey - ref) < p.dark_levels * 0.6)
    g1 = masked_smooth(grey, valid.astype(float), 1.5)
    drop = np.nan_to_num(ref - g1)
    seeds = ndimage.binary_opening(valid & (drop >= p.dark_levels), iterations=1)
    # out to where most of the contrast is gone: the outline of a uniform dark area at its edge, not
    # inside it; the road's own grain (a few cells of dark stones) is cut off by an opening
    grown = ndimage.binary_propagation(seeds, mask=ndimage.binary_closing(valid & (drop >= 0.6 * p.dark_levels)))
    return ndimage.binary_opening(grown, iterations=2)


def _merge(regions: list[Region], shape) -> list[Region]:
    """Dark areas are regions of their own (a colour outline is sharper than a straightedge's, and two lids
    a metre apart stay two); the pits and bumps around them join them; other touching pits become one region,
    touching bumps another, never one of both: beside a sag the straightedge laid on the surface turned upside
    down rests on the sag and sees the road around it as a bump as high as the sag is deep (and the other way
    round beside a bump), so each is judged on its own and the artefact, level with the road, is nothing."""
    if not regions:
        return []
    out = []
    used = np.zeros(shape, bool)
    others = [r for r in regions if r.source != "dark"]
    for d in (r for r in regions if r.source == "dark"):
        win = _window(d.mask, 4)
        near = np.zeros(shape, bool)
        near[win] = ndimage.binary_dilation(d.mask[win], iterations=3)
        srcs = {"dark"} | {o.source for o in others if (o.mask[win] & near[win]).any()}
        out.append(Region(ndimage.binary_fill_holes(d.mask), "+".join(sorted(srcs))))
        used |= near
    groups = {}
    for src in ("pit", "bump"):
        union = np.zeros(shape, bool)
        for r in others:
            if r.source == src:
                union |= r.mask
        union &= ~used
        groups[src] = [r.mask & union for r in regions_from(ndimage.binary_dilation(union, iterations=1), 1, src)]
    return out + [Region(m, src) for src in ("pit", "bump") for m in groups[src]]


def _ruts(core: np.ndarray, area: np.ndarray, no_data: np.ndarray, gap: np.ndarray, f: Field,
          p: DistressParams) -> list[dict]:
    """Ruts: cores grown along the road through the rut area out to the rut's ends, joined across gaps in the
    data only (an occlusion hides a stretch of rut; a stretch of road with data and no rut ends one), long and
    narrow ones kept and measured where the data supports them."""
    along = np.array([[0, 0, 0], [1, 1, 1], [0, 0, 0]], bool)
    reach = max(1, int(round((0.5 * p.long_straightedge_m + 0.2) / f.cell)))
    cells = ndimage.binary_dilation(core, structure=along, iterations=reach, mask=area)
    # bridged: a run along the road of at most rut_bridge_m, all of it without data or near such cells (within
    # 0.5 m along the road, 0.15 m across: the straightedges and the smoothing lose their support there)
    along_m, across_m = (max(1, int(round(v / f.cell))) for v in (0.5, 0.15))
    gapish = ndimage.binary_dilation(no_data, structure=np.ones((2 * across_m + 1, 2 * along_m + 1), bool))
    span = max(1, int(round(p.rut_bridge_m / 2 / f.cell)))
    bridged = cells | (ndimage.binary_closing(cells, structure=np.ones((1, 2 * span + 1), bool)) & gapish)
    labels, n = ndimage.label(bridged, structure=np.ones((3, 3)))
    out = []
    for k, win in enumerate(ndimage.find_objects(labels), start=1):
        if win is None:
            continue
        m = np.zeros(cells.shape, bool)
        m[win] = (labels[win] == k) & cells[win]
        cols = np.flatnonzero(m.any(axis=0))
        if len(cols) == 0:
            continue
        length = (cols[-1] - cols[0] + 1) * f.cell  # from its first to its last cross-section with data
        band = m.sum() * f.cell / len(cols)
        if length < p.rut_min_length_m or length < p.rut_min_elongation * band or not \
                p.rut_min_width_m <= band <= p.rut_max_width_m:
            continue
        g = np.where(m, np.nan_to_num(gap), 0.0)
        per_col = g.max(axis=0)[cols]
        out.append({"mask": m, "depth": float(per_col[per_col > 0].mean()), "length": float(length),
                    "width": _rut_width(gap, np.argmax(g[:, cols], axis=0), cols, p, f.cell)})
    return out


def _rut_width(gap: np.ndarray, deepest: np.ndarray, cols: np.ndarray, p: DistressParams, cell: float) -> float:
    """The width of a rut's mean cross-section where the straightedge gap is at least `rut_width_frac` of its
    depth and `rut_width_floor_m` (the median over the rut's sections, each centred on its deepest cell, so the
    noise averages out; linear between cells)."""
    half = int(round(p.rut_max_width_m / cell))
    ny = gap.shape[0]
    rows = deepest[:, None] + np.arange(-half, half + 1)[None, :]
    inside = (rows >= 0) & (rows < ny)
    sections = np.where(inside, gap[np.clip(rows, 0, ny - 1), cols[:, None]], np.nan)
    known = np.isfinite(sections).any(axis=0)
    prof = np.zeros(sections.shape[1])
    prof[known] = np.nanmedian(sections[:, known], axis=0)
    level = max(p.rut_width_frac * prof[half], p.rut_width_floor_m)
    if prof[half] <= level:
        return 0.0

    def crossing(step: int) -> float:
        i = half
        while 0 <= i + step < len(prof) and prof[i + step] >= level:
            i += step
        if not 0 <= i + step < len(prof):
            return float(i)
        a, b = prof[i], prof[i + step]  # a >= level > b
        return i + step * (a - level) / max(a - b, 1e-12)

    return float((crossing(1) - crossing(-1)) * cell)


def _rut_row(r: dict, f: Field, p: DistressParams) -> dict:
    X, Y = f.centres()
    m = r["mask"]
    depth = r["depth"]
    ids = ",".join(r.get("pothole_ids", []))
    reason = (f"rut: {r['length']:.1f} m along the road x {r['width']:.2f} m, mean {1000 * depth:.1f} mm under a "
              f"{p.rut_straightedge_m:g} m transverse straightedge, none under the {p.long_straightedge_m:g} m "
              f"longitudinal one" + (f"; includes pothole candidate(s) {ids}" if ids else ""))
    conf = min(1.0, r["length"] / (2 * p.rut_min_length_m)) * (1 - math.exp(-depth / 0.003))
    return {"kind": "rut", "s_m": float(X[m].mean()), "t_m": float(Y[m].mean()), "z_level": float(np.nanmean(f.height[m])),
            "depth_m": depth, "length_m": r["length"], "width_m": r["width"], "area_m2": float(m.sum() * f.cell**2),
            "severity_astm": severity("rut", depth), "confidence": float(conf), "mask": m, "pothole_id": ids or None,
            "reason": reason}


def _colour(reg: Region, f: Field, valid: np.ndarray) -> tuple[float, float] | None:
    """(interior grey minus the road's around it, interior chroma minus the road's), None without colour."""
    if f.grey is None:
        return None
    inner = ndimage.binary_erosion(reg.mask, iterations=1) & valid
    if inner.sum() < 2:
        inner = reg.mask & valid
    ring = ring_of(reg.mask, 2, 5) & valid & f.road
    if inner.sum() == 0 or ring.sum() == 0:
        return None
    return (float(np.nanmedian(f.grey[inner]) - np.nanmedian(f.grey[ring])),
            float(np.nanmedian(f.chroma[inner]) - np.nanmedian(f.chroma[ring])))


def _window(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    ny, nx = mask.shape
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, ny)),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, nx)))


def _crop(f: Field, win: tuple[slice, slice]) -> Field:
    sy, sx = win

    def c(a):
        return None if a is None else a[win]

    return Field(f.x0 + sx.start * f.cell, f.y0 + sy.start * f.cell, f.cell, f.height[win], f.counts[win], c(f.grey),
                 c(f.chroma), f.road[win], c(f.smooth))


def _ring_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """z = a x + b y + c through a ring of cells, robustly: a neighbour's rim or a marking in it does not tilt it."""
    a = np.column_stack([x, y, np.ones(len(x))])
    use = np.ones(len(z), bool)
    for _ in range(2):
        coef, *_ = np.linalg.lstsq(a[use], z[use], rcond=None)
        res = z - a @ coef
        use = np.abs(res - np.median(res)) <= max(3.0 * 1.4826 * np.median(np.abs(res - np.median(res))), 1e-4)
    return coef


def _sag(mask: np.ndarray, f: Field, valid: np.ndarray, p: DistressParams) -> tuple[np.ndarray, float] | None:
    """A depression measured as its own bowl (the straightedges see only its middle against a warped road): depth
    below a plane fitted to the road 0.3-1 m (`depression_ring_*_m`) around the sag they found, extent out to where it is
    `depression_edge_frac` of that deep."""
    inner, outer = (max(1, int(round(v / f.cell))) for v in (p.depression_ring_inner_m, p.depression_ring_outer_m))
    win = _window(mask, outer + 1)
    sub = _crop(f, win)
    X, Y = sub.centres()
    m, v = mask[win], valid[win] & np.isfinite(sub.smooth)
    ring = ring_of(m, inner, outer) & v
    if ring.sum() < 12 or not (m & v).any():
        return None
    coef = _ring_plane(X[ring], Y[ring], sub.smooth[ring])
    below = np.where(v, X * coef[0] + Y * coef[1] + coef[2] - sub.smooth, np.nan)
    depth = float(np.nanmax(np.where(m, below, np.nan)))
    deep = np.nan_to_num(below) >= max(p.depression_edge_frac * depth, 0.5 * p.pit_min_depth_m)
    m = ndimage.binary_fill_holes(ndimage.binary_propagation(m & deep, mask=deep & ~ring) | m)
    out = np.zeros(mask.shape, bool)
    out[win] = m
    return out, depth


def _judge(reg: Region, f: Field, pit: np.ndarray, bump: np.ndarray, valid: np.ndarray, p: DistressParams) -> dict | None:
    """The kind of one region, measured in a window around it."""
    if not reg.mask.any():
        return None
    win = _window(reg.mask, 10)
    full = reg.mask
    d = _judge_window(Region(reg.mask[win], reg.source, reg.candidate), _crop(f, win), pit[win], bump[win], valid[win], p)
    if d is not None:
        d["mask"] = full
    return d


def _judge_window(reg: Region, f: Field, pit: np.ndarray, bump: np.ndarray, valid: np.ndarray,
                  p: DistressParams) -> dict | None:
    cell = f.cell
    X, Y = f.centres()
    m = reg.mask
    area = float(m.sum()) * cell**2
    cand = reg.candidate
    size = math.sqrt(area)
    inner = ndimage.binary_erosion(m, iterations=2) & valid
    if inner.sum() < 3:
        inner = m & valid
    # offset below (+) or above (-) the road around it: a plane through the ring just outside
    ring = ring_of(m, 2, 5) & valid
    local = np.zeros(m.shape)
    win = np.ix_(*(np.flatnonzero(ndimage.binary_dilation(m, iterations=6).any(axis=a)) for a in (1, 0)))
    if ring.sum() >= 6:
        coef = _ring_plane(X[ring], Y[ring], f.smooth[ring])
        local[win] = X[win] * coef[0] + Y[win] * coef[1] + coef[2] - f.smooth[win]
    local = np.where(valid, local, np.nan)
    d_in = np.nan_to_num(local[inner])
    offset = float(np.median(d_in)) if d_in.size else 0.0
    floor_rms = float(1.4826 * np.median(np.abs(d_in - offset))) if d_in.size else 0.0  # robust spread
    near = ndimage.binary_dilation(m, iterations=2) & valid
    g_near = np.nan_to_num(local[near]) * (1.0 if offset >= 0 else -1.0)
    peak = abs(offset)
    sharp = float((g_near >= 0.7 * peak).sum() / max((g_near >= 0.25 * peak).sum(), 1)) if peak > 0 else 0.0
    disc, square, rect = shape_fill(m[np.ix_(m.any(axis=1), m.any(axis=0))])
    colour = _colour(reg, f, valid)
    # with a lid's shape less contrast will do; iron or concrete is grey, loose aggregate and soil are not
    dark = colour is not None and colour[0] <= -0.6 * p.dark_levels and abs(colour[1]) < p.colour_shift
    lid_size = p.lid_min_size_m <= size * (2 / math.sqrt(math.pi) if disc >= square else 1.0) <= p.lid_max_size_m
    flat = floor_rms <= p.lid_max_floor_rms * abs(offset) + 0.001 and (abs(offset) < 0.003 or sharp >= p.lid_min_sharpness)
    lid_shape = max(disc, square) >= p.lid_min_fill
    centre = (float(X[m].mean()), float(Y[m].mean()))
    z = float(np.nanmean(f.height[m])) if (m & valid).any() else 0.0
    shape_txt = f"{'disc' if disc >= square else 'square'} fill {max(disc, square):.2f}"
    base = {"s_m": centre[0], "t_m": centre[1], "z_level": z, "mask": m,
            "pothole_id": cand["pothole_id"] if cand else None}
    cols = np.flatnonzero(m.any(axis=0))
    rows_ = np.flatnonzero(m.any(axis=1))
    length = (cols[-1] - cols[0] + 1) * cell if len(cols) else 0.0
    width = (rows_[-1] - rows_[0] + 1) * cell if len(rows_) else 0.0
    colour_txt = "no colour" if colour is None else f"grey {colour[0]:+.0f}, chroma {colour[1]:+.2f} vs the road"
    water = bool(cand is not None and cand.get("water_filled"))  # only the waterline was measured: no lid, no sag
    if lid_size and lid_shape and flat and (dark if colour is not None else abs(offset) >= 0.005) and not water:
        where = "sunk" if offset > 0.003 else "raised" if offset < -0.003 else "flush"
        conf = max(disc, square) * (0.9 if dark or colour is None else 0.7)
        return base | {"kind": "manhole", "depth_m": offset, "length_m": length, "width_m": width, "area_m2": area,
                       "severity_astm": "none", "confidence": float(conf),
                       "reason": f"manhole: {shape_txt}, {size:.2f} m, flat (spread {1000 * floor_rms:.1f} mm), edge sharpness {sharp:.2f}, {where} "
                                 f"{1000 * abs(offset):.0f} mm, {colour_txt}"}
    if cand is not None:
        depth, dia = float(cand["max_depth_m"]), float(cand["diameter_m"])
        ratio = depth / max(dia, cell)
        if colour is not None:
            same = abs(colour[1]) < p.colour_shift and abs(colour[0]) < 100 * p.colour_shift
            smooth_wide = same and ratio <= p.depression_max_ratio_colour
        else:
            smooth_wide = depth <= p.depression_max_depth_m and dia >= p.depression_min_diameter_m and \
                ratio <= p.depression_max_ratio
        if smooth_wide and not water:
            # a depression is measured as ASTM does: its extent and depth under the straightedges
            pits = np.nan_to_num(pit) >= max(0.75 * p.pit_min_depth_m, 0.2 * depth)
            sag = ndimage.binary_propagation(m & pits, mask=pits) | m
            base["mask"] = sag
            depth = max(depth, float(np.nanmax(np.where(sag, pit, np.nan))))
            cols, rows_ = np.flatnonzero(sag.any(axis=0)), np.flatnonzero(sag.any(axis=1))
            return base | {"kind": "depression", "depth_m": depth, "length_m": float(np.ptp(cols) + 1) * cell,
                           "width_m": float(np.ptp(rows_) + 1) * cell, "area_m2": float(sag.sum()) * cell**2,
                           "severity_astm": severity("depression", depth), "confidence": 0.6,
                           "reason": f"depression: {1000 * depth:.0f} mm over {dia:.2f} m (depth/diameter {ratio:.3f}), "
                                     f"the road's own surface: {colour_txt}"}
        why = [f"{'water-filled, at least ' if water else ''}{1000 * depth:.0f} mm deep, {dia:.2f} m across"]
        if not lid_size or not lid_shape:
            why.append(f"not a lid ({shape_txt}, {size:.2f} m)")
        elif not flat:
            why.append(f"not a lid (floor spread {1000 * floor_rms:.1f} mm, edge sharpness {sharp:.2f})")
        else:
            why.append(f"not a lid ({colour_txt})")
        return base | {"kind": "pothole", "depth_m": depth, "length_m": float(cand["length_m"]),
                       "width_m": float(cand["width_m"]), "area_m2": float(cand["area_m2"]),
                       "severity_astm": cand["severity_astm"], "confidence": float(cand["confidence"]),
                       "reason": "pothole: " + "; ".join(why) + f"; {colour_txt}"}
    # a region the pothole stage did not report
    differs = colour is not None and abs(colour[0]) >= p.dark_levels
    looks_patch = differs if colour is not None else offset < -0.002
    if looks_patch and rect >= p.patch_min_fill and area >= 2 * p.min_area_m2:
        conf = rect * (0.9 if dark else 0.6)
        return base | {"kind": "patch", "depth_m": offset, "length_m": length, "width_m": width, "area_m2": area,
                       "severity_astm": severity("patch", offset), "confidence": float(conf),
                       "reason": f"patch: {area:.2f} m2, rectangle fill {rect:.2f}, "
                                 f"{'raised' if offset < -0.002 else 'flush'} {1000 * abs(offset):.0f} mm, {colour_txt}"}
    depth = float(np.nanmax(np.where(m, pit, np.nan))) if (m & np.isfinite(pit)).any() else 0.0
    under = float(np.median(np.nan_to_num(pit[inner]))) if inner.any() else 0.0  # sunk under the straightedges
    # a sag, not the road beside a bump (which the straightedge sees as a pit too): below the road around it
    if under >= p.pit_min_depth_m and depth >= p.depression_min_depth_m and area >= p.depression_min_area_m2 \
            and offset >= 0.5 * p.pit_min_depth_m and not differs and (colour is None or abs(colour[1]) < p.colour_shift):
        return base | {"kind": "depression", "depth_m": depth, "length_m": length, "width_m": width, "area_m2": area,
                       "severity_astm": severity("depression", depth), "confidence": float(min(1.0, depth / 0.01)),
                       "reason": f"depression: {1000 * depth:.0f} mm under a {p.long_straightedge_m:g} m straightedge "
                                 f"both ways, {area:.2f} m2, not reported as a pothole, {colour_txt}"}
    return None


def _water(reg: Region, f: Field, valid: np.ndarray, p: DistressParams) -> dict | None:
    """A hole in the data whose shoreline lies below the road further out: standing water."""
    win = _window(reg.mask, 10)
    d = _water_window(Region(reg.mask[win], reg.source), _crop(f, win), valid[win], p)
    if d is not None:
        d["mask"] = reg.mask
    return d


def _water_window(reg: Region, f: Field, valid: np.ndarray, p: DistressParams) -> dict | None:
    X, Y = f.centres()
    m = reg.mask
    shore = ring_of(m, 0, 1) & valid
    outer = ring_of(m, 4, 8) & valid
    if shore.sum() < 4 or outer.sum() < 8:
        return None
    a = np.column_stack([X[outer], Y[outer], np.ones(outer.sum())])
    coef, *_ = np.linalg.lstsq(a, f.height[outer], rcond=None)
    drop = float(np.median(np.column_stack([X[shore], Y[shore], np.ones(shore.sum())]) @ coef - f.height[shore]))
    if drop < p.water_min_drop_m:
        return None
    area = float(m.sum()) * f.cell**2
    cols, rows_ = np.flatnonzero(m.any(axis=0)), np.flatnonzero(m.any(axis=1))
    return {"kind": "water", "s_m": float(X[m].mean()), "t_m": float(Y[m].mean()),
            "z_level": float(np.nanmean(f.height[shore])), "depth_m": drop, "length_m": (cols[-1] - cols[0] + 1) * f.cell,
            "width_m": (rows_[-1] - rows_[0] + 1) * f.cell, "area_m2": area, "severity_astm": "none",
            "confidence": float(min(1.0, drop / 0.01)), "mask": m, "pothole_id": None,
            "reason": f"water: a hole in the data of {area:.2f} m2 whose shoreline is {1000 * drop:.0f} mm below the road "
                      "around it"}


# ------------------------------------------------------------------------------------------ stage
def distress_classify(io: StageIO, params: DistressParams) -> None:
    """Classify the pothole candidates and the road's other depressions and bumps; write both tables."""
    if params.cell_m <= 0:
        raise StageError(f"distresses: cell_m must be > 0, got {params.cell_m}")
    matrix = read_transform(io.input("transform"))
    f = load_field(io.input("grid"), params.cell_m)
    if not (f.counts > 0).any():
        raise StageError("distresses: the surface grid has no data")
    cand_path = io.input("potholes")
    candidates = read_rows(cand_path)
    found = classify(f, candidates, matrix, params)
    found.sort(key=lambda d: (d["s_m"], d["t_m"]))
    back = invert(matrix)
    rows = []
    counts = {k: 0 for k in KINDS}
    rings = {}
    for d in found:
        counts[d["kind"]] += 1
        centre = apply(back, np.array([[d["s_m"], d["t_m"], d["z_level"]]]))[0]
        ring = outline_xy(d["mask"], f.x0, f.y0, f.cell)
        ring3 = apply(back, np.column_stack([ring, np.full(len(ring), d["z_level"])])) if len(ring) else np.zeros((0, 3))
        did = f"D{len(rows) + 1:04d}"
        rings[did] = ring3
        rows.append({"distress_id": did, "kind": d["kind"], "x": float(centre[0]), "y": float(centre[1]),
                     "z": float(centre[2]), "depth_m": float(d["depth_m"]), "length_m": float(d["length_m"]),
                     "width_m": float(d["width_m"]), "area_m2": float(d["area_m2"]), "severity_astm": d["severity_astm"],
                     "confidence": float(d["confidence"]), "outline_wkt": wkt(ring3[:, :2]), "s_m": d["s_m"],
                     "t_m": d["t_m"], "pothole_id": d["pothole_id"], "reason": d["reason"]})
    meta = table_meta(cand_path)
    add_lonlat(rows, meta)
    keep = {r["pothole_id"] for r in rows if r["kind"] == "pothole"}
    potholes = [r for r in candidates if r["pothole_id"] in keep]
    # the meta says which candidates were something else, so this table is never byte-identical to (and never
    # the same artifact as) the candidates, even when every candidate was a pothole
    not_potholes = {r["pothole_id"]: r["kind"] for r in rows if r["pothole_id"] and r["kind"] != "pothole"}
    write_table(io.output("potholes", "potholes.parquet", kind="potholes"), potholes,
                meta={**meta, "classified_by": "distresses", "not_potholes": not_potholes}, schema=POTHOLE_SCHEMA)
    write_table(io.output("distresses", "distresses.parquet", kind="distresses"), rows,
                meta={**meta, "cell_m": f.cell}, schema=SCHEMA)
    # the potholes' points only: the candidates' cloud numbers each point by its candidate's row + 1
    cloud = read_cloud(io.input("cloud"))
    number = cloud.extra.get("pothole", np.zeros(len(cloud), np.uint16)).astype(np.int64)
    rank = {r["pothole_id"]: i + 1 for i, r in enumerate(candidates)}
    pts = cloud.subset(np.isin(number, [rank[pid] for pid in keep]))
    write_las(io.output("cloud", "potholes.laz", kind="pointcloud"), pts)
    io.metric("n_distresses", counts)
    io.metric("n_potholes", len(potholes))
    io.metric("not_potholes", sorted({r["pothole_id"] for r in candidates} - keep))
    io.metric("n_pothole_points", len(pts))
    _record(io, rows, rings, potholes, pts, rank)


def _record(io: StageIO, rows: list[dict], rings: dict, potholes: list[dict], pts: Cloud, rank: dict) -> None:
    """The final potholes under `potholes/<id>` (outline coloured by ASTM severity, labelled with id and depth,
    measures and why on the entity, points) with their table; every other distress under `distresses/<kind>/<id>`
    (outline in its kind's colour, and why), so a lid the pothole stage proposed shows as a lid, not a pothole."""
    why = {r["pothole_id"]: r for r in rows if r["kind"] == "pothole"}
    number = pts.extra.get("pothole", np.zeros(len(pts), np.uint16)).astype(np.int64)
    views = pts.extra.get("views_agreeing")
    table = []
    for p in potholes:
        d, own = why[p["pothole_id"]], number == rank[p["pothole_id"]]
        ring = parse_wkt(p.get("outline_wkt") or "")  # the pothole stage's outline, finer than the classifier's grid
        rgb = SEVERITY_RGB.get(p["severity_astm"], (255, 0, 255))
        entity = f"potholes/{p['pothole_id']}"
        if len(ring):
            io.rec.lines3d(entity, [np.column_stack([ring, np.full(len(ring), p["z"])])], colors=[rgb], radii=[0.01],
                           labels=[f"{p['pothole_id']} {1000 * p['max_depth_m']:.0f} mm"])
        io.rec.values(entity, {
            **{c: p[c] for c in ("max_depth_m", "mean_depth_m", "area_m2", "volume_m3", "diameter_m", "severity_fhwa",
                                 "severity_astm", "coverage", "density_ratio", "confidence", "n_points", "tile_id")},
            "views_agreeing": float(np.mean(views[own])) if views is not None and own.any() else float("nan"),
            "distress_id": d["distress_id"],
            "why_kept": f"{1000 * p['max_depth_m']:.0f} mm deep over {p['area_m2']:.2f} m2, {p['coverage']:.0%} covered, "
                        f"density {p['density_ratio']:.2f} of the road's; {d['reason']}"})
        io.rec.points(f"{entity}/points", pts.xyz[own], colors=[rgb], radii=[0.004])
        table.append({"id": p["pothole_id"], "depth_mm": round(1000 * p["max_depth_m"], 1), "area_m2": p["area_m2"],
                      "volume_l": round(1000 * p["volume_m3"], 2), "fhwa": p["severity_fhwa"],
                      "astm": p["severity_astm"], "coverage": p["coverage"], "confidence": p["confidence"],
                      "s_m": p["s_m"], "t_m": p["t_m"]})
    io.rec.table("potholes/table", table, title=f"{len(potholes)} potholes")
    for r in rows:
        if r["kind"] == "pothole":
            continue
        entity, ring3 = f"distresses/{r['kind']}/{r['distress_id']}", rings[r["distress_id"]]
        if len(ring3):
            io.rec.lines3d(entity, [np.vstack([ring3, ring3[:1]])], colors=[COLOURS[r["kind"]]], radii=[0.008],
                           labels=[f"{r['kind']} {r['distress_id']}"])
        io.rec.text(f"{entity}/why", f"{r['distress_id']} {r['reason']}")


STAGE = Stage(name="distresses", fn=distress_classify, params=DistressParams,
              inputs=("grid", "potholes", "transform", "cloud"), outputs=("potholes", "distresses", "cloud"),
              doc="Each depression or bump as a distress (pothole rut depression patch manhole water); potholes only.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
