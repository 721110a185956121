"""Pothole severity ratings shared by the synthetic truth and the measured potholes.

Two published schemes, so a measured pothole and its truth are rated by the same rule:

* FHWA, *Distress Identification Manual for the Long-Term Pavement Performance Program*
  (FHWA-HRT-13-092, 2014), asphalt distress 9 "Potholes": severity by maximum depth,
  low < 25 mm, moderate 25–50 mm, high > 50 mm.
* ASTM D6433 (*Standard Practice for Roads and Parking Lots Pavement Condition Index Surveys*),
  asphalt distress 13 "Potholes", levels of severity table (maximum depth x average diameter):

  ====================  =============  ==============  ==============
  max depth             100–200 mm     >200–450 mm     >450–750 mm
  ====================  =============  ==============  ==============
  13 to <= 25 mm        low            low             medium
  > 25 to <= 50 mm      low            medium          high
  > 50 mm               medium         medium          high
  ====================  =============  ==============  ==============

  "If the pothole is more than 750 mm in diameter, the area should be determined in square
  meters and divided by 0.5 m² to find the equivalent number of holes. If the depth is 25 mm or
  less, the holes are considered medium severity. If the depth is more than 25 mm, they are
  considered high severity."  Holes shallower than 13 mm or narrower than 100 mm are outside
  the table: they are rated "none" here (not a counted pothole).
"""

from __future__ import annotations

import math

FHWA_LEVELS = ("low", "moderate", "high")
ASTM_LEVELS = ("none", "low", "medium", "high")
ASTM_MIN_DEPTH_M = 0.013
ASTM_MIN_DIAMETER_M = 0.100
ASTM_LARGE_DIAMETER_M = 0.750
ASTM_UNIT_AREA_M2 = 0.5

# rows: depth class (<=25, <=50, >50 mm); columns: diameter class (<=200, <=450, <=750 mm)
_ASTM_TABLE = (
    ("low", "low", "medium"),
    ("low", "medium", "high"),
    ("medium", "medium", "high"),
)


def _check(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
    return value


def severity_fhwa(max_depth_m: float) -> str:
    """FHWA LTPP pothole severity from the maximum depth (m): low < 25 mm <= moderate <= 50 mm < high."""
    d = _check("max_depth_m", max_depth_m)
    if d < 0.025:
        return "low"
    if d <= 0.050:
        return "moderate"
    return "high"


def severity_astm(max_depth_m: float, diameter_m: float) -> str:
    """ASTM D6433 pothole severity from maximum depth and average diameter (both m); see module doc."""
    d = _check("max_depth_m", max_depth_m)
    dia = _check("diameter_m", diameter_m)
    if d < ASTM_MIN_DEPTH_M or dia < ASTM_MIN_DIAMETER_M:
        return "none"
    if dia > ASTM_LARGE_DIAMETER_M:
        return "medium" if d <= 0.025 else "high"
    row = 0 if d <= 0.025 else (1 if d <= 0.050 else 2)
    col = 0 if dia <= 0.200 else (1 if dia <= 0.450 else 2)
    return _ASTM_TABLE[row][col]


def astm_equivalent_count(area_m2: float, diameter_m: float) -> float:
    """How many potholes ASTM D6433 counts for one hole: area / 0.5 m² above 750 mm diameter, else 1."""
    area = _check("area_m2", area_m2)
    if _check("diameter_m", diameter_m) > ASTM_LARGE_DIAMETER_M:
        return area / ASTM_UNIT_AREA_M2
    return 1.0
