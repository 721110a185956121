"""WGS 84 longitude/latitude of points in a cloud's coordinate reference system (pyproj), and polygons.

A cloud in the store is metric: `input_to_m` times the coordinates of its input file. When the
input named a projected CRS (a LAS WKT VLR or GeoTIFF keys, or `pointcloud_import.crs`), the
cloud's meta carries it as `crs` (storage/crs.py), and any point of the pipeline's input frame,
a pothole's centre or outline, maps to lon/lat through it.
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
