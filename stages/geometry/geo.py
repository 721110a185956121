"""WGS 84 longitude/latitude of points in a cloud's coordinate reference system (pyproj), and polygons.

A cloud in the store is metric: `input_to_m` times the coordinates of its input file. When the
input named a projected CRS (a LAS WKT VLR or GeoTIFF keys, or `pointcloud_import.crs`), the
cloud's meta carries it as `crs` (storage/crs.py), and any point of the pipeline's input frame,
a pothole's centre or outline, maps to lon/lat through it.

A camera survey's cloud is in its own levelled metric frame; with GNSS, `scale` fits a 2-D
similarity from that frame to the UTM zone of the drive and stores it as meta `georef`
({"crs", "matrix" (3x3, local x y 1 -> easting northing 1), "rms_m", "n"}). `to_lonlat` takes
either, so every later stage and the export read one key set.
"""

from __future__ import annotations

import functools
import re

import numpy as np

from storage.crs import horizontal, parse_crs

WGS84 = "EPSG:4326"


@functools.lru_cache(maxsize=32)
def _to_wgs84(crs_text: str):
    import pyproj

    return pyproj.Transformer.from_crs(horizontal(parse_crs(crs_text)), WGS84, always_xy=True)


def lonlat(crs_text: str, x, y, input_to_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """WGS 84 longitude and latitude (degrees) of metric cloud coordinates x, y (`input_to_m` x CRS units)."""
    x = np.asarray(x, dtype=np.float64) / input_to_m
    y = np.asarray(y, dtype=np.float64) / input_to_m
    lon, lat = _to_wgs84(crs_text).transform(x, y)
    return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)


def utm_crs(lat: float, lon: float) -> str:
    """The WGS 84 / UTM zone holding (lat, lon), as an EPSG code."""
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    return f"EPSG:{(32600 if lat >= 0 else 32700) + zone}"


def fit_georef(xy: np.ndarray, lat: np.ndarray, lon: np.ndarray) -> dict:
    """2-D similarity from local metric x, y to the UTM zone of the fixes (least squares, Umeyama).

    The local frame is metric already, so the fitted scale is close to 1 (UTM's own scale factor,
    about 0.9996, and the drive's residual scale error); the residual RMS says how well the
    track and the fixes agree."""
    import pyproj

    from stages.geometry.transform import umeyama

    lat, lon = np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
    crs = utm_crs(float(np.median(lat)), float(np.median(lon)))
    east, north = pyproj.Transformer.from_crs(WGS84, crs, always_xy=True).transform(lon, lat)
    dst = np.column_stack([east, north])
    s, R, t = umeyama(np.asarray(xy, dtype=np.float64), dst)
    M = np.eye(3)
    M[:2, :2], M[:2, 2] = s * R, t
    resid = dst - (np.asarray(xy) @ M[:2, :2].T + M[:2, 2])
    return {"crs": crs, "matrix": M.tolist(), "scale": s, "rms_m": float(np.sqrt((resid ** 2).sum(1).mean())),
            "n": int(len(dst))}


def georeferenced(meta: dict) -> bool:
    return bool(meta.get("crs") or meta.get("georef"))


def to_lonlat(meta: dict, x, y) -> tuple[np.ndarray, np.ndarray]:
    """WGS 84 lon, lat of metric coordinates x, y of a cloud (or table) with this meta: through its
    CRS, or through its GNSS georeference; ValueError when it has neither."""
    if meta.get("crs"):
        return lonlat(meta["crs"], x, y, float(meta.get("input_to_m", 1.0)))
    ref = meta.get("georef")
    if not ref:
        raise ValueError("no CRS and no GNSS georeference")
    M = np.asarray(ref["matrix"], dtype=np.float64)
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return lonlat(ref["crs"], M[0, 0] * x + M[0, 1] * y + M[0, 2], M[1, 0] * x + M[1, 1] * y + M[1, 2])


_RING = re.compile(r"\(([^()]*)\)")


def polygon_rings(wkt: str | None) -> list[np.ndarray]:
    """The rings of a `POLYGON ((x y, ...), ...)` as (K, 2) arrays; [] for an empty or missing polygon."""
    if not wkt or "EMPTY" in wkt.upper():
        return []
    if not wkt.strip().upper().startswith("POLYGON"):
        raise ValueError(f"not a WKT polygon: {wkt[:40]!r}")
    rings = []
    for body in _RING.findall(wkt):
        pts = [tuple(float(v) for v in pair.split()[:2]) for pair in body.split(",") if pair.strip()]
        if len(pts) >= 3:
            rings.append(np.array(pts, dtype=np.float64))
    return rings


def signed_area(ring: np.ndarray) -> float:
    """Shoelace area: positive when the ring runs counterclockwise."""
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
