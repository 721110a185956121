"""Drive folders: what one survey drive hands roadhealth, and the one reader of them.

A drive folder holds a `drive.json` and the drive's data:

    drive.json    metadata (below); optional for `roadhealth survey`, required by `roadhealth nightly`
    video.mp4     the camera video, or
    drive.mcap    JPEG frames (foxglove CompressedImage) with LocationFix GNSS, or
    frames/       one image per frame (png, jpg, ...), in name order
    gnss.csv      optional GNSS fixes of the camera: columns t_s, lat, lon, alt (alt may be empty)
                  t_s is seconds from the start of the video, lat/lon in degrees, alt in metres
    <cloud file>  a cloud drive instead names a point cloud reconstructed elsewhere ("cloud")

drive.json keys (all optional unless said; a key set to null counts as absent):

    survey_id         string   the survey's id (letters, digits, '.', '_', '-'); required by nightly;
                               `roadhealth survey` falls back to --survey or the folder name
    route_id          string   the route driven; surveys of one route are compared with each other
    survey_date       string   YYYY-MM-DD, the day of the drive; orders the surveys of a route
    camera_height_m   number   camera height above the road, metres; fixes the reconstruction's scale
    camera_pitch_deg  number   mounting pitch of the camera, degrees; negative looks down (-15: the
                               optical axis 15 degrees below the horizon); with GNSS and intrinsics
                               it gives SfM its initial poses
    intrinsics        object   pinhole camera in pixels: fx, fy, cx, cy (COLMAP convention, pixel (0,0)
                               covers [0,1]x[0,1]), optionally width, height; held fixed by SfM
    source            string   which camera source in the folder to read (video.mp4, drive.mcap or
                               frames); default: the first of those present
    gnss              string   GNSS file in the folder (default gnss.csv)
    cloud             string   point-cloud file in the folder (LAS/LAZ/PLY/PCD): a cloud drive, whose
                               job imports the cloud and finds potholes instead of reconstructing
    units             string   units of the cloud: auto (default) | m | cm | mm | ft | us-ft
    crs               string   coordinate reference system of the cloud (EPSG:32633, WKT); default:
                               what the LAS/LAZ names; gives the potholes' lat/lon
    stereo_baseline_m number   calibrated stereo baseline, metres (scale by stereo_baseline)
    stereo_pairs      array    [left, right] input frame index pairs for that baseline
    fps               number   frame rate of the video

Other keys (synthetic drives add mcap, gnss_origin, truth, scene) are kept in `Drive.meta`
as they are. The whole of drive.json travels with the ingested frames, so later stages read
the same values.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from storage.atomic import sha256_path
from storage.stage import StageError

DRIVE_JSON = "drive.json"
GNSS_CSV = "gnss.csv"

_STRINGS = ("survey_id", "route_id", "survey_date", "source", "gnss", "cloud", "units", "crs")
_UNITS = ("auto", "m", "cm", "mm", "ft", "us-ft")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_NUMBERS = ("camera_height_m", "camera_pitch_deg", "stereo_baseline_m", "fps")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm", ".ts")
DRIVE_SOURCES = ("video.mp4", "drive.mcap", "frames")
# The keys that become columns of the catalog's survey row.
SURVEY_KEYS = ("route_id", "survey_date", "camera_height_m")


@dataclass(frozen=True)
class Drive:
    """One drive: its folder, what was given (the folder, or a video/MCAP/frames path in it), drive.json."""

    folder: Path
    path: Path
    meta: dict[str, Any] = field(default_factory=dict)  # drive.json as written; {} when there is none

    def _get(self, key: str) -> Any:
        return self.meta.get(key)

    @property
    def survey_id(self) -> str | None:
        return self._get("survey_id")

    @property
    def route_id(self) -> str | None:
        return self._get("route_id")

    @property
    def survey_date(self) -> dt.date | None:
        value = self._get("survey_date")
        return dt.date.fromisoformat(value) if value else None

    @property
    def camera_height_m(self) -> float | None:
        value = self._get("camera_height_m")
        return None if value is None else float(value)

    @property
    def camera_pitch_deg(self) -> float | None:
        value = self._get("camera_pitch_deg")
        return None if value is None else float(value)

    @property
    def intrinsics(self) -> dict[str, float] | None:
        return self._get("intrinsics")

    @property
    def source(self) -> str | None:
        return self._get("source")

    @property
    def cloud(self) -> Path | None:
        """The cloud file of a cloud drive (in the folder), None for a camera drive."""
        value = self._get("cloud")
        return self.folder / value if value else None

    @property
    def units(self) -> str:
        return self._get("units") or "auto"

    @property
    def crs(self) -> str:
        """The cloud's CRS as drive.json gives it, "" for the one its file names (if any)."""
        return self._get("crs") or ""

    @property
    def stereo_baseline_m(self) -> float | None:
        value = self._get("stereo_baseline_m")
        return None if value is None else float(value)

    @property
    def stereo_pairs(self) -> tuple[tuple[int, int], ...]:
        return tuple(tuple(p) for p in self._get("stereo_pairs") or ())

    @property
    def gnss_csv(self) -> Path | None:
        """The GNSS file (drive.json "gnss", default gnss.csv) when it exists."""
        path = self.folder / (self._get("gnss") or GNSS_CSV)
        return path if path.exists() else None

    def camera_source(self, prefer: str = "") -> tuple[str, Path]:
        """(kind, path) of the camera source: video | mcap | frames (a folder of images).

        The path given, if it is a file; else `prefer`, drive.json's `source` or the first of
        DRIVE_SOURCES in the folder; else (no drive.json) the images in it, or its first video/MCAP.
        """
        path = self.path
        if not path.exists():
            raise StageError(f"{path}: no such file or folder")
        if path.is_file():
            return _source_kind(path), path
        candidates = [prefer] if prefer else [self.source] if self.source else list(DRIVE_SOURCES)
        for name in candidates:
            if (path / name).exists():
                return _source_kind(path / name), path / name
        if self.meta or prefer:
            raise StageError(f"{path}: drive folder has none of {', '.join(candidates)}")
        if any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            return "frames", path
        for p in sorted(path.iterdir()):
            if p.suffix.lower() in VIDEO_SUFFIXES + (".mcap",):
                return _source_kind(p), p
        raise StageError(f"{path}: no video, MCAP or image frames in this folder")

    def survey_meta(self) -> dict[str, Any]:
        """The survey row's values (`Session.open(survey_meta=...)`): route, date, camera height, and
        the source: a cloud drive's cloud, or a camera drive's video, MCAP or frame folder with the
        content hash of its bytes (a frame folder: its sorted names and files), so another drive
        claiming the survey's id is told apart from this one."""
        out = {k: self.meta[k] for k in SURVEY_KEYS if k in self.meta}
        if self.cloud is not None:
            out["source_path"] = str(self.cloud)
            return out
        with contextlib.suppress(StageError):  # no camera source: ingest says so, in its words
            _, source = self.camera_source()
            out["source_path"], out["source_sha256"] = str(source), sha256_path(source)
        return out


def _source_kind(path: Path) -> str:
    return "frames" if path.is_dir() else "mcap" if path.suffix.lower() == ".mcap" else "video"


def read_drive(path: str | Path, require_json: bool = False) -> Drive:
    """The drive at `path`: a drive folder, or a video/MCAP/frames path whose folder holds drive.json.

    Without a drive.json the drive has empty metadata, unless `require_json` (then it, and its
    survey_id, are required). Bad JSON or a key of the wrong type is a one-line StageError.
    """
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    json_path = folder / DRIVE_JSON
    if not json_path.exists():
        if require_json:
            raise StageError(f"{json_path}: no drive.json")
        return Drive(folder, path, {})
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise StageError(f"{json_path}: not valid JSON ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StageError(f"{json_path}: unreadable drive.json ({exc})") from None
    if not isinstance(meta, dict):
        raise StageError(f"{json_path}: drive.json must be a JSON object, got {type(meta).__name__}")
    _validate(json_path, meta)
    if require_json and not meta.get("survey_id"):
        raise StageError(f"{json_path}: drive.json needs at least a survey_id")
    return Drive(folder, path, meta)


def _validate(json_path: Path, meta: dict) -> None:
    def bad(key: str, want: str) -> StageError:
        return StageError(f"{json_path}: {key} must be {want}, got {meta[key]!r}")

    for key in _STRINGS:
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise bad(key, "a string")
    for key in _NUMBERS:
        value = meta.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise bad(key, "a number")
    if meta.get("survey_date"):
        try:
            dt.date.fromisoformat(meta["survey_date"])
        except ValueError:
            raise bad("survey_date", "a date YYYY-MM-DD") from None
        if len(meta["survey_date"]) != 10:
            raise bad("survey_date", "a date YYYY-MM-DD")
    if meta.get("survey_id") is not None and not _SAFE_ID.match(meta["survey_id"]):
        raise bad("survey_id", "letters, digits, '.', '_' or '-' (max 128, starting with a letter or digit)")
    if meta.get("units") is not None and meta["units"] not in _UNITS:
        raise bad("units", "one of " + " | ".join(_UNITS))
    if meta.get("cloud"):
        cloud = json_path.parent / meta["cloud"]
        if not cloud.is_file():
            raise bad("cloud", "a point-cloud file in the drive folder" + (" (that is a folder)" if cloud.is_dir()
                                                                            else " (no such file)"))
    intr = meta.get("intrinsics")
    if intr is not None:
        if not isinstance(intr, dict) or any(isinstance(v, bool) or not isinstance(v, int | float)
                                             for v in intr.values()):
            raise bad("intrinsics", "an object of numbers (fx, fy, cx, cy)")
    pairs = meta.get("stereo_pairs")
    if pairs is not None and not (isinstance(pairs, list) and all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(i, int) and not isinstance(i, bool) for i in p)
            for p in pairs)):
        raise bad("stereo_pairs", "a list of [left, right] frame indices")


def read_gnss_csv(path: str | Path) -> list[tuple[float, float, float, float]]:
    """(t_s, lat, lon, alt) rows of a gnss.csv; a missing or empty alt is 0."""
    path = Path(path)
    with open(path, newline="") as f:
        try:
            return [(float(r["t_s"]), float(r["lat"]), float(r["lon"]), float(r.get("alt") or 0.0))
                    for r in csv.DictReader(f)]
        except (KeyError, ValueError, TypeError) as exc:
            raise StageError(f"{path}: needs numeric columns t_s, lat, lon ({exc})") from None
