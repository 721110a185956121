"""Import a LAS/LAZ/PLY/PCD cloud into the store as metric LAZ, keeping colours and extra dimensions.

The unit decision is made here, once, and written into the cloud's meta so every later stage
and report can say which unit was assumed and how to map results back to the input file.
So is the coordinate reference system: the one the LAS/LAZ names (WKT VLR or GeoTIFF keys), or
`crs` given (an EPSG code or WKT: for PLY/PCD, or a LAS without one, or one that is wrong); it
goes into the meta as `crs` and from there onto every later cloud and the pothole table, whose
lat/lon it gives. A CRS in angles (lon/lat degrees) is refused: the pipeline measures in metres.
"""

from __future__ import annotations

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


def guess_units(xyz: np.ndarray, sample: int = 4000, seed: int = 0) -> str:
    """Guess metres vs millimetres from the median nearest-neighbour spacing.

    Road clouds from photogrammetry or LiDAR have point spacing of millimetres to a few
    centimetres; a spacing of 0.5 to 500 units is only plausible if the unit is the millimetre.
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pts = xyz if len(xyz) <= 200_000 else xyz[rng.choice(len(xyz), 200_000, replace=False)]
    tree = cKDTree(pts)
    probe = pts[rng.choice(len(pts), min(sample, len(pts)), replace=False)]
    dist, _ = tree.query(probe, k=2)
    spacing = float(np.median(dist[:, 1]))
    return "mm" if 0.5 <= spacing <= 500.0 else "m"


def import_cloud(io: StageIO, params: ImportParams) -> None:
    """Read, validate, convert to metres, and write the store's canonical LAZ."""
    if params.units != "auto" and params.units not in UNIT_TO_M:
        raise StageError(f"unknown units {params.units!r}; use auto or one of {', '.join(UNIT_TO_M)}")
    if params.nan_policy not in ("drop", "refuse"):
        raise StageError(f"nan_policy must be drop or refuse, got {params.nan_policy!r}")
    source = io.input("source")
    cloud = read_cloud(source)
    crs_unit = _apply_crs(cloud.meta, params.crs, source.name)
    n_read = len(cloud)
    finite = np.isfinite(cloud.xyz).all(axis=1)
    n_bad = int(n_read - finite.sum())
    if n_bad and params.nan_policy == "refuse":
        raise StageError(f"{source.name}: {n_bad} of {n_read} points have NaN/inf coordinates (nan_policy=refuse)")
    if n_bad:
        cloud = cloud.subset(finite)
        io.warn(f"{source.name}: dropped {n_bad} of {n_read} points with NaN/inf coordinates")
    if len(cloud) == 0:
        raise StageError(f"{source.name}: the cloud has no usable points ({n_read} read, {n_bad} non-finite)")
    if len(cloud) < params.min_points:
        raise StageError(f"{source.name}: only {len(cloud)} usable points; at least {params.min_points} needed")

    header_units = cloud.meta.get("units") if cloud.meta.get("units") in UNIT_TO_M else None
    if crs_unit and cloud.meta.get("crs_source") == "given":
        header_units = crs_unit
    guessed = guess_units(cloud.xyz)
    if params.units != "auto":
        units, how = params.units, "given"
        if units == "m" and guessed == "mm":
            io.warn(f"{source.name}: given as metres but its point spacing looks like millimetres; "
                    "pass units=mm if so")
    elif header_units:
        units, how = header_units, "las_header"
    else:
        units, how = guessed, "point_spacing"
    factor = UNIT_TO_M[units]
    meta = dict(cloud.meta)
    meta.update({"units": "m", "input_units": units, "units_source": how, "input_to_m": factor,
                 "source_name": source.name})
    out = Cloud(xyz=cloud.xyz * factor, rgb=cloud.rgb, extra=cloud.extra, meta=meta)
    write_las(io.output("cloud", "cloud.laz", kind="pointcloud"), out)
    io.metric("n_read", n_read)
    io.metric("n_nonfinite_dropped", n_bad)
    io.metric("n_points", len(out))
    io.metric("units_assumed", units)
    io.metric("units_source", how)
    io.metric("extent_m", np.ptp(out.xyz, axis=0).round(3).tolist())
    io.metric("crs", _short(meta.get("crs")))
    io.metric("crs_source", meta.get("crs_source"))
    io.rec.points("cloud/imported", out.xyz, colors=out.rgb)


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
