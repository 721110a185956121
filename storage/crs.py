"""Coordinate reference systems of clouds: parse one, name it, and its linear unit (pyproj, loaded on use).

A stored cloud names its CRS in its meta as `crs`: an authority code such as "EPSG:32633" when the
CRS is exactly one, else WKT2, so the name is short when it can be and faithful always.
"""

from __future__ import annotations

import functools

from storage.errors import StageError

# the linear units the store knows, in metres per unit
LINEAR_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "ft": 0.3048, "us-ft": 1200.0 / 3937.0}


@functools.lru_cache(maxsize=32)
def parse_crs(text: str):
    """A pyproj CRS from an EPSG code, WKT, PROJ string or authority name; a one-line error otherwise."""
    import pyproj

    try:
        return pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError:
        shown = text if len(text) < 60 else text[:57] + "..."
        raise StageError(f"unknown CRS {shown!r}; give e.g. EPSG:32633, or a WKT string") from None


def crs_string(crs) -> str:
    """The shortest faithful name of a CRS: its authority code when it matches one exactly, else WKT2."""
    found = crs.to_authority(min_confidence=100)
    if found is not None:
        return f"{found[0]}:{found[1]}"
    return crs.to_wkt()


def horizontal(crs):
    """The horizontal part of a compound (horizontal + vertical) CRS; the CRS itself otherwise."""
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_projected or sub.is_geographic:
                return sub
    return crs


def linear_unit_to_m(crs) -> float | None:
    """Metres per unit of the CRS's first axis; None when the axes are angles (a geographic CRS)."""
    crs = horizontal(crs)
    if crs.is_geographic:
        return None
    factor = crs.axis_info[0].unit_conversion_factor if crs.axis_info else None
    return float(factor) if factor else None


def unit_name(crs) -> str | None:
    """The CRS's linear unit as one of LINEAR_UNITS, None for angles or a unit we do not know."""
    factor = linear_unit_to_m(crs)
    return next((name for name, f in LINEAR_UNITS.items() if factor and abs(f - factor) < 1e-9), None)
