"""`roadhealth export`: the catalog's potholes for GIS tools, in WGS 84 longitude/latitude.

    roadhealth export --geojson potholes.geojson [--route R] [--since YYYY-MM-DD] [--store S]
    roadhealth export --csv potholes.csv --parquet potholes.parquet

GeoJSON (RFC 7946): a FeatureCollection, one Feature per pothole, its geometry the pothole's outline
as a lon/lat Polygon (exterior ring counterclockwise; a Point at its centre when it has no outline),
its properties the measurements (depth, area, volume, severities; whether it is under standing water, its
depth then a lower bound; the resolution it was measured at), track, route, survey and date.
CSV: one row per pothole with lat, lon and the outline as lon/lat WKT (`wkt`), as QGIS's delimited
text layer reads it. Parquet: the same rows as GeoParquet (a WKB `geometry` column, OGC:CRS84).
Each survey's map frame is the one its pothole table names: a CRS (from the input cloud, or --crs) or,
for a camera survey with GNSS, the fit of its track to the fixes (geo.to_lonlat); potholes of a
survey with neither have no map position: they stay out of the GeoJSON and have empty lat/lon in CSV
and Parquet, and the job says how many.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path

from flows.cli import store_option
from storage.errors import StageError

# the properties of a pothole, in this order, in every format
PROPERTIES = ("track_id", "route_id", "survey_id", "survey_date", "pothole_id", "lat", "lon", "max_depth_m",
              "mean_depth_m", "area_m2", "volume_m3", "diameter_m", "length_m", "width_m", "severity_fhwa",
              "severity_astm", "confidence", "n_points", "water_filled", "resolution_m",
              "depth_spread_m")
DIGITS = 8  # 1e-8 degrees: about a millimetre


def _since(text: str | None) -> dt.date | None:
    if text is None:
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise StageError(f"--since {text!r}: give a date as YYYY-MM-DD") from None


def pothole_features(store, route_id: str | None = None, since: dt.date | None = None) -> tuple[list[dict], int]:
    """(each current pothole as a record with `rings`, its outline in lon/lat (may be []), the number
    of potholes without a CRS)."""
    import numpy as np

    from stages.geometry.geo import georeferenced, polygon_rings, signed_area, to_lonlat
    from storage.tables import table_meta

    rows = store.catalog.pothole_export(route_id, since)
    metas: dict[str, dict] = {}
    out, no_crs = [], 0
    for r in rows:
        path = r.pop("artifact_path")
        if r["artifact_id"] not in metas:
            file = store.resolve(path) if path else None
            metas[r["artifact_id"]] = table_meta(file) if file is not None and file.exists() else {}
        meta = metas[r["artifact_id"]]
        r["rings"] = []
        if not georeferenced(meta):
            no_crs += 1
            r["lat"] = r["lon"] = None
        else:
            if r["lat"] is None:  # indexed before lat/lon were columns
                lon, lat = to_lonlat(meta, [r["x"]], [r["y"]])
                r["lat"], r["lon"] = float(lat[0]), float(lon[0])
            for k, ring in enumerate(polygon_rings(r["outline_wkt"])):
                lon, lat = to_lonlat(meta, ring[:, 0], ring[:, 1])
                ll = np.round(np.column_stack([lon, lat]), DIGITS)
                ll = ll[np.r_[True, np.any(ll[1:] != ll[:-1], axis=1)]]  # no repeated vertices
                if len(np.unique(ll, axis=0)) < 3:
                    continue
                if (signed_area(ll) < 0) == (k == 0):  # RFC 7946: exterior counterclockwise, holes clockwise
                    ll = ll[::-1]
                if not np.array_equal(ll[0], ll[-1]):
                    ll = np.vstack([ll, ll[:1]])
                r["rings"].append(ll.tolist())
        if isinstance(r["survey_date"], dt.date):
            r["survey_date"] = r["survey_date"].isoformat()
        out.append(r)
    return out, no_crs


def geometry(r: dict) -> dict | None:
    if r["rings"]:
        return {"type": "Polygon", "coordinates": r["rings"]}
    if r["lat"] is not None:
        return {"type": "Point", "coordinates": [round(r["lon"], DIGITS), round(r["lat"], DIGITS)]}
    return None


def write_geojson(path: Path, records: list[dict]) -> int:
    from storage.atomic import atomic_path

    features = [{"type": "Feature", "id": f"{r['survey_id']}:{r['pothole_id']}", "geometry": geometry(r),
                 "properties": {k: r[k] for k in PROPERTIES}}
                for r in records if r["lat"] is not None]
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"type": "FeatureCollection", "features": features}, allow_nan=False))
    return len(features)


def wkt(r: dict) -> str:
    g = geometry(r)
    if g is None:
        return ""
    if g["type"] == "Point":
        return "POINT ({} {})".format(*g["coordinates"])
    return "POLYGON (" + ", ".join("(" + ", ".join(f"{x} {y}" for x, y in ring) + ")" for ring in g["coordinates"]) + ")"


def write_csv(path: Path, records: list[dict]) -> int:
    import csv

    from storage.atomic import atomic_path

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*PROPERTIES, "wkt"])
        for r in records:
            w.writerow(["" if r[k] is None else r[k] for k in PROPERTIES] + [wkt(r)])
    return len(records)


def wkb(r: dict) -> bytes | None:
    """ISO WKB (little endian) of the record's geometry."""
    import struct

    g = geometry(r)
    if g is None:
        return None
    if g["type"] == "Point":
        return struct.pack("<BIdd", 1, 1, *g["coordinates"])
    out = [struct.pack("<BII", 1, 3, len(g["coordinates"]))]
    for ring in g["coordinates"]:
        out.append(struct.pack("<I", len(ring)))
        out.append(struct.pack(f"<{2 * len(ring)}d", *(v for xy in ring for v in xy)))
    return b"".join(out)


def write_parquet(path: Path, records: list[dict]) -> int:
    import pyarrow as pa

    from storage.tables import write_table

    types = {"n_points": pa.int64(), "lat": pa.float64(), "lon": pa.float64(), "water_filled": pa.bool_()}
    strings = {"track_id", "route_id", "survey_id", "survey_date", "pothole_id", "severity_fhwa", "severity_astm"}
    cols = {k: pa.array([r[k] for r in records], type=pa.string() if k in strings else types.get(k, pa.float64()))
            for k in PROPERTIES}
    cols["survey_date"] = pa.array([dt.date.fromisoformat(r["survey_date"]) if r["survey_date"] else None
                                    for r in records], type=pa.date32())
    cols["geometry"] = pa.array([wkb(r) for r in records], type=pa.binary())
    kinds = sorted({g["type"] for g in map(geometry, records) if g is not None})
    geo = {"version": "1.1.0", "primary_column": "geometry",
           "columns": {"geometry": {"encoding": "WKB", "geometry_types": kinds}}}  # no "crs": OGC:CRS84
    table = pa.table(cols).replace_schema_metadata({b"geo": json.dumps(geo).encode()})
    write_table(path, table, meta={"exported_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds")})
    return len(records)


def cmd_export(args) -> int:
    from storage.store import Store

    targets = [(fmt, path) for fmt, path in (("geojson", args.geojson), ("csv", args.csv), ("parquet", args.parquet))
               if path is not None]
    if not targets:
        raise StageError("export: give --geojson FILE, --csv FILE and/or --parquet FILE")
    since = _since(args.since)
    if not (Path(args.store) / "catalog.duckdb").exists():
        raise StageError(f"no catalog at {Path(args.store) / 'catalog.duckdb'}; run a flow with --store first")
    store = Store(args.store)
    records, no_crs = pothole_features(store, args.route, since)
    writers = {"geojson": write_geojson, "csv": write_csv, "parquet": write_parquet}
    for fmt, path in targets:
        n = writers[fmt](Path(path), records)
        print(f"{fmt}: {n} pothole(s) -> {path}")
    scope = f" of route {args.route}" if args.route else ""
    print(f"{len(records)} pothole(s){scope} in {len({r['survey_id'] for r in records})} survey(s)"
          + (f" since {since}" if since else ""))
    if no_crs:
        print(f"warning: {no_crs} pothole(s) of surveys without a CRS or GNSS have no lat/lon (give the drive's CRS: "
              "-p pointcloud_import.crs=EPSG:... or --crs, or a gnss.csv beside a video drive)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="potholes as GeoJSON / CSV / GeoParquet in lon/lat for GIS tools",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--geojson", type=Path, metavar="FILE", help="RFC 7946 GeoJSON FeatureCollection")
    p.add_argument("--csv", type=Path, metavar="FILE", help="CSV with lat, lon and a lon/lat WKT outline")
    p.add_argument("--parquet", type=Path, metavar="FILE", help="GeoParquet (WKB geometry, OGC:CRS84)")
    p.add_argument("--route", default=None, help="only this route's potholes")
    p.add_argument("--since", default=None, metavar="DATE", help="only surveys on or after DATE (YYYY-MM-DD)")
    store_option(p)
    p.set_defaults(func=cmd_export)
