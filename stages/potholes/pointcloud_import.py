"""Import a LAS/LAZ/PLY/PCD cloud into the store as metric LAZ, keeping colours and extra dimensions.

The unit decision is made here, once, and written into the cloud's meta so every later stage
and report can say which unit was assumed and how to map results back to the input file.
Without a unit in the file or from the user, the unit is inferred from the point spacing and the
road's width (m, cm, mm or ft); when two units fit about equally well the import refuses and
asks for --units, because a wrong guess gives a silent wrong answer (0 potholes, or a failure
far downstream that does not mention units).
So is the coordinate reference system: the one the LAS/LAZ names (WKT VLR or GeoTIFF keys), or
`crs` given (an EPSG code or WKT: for PLY/PCD, or a LAS without one, or one that is wrong); it
goes into the meta as `crs` and from there onto every later cloud and the pothole table, whose
lat/lon it gives. A CRS in angles (lon/lat degrees) is refused: the pipeline measures in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from storage.crs import LINEAR_UNITS
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main

UNIT_TO_M = LINEAR_UNITS


@dataclass(frozen=True)
class ImportParams:
    units: str = "auto"  # auto (LAS header, else point spacing) | m | cm | mm | ft | us-ft
    nan_policy: str = "drop"  # drop: remove non-finite points and count them | refuse: fail
    min_points: int = 100
    crs: str = ""  # "" = the CRS the input file names, if any | EPSG:xxxx or WKT (overrides) | none


# What a road cloud looks like in metres: a width (second principal extent) around 8 m and a
# point spacing around 12 mm, each within a factor of 3 for one standard deviation; most
# clouds are in metres. Another unit must fit this much better to be chosen (CLEAR_RATIO), and
# no unit is taken whose fit is beyond about 4 standard deviations (MAX_SCORE).
_ROAD_WIDTH_M, _ROAD_SPACING_M, _SIGMA = 8.0, 0.012, math.log(3.0)
_PRIOR = {"m": 0.85, "cm": 0.05, "mm": 0.05, "ft": 0.05}
CLEAR_RATIO = 5.0
MAX_SCORE = 16.0


@dataclass(frozen=True)
class UnitGuess:
    """The inferred unit, how clearly it won, and the measurements it rests on (file units)."""

    best: str
    runner_up: str
    ratio: float  # posterior of the best over the runner-up
    score: float  # the best unit's squared distance from a typical road, in standard deviations
    spacing: float  # median nearest-neighbour spacing
    width: float  # second principal extent (2nd-98th percentile)
    length: float

    @property
    def units(self) -> str | None:
        """The best unit if it wins clearly and looks like a road at all, else None."""
        return self.best if self.score <= MAX_SCORE and self.ratio >= CLEAR_RATIO else None

    def describe(self, unit: str) -> str:
        f = UNIT_TO_M[unit]
        return f"as {unit}: {self.length * f:.3g} m long, {self.width * f:.3g} m wide, {self.spacing * f * 1000:.3g} mm spacing"


def cloud_shape(xyz: np.ndarray, sample: int = 4000, seed: int = 0) -> tuple[float, float, float]:
    """(median nearest-neighbour spacing, width, length) in the file's units; robust to outliers."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pts = xyz if len(xyz) <= 200_000 else xyz[rng.choice(len(xyz), 200_000, replace=False)]
    tree = cKDTree(pts)
    probe = pts[rng.choice(len(pts), min(sample, len(pts)), replace=False)]
    dist, _ = tree.query(probe, k=2)
    spacing = float(np.median(dist[:, 1]))
    centred = pts - np.median(pts, axis=0)
    _, _, vt = np.linalg.svd(centred[rng.choice(len(centred), min(20_000, len(centred)), replace=False)],
                             full_matrices=False)
    proj = centred @ vt.T
    extent = np.percentile(proj, 98, axis=0) - np.percentile(proj, 2, axis=0)
    return spacing, float(extent[1]), float(extent[0])


def guess_units(xyz: np.ndarray) -> UnitGuess:
    """The unit under which the cloud looks most like a road (width and point spacing)."""
    spacing, width, length = cloud_shape(xyz)

    def score(unit: str) -> float:
        f = UNIT_TO_M[unit]
        if not (spacing > 0 and width > 0):
            return math.inf
        return ((math.log(width * f / _ROAD_WIDTH_M) / _SIGMA) ** 2
                + (math.log(spacing * f / _ROAD_SPACING_M) / _SIGMA) ** 2)

    scores = {u: score(u) for u in _PRIOR}
    post = {u: _PRIOR[u] * math.exp(-0.5 * min(scores[u], 1400)) for u in _PRIOR}
    best, second = sorted(post, key=post.get, reverse=True)[:2]
    ratio = post[best] / post[second] if post[second] > 0 else math.inf
    return UnitGuess(best, second, ratio, scores[best], spacing, width, length)


def check_params(params: ImportParams) -> None:
    if params.units != "auto" and params.units not in UNIT_TO_M:
        raise StageError(f"unknown units {params.units!r}; use auto or one of {', '.join(UNIT_TO_M)}")
    if params.nan_policy not in ("drop", "refuse"):
        raise StageError(f"nan_policy must be drop or refuse, got {params.nan_policy!r}")


def finite_part(cloud: Cloud, params: ImportParams, name: str) -> tuple[Cloud, int]:
    """The points with finite coordinates and how many were not (refused with nan_policy=refuse)."""
    finite = np.isfinite(cloud.xyz).all(axis=1)
    n_bad = int(len(cloud) - finite.sum())
    if n_bad and params.nan_policy == "refuse":
        raise StageError(f"{name}: {n_bad} of {len(cloud)} points have NaN/inf coordinates (nan_policy=refuse)")
    return (cloud.subset(finite) if n_bad else cloud), n_bad


def check_count(n_usable: int, n_read: int, n_bad: int, params: ImportParams, name: str) -> None:
    if n_usable == 0:
        raise StageError(f"{name}: the cloud has no usable points ({n_read} read, {n_bad} non-finite)")
    if n_usable < params.min_points:
        raise StageError(f"{name}: only {n_usable} usable points; at least {params.min_points} needed")


def metric_meta(meta: dict, xyz: np.ndarray, params: ImportParams, name: str, io: StageIO) -> dict:
    """The meta of the metric cloud: the CRS and unit settled once (given, file header, or by the shape of
    `xyz`, the cloud or an even subsample of it), with how each was decided."""
    meta = dict(meta)
    crs_unit = _apply_crs(meta, params.crs, name)
    header_units = meta.get("units") if meta.get("units") in UNIT_TO_M else None
    if crs_unit and meta.get("crs_source") == "given":
        header_units = crs_unit
    guessed = guess_units(xyz)
    if params.units != "auto":
        units, how = params.units, "given"
        if guessed.units and guessed.units != units and UNIT_TO_M[guessed.units] != UNIT_TO_M[units]:
            io.warn(f"{name}: given as {units} but by its point spacing and width it looks like "
                    f"{_UNIT_NAMES.get(guessed.units, guessed.units)} ({guessed.describe(guessed.units)}); "
                    f"pass units={guessed.units} if so")
    elif header_units:
        units, how = header_units, "las_header"
    elif guessed.units is None:
        raise StageError(f"{name}: cannot tell the unit of its coordinates ({guessed.describe(guessed.best)}"
                         f"; {guessed.describe(guessed.runner_up)}); pass --units "
                         f"(-p pointcloud_import.units=...) with one of {', '.join(UNIT_TO_M)}")
    else:
        units, how = guessed.units, "point_spacing"
        if guessed.ratio < 50:
            io.warn(f"{name}: units inferred as {units} ({guessed.describe(units)}) but "
                    f"{guessed.runner_up} also fits ({guessed.describe(guessed.runner_up)}); pass --units if wrong")
    meta.update({"units": "m", "input_units": units, "units_source": how, "input_to_m": UNIT_TO_M[units],
                 "source_name": name})
    return meta


def import_metrics(io: StageIO, n_read: int, n_bad: int, n_points: int, meta: dict) -> None:
    io.metric("n_read", n_read)
    io.metric("n_nonfinite_dropped", n_bad)
    io.metric("n_points", n_points)
    io.metric("units_assumed", meta["input_units"])
    io.metric("units_source", meta["units_source"])
    io.metric("crs", _short(meta.get("crs")))
    io.metric("crs_source", meta.get("crs_source"))
    if n_bad:
        io.warn(f"{meta['source_name']}: dropped {n_bad} of {n_read} points with NaN/inf coordinates")


def import_cloud(io: StageIO, params: ImportParams) -> None:
    """Read, validate, convert to metres, and write the store's canonical LAZ."""
    check_params(params)
    source = io.input("source")
    cloud = read_cloud(source)
    n_read = len(cloud)
    cloud, n_bad = finite_part(cloud, params, source.name)
    check_count(len(cloud), n_read, n_bad, params, source.name)
    meta = metric_meta(cloud.meta, cloud.xyz, params, source.name, io)
    out = cloud.transformed(np.diag([meta["input_to_m"]] * 3 + [1.0]))  # length columns to metres with it
    out.meta = meta
    write_las(io.output("cloud", "cloud.laz", kind="pointcloud"), out)
    import_metrics(io, n_read, n_bad, len(out), meta)
    io.metric("extent_m", np.ptp(out.xyz, axis=0).round(3).tolist())
    io.rec.points("cloud/imported", out.xyz, colors=out.rgb)


_UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres", "ft": "feet"}


def _apply_crs(meta: dict, given: str, name: str) -> str | None:
    """Settle the cloud's CRS in `meta` (the given one wins over the file's); its linear unit, if known."""
    if given.strip().lower() == "none":
        meta.pop("crs", None)
        meta.pop("crs_source", None)
        return None
    if given.strip():
        from storage.crs import crs_string, parse_crs

        meta["crs"], meta["crs_source"] = crs_string(parse_crs(given.strip())), "given"
    if not meta.get("crs"):
        return None
    from storage.crs import linear_unit_to_m, parse_crs, unit_name

    crs = parse_crs(meta["crs"])
    if linear_unit_to_m(crs) is None:
        raise StageError(f"{name}: CRS {_short(meta['crs'])} is in degrees; reproject the cloud to a projected "
                         "(metric) CRS first, or give pointcloud_import.crs")
    return unit_name(crs)


def _short(crs: str | None) -> str | None:
    return crs if crs is None or len(crs) <= 40 else crs.split('"')[1] if '"' in crs else crs[:40]


STAGE = Stage(name="pointcloud_import", fn=import_cloud, params=ImportParams, inputs=("source",),
              outputs=("cloud",), doc="Import a LAS/LAZ/PLY/PCD point cloud as metric LAZ.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
