"""Point cloud I/O: LAS/LAZ (laspy + lazrs) as the store's format, PLY/PCD through open3d for imports.

A `Cloud` is plain numpy arrays plus a small JSON `meta` dict (units, frame, transforms) that
travels inside the LAS file as a VLR, so a stored cloud says what frame and unit it is in.

Map coordinates: reading a LAS/LAZ puts the CRS its WKT VLR or GeoTIFF keys name into
`meta["crs"]` (an authority code such as "EPSG:32633", else WKT2) with `meta["crs_source"]`.
Writing a cloud whose meta has a `crs` and whose coordinates are in that CRS's units
(`input_to_m` is 1 or absent) adds the OGC WKT VLR, so GIS tools place the stored clouds.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.atomic import atomic_path

META_USER_ID = "roadhealth"
META_RECORD_ID = 1
SUPPORTED = (".las", ".laz", ".ply", ".pcd")


class CloudError(ValueError):
    """A point cloud file that cannot be used; the message is one line for the user."""


@dataclass
class Cloud:
    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray | None = None  # (N, 3) uint8
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # per-point scalar columns
    meta: dict = field(default_factory=dict)  # units, frame, transforms, provenance notes

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        n = len(self.xyz)
        if self.rgb is not None:
            self.rgb = np.asarray(self.rgb).reshape(-1, 3)
            if self.rgb.dtype != np.uint8:
                self.rgb = np.clip(self.rgb, 0, 255).astype(np.uint8)
            if len(self.rgb) != n:
                raise CloudError(f"rgb has {len(self.rgb)} rows for {n} points")
        for name, col in list(self.extra.items()):
            col = np.asarray(col).reshape(-1)
            if len(col) != n:
                raise CloudError(f"extra column {name!r} has {len(col)} rows for {n} points")
            self.extra[name] = col

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, mask_or_index: np.ndarray) -> Cloud:
        return Cloud(
            xyz=self.xyz[mask_or_index],
            rgb=None if self.rgb is None else self.rgb[mask_or_index],
            extra={k: v[mask_or_index] for k, v in self.extra.items()},
            meta=dict(self.meta),
        )

    def transformed(self, T: np.ndarray) -> Cloud:
        """The cloud moved by a 4x4 similarity, its length columns (meta `length_columns`: a dense point's
        footprint) scaled with the coordinates."""
        s = float(np.cbrt(abs(np.linalg.det(T[:3, :3]))))
        lengths = set(self.meta.get("length_columns", []))
        return Cloud(xyz=self.xyz @ T[:3, :3].T + T[:3, 3], rgb=self.rgb,  # the other columns are shared, not copied
                     extra={k: (v * s).astype(v.dtype) if k in lengths else v for k, v in self.extra.items()},
                     meta=dict(self.meta))


def _las_scale(xyz: np.ndarray) -> float:
    """Finest power-of-ten scale that keeps int32 coordinates in range: 0.1 mm or finer for a metric cloud under
    200 km, coarser only for a wider one (an SfM cloud with a point triangulated from near-parallel rays)."""
    if len(xyz) == 0:
        return 1e-4
    extent = float(np.max(xyz.max(axis=0) - np.floor(xyz.min(axis=0)))) if len(xyz) > 1 else 1.0  # from the offset
    needed = max(extent, 1e-6) / 2.0e9
    return 10.0 ** math.ceil(math.log10(needed))


def _las_header(meta: dict, has_rgb: bool, extra: dict[str, np.dtype], scale: float, offsets: np.ndarray):
    """The LAS 1.4 header of a stored cloud: format 7 with colour (6 without), extra dims, CRS and meta VLRs."""
    import laspy

    header = laspy.LasHeader(point_format=7 if has_rgb else 6, version="1.4")
    header.scales = np.array([scale] * 3)
    header.offsets = np.asarray(offsets, dtype=np.float64)
    for name, dtype in extra.items():
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.dtype(dtype if dtype != np.bool_ else np.uint8)))
    _add_crs(header, meta)
    header.vlrs.append(
        laspy.VLR(
            user_id=META_USER_ID,
            record_id=META_RECORD_ID,
            description="roadhealth meta (json)",
            record_data=json.dumps(meta, sort_keys=True, default=_json_default).encode(),
        )
    )
    return header


def _fill(points, cloud: Cloud) -> None:
    """Set a laspy point record's coordinates, colour and extra dims from `cloud`."""
    points.x, points.y, points.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    if cloud.rgb is not None:
        rgb16 = cloud.rgb.astype(np.uint16) * 257
        points.red, points.green, points.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    for name, col in cloud.extra.items():
        points[name] = col.astype(np.uint8) if col.dtype == np.bool_ else col


def write_las(path: str | os.PathLike, cloud: Cloud) -> Path:
    """Write LAS or LAZ (by suffix) atomically, keeping rgb, extra columns and meta."""
    import laspy

    path = Path(path)
    if not np.isfinite(cloud.xyz).all():
        raise CloudError(f"{path.name}: LAS cannot hold NaN/inf coordinates; drop them first")
    header = _las_header(cloud.meta, cloud.rgb is not None, {k: v.dtype for k, v in cloud.extra.items()},
                         _las_scale(cloud.xyz), np.floor(cloud.xyz.min(axis=0)) if len(cloud) else np.zeros(3))
    las = laspy.LasData(header)
    _fill(las, cloud)
    with atomic_path(path) as tmp:
        compressed = path.suffix.lower() == ".laz"
        with open(tmp, "wb") as f:
            las.write(f, do_compress=compressed, laz_backend=laspy.LazBackend.Lazrs if compressed else None)
    return path


class LasAppender:
    """A LAS/LAZ written piece by piece (`append(cloud)`), so a cloud of any length is written in bounded
    memory; the file appears at its path only on `close()` (atomic), never half-written.

    The header is fixed at open: `lo` and `hi` (metres) bound every point that will be appended (they
    give the offsets and the finest int32-safe scale), `like` is a piece with the columns all pieces have.
    """

    def __init__(self, path: str | os.PathLike, like: Cloud, lo: np.ndarray, hi: np.ndarray):
        import laspy

        self.path = Path(path)
        self.n = 0
        self._columns = (like.rgb is not None, {k: v.dtype for k, v in like.extra.items()})
        self._header = _las_header(like.meta, like.rgb is not None, self._columns[1],
                                   _las_scale(np.vstack([lo, hi])), np.floor(lo))
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        compressed = self.path.suffix.lower() == ".laz"
        self._writer = laspy.open(self._tmp, mode="w", header=self._header, do_compress=compressed,
                                  laz_backend=laspy.LazBackend.Lazrs if compressed else None)

    def append(self, cloud: Cloud) -> None:
        import laspy

        if len(cloud) == 0:
            return
        if (cloud.rgb is not None, {k: v.dtype for k, v in cloud.extra.items()}) != self._columns:
            raise CloudError(f"{self.path.name}: a piece with other columns than the first")
        if not np.isfinite(cloud.xyz).all():
            raise CloudError(f"{self.path.name}: LAS cannot hold NaN/inf coordinates; drop them first")
        points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=self._header)
        _fill(points, cloud)
        self._writer.write_points(points)
        self.n += len(cloud)

    def close(self, ok: bool = True) -> None:
        """Finish the file and move it into place (`ok`), or drop it."""
        self._writer.close()
        if ok:
            self._atomic.__exit__(None, None, None)
        else:
            self._atomic.__exit__(CloudError, CloudError("aborted"), None)


def _add_crs(header, meta: dict) -> None:
    """The OGC WKT VLR of meta's CRS, when the coordinates are in its units (not rescaled on import)."""
    if not meta.get("crs") or abs(float(meta.get("input_to_m", 1.0)) - 1.0) > 1e-12:
        return
    from storage.crs import parse_crs

    header.add_crs(parse_crs(meta["crs"]))


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _read_las(path: Path) -> Cloud:
    import laspy

    _check_las_size(path)
    try:
        las = laspy.read(path)
    except Exception as exc:  # laspy raises many types for truncated/garbage files
        raise _unreadable(path, exc) from None
    # A file cut on a point-record boundary reads without error as a part of the cloud: refuse it,
    # since half a road would become the survey's result and its potholes would look repaired.
    if len(las.points) != las.header.point_count:
        raise CloudError(f"{path}: truncated: the header promises {las.header.point_count} points, the file holds "
                         f"{len(las.points)}; copy it again")
    return _cloud_of(las, las.header, _las_meta(las.header))


def _unreadable(path: Path, exc: Exception) -> CloudError:
    hint = " (truncated?)" if "fill whole buffer" in str(exc) or "multiple of element size" in str(exc) else ""
    return CloudError(f"{path}: not a readable LAS/LAZ file{hint} ({type(exc).__name__}: "
                      f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''})")


def _cloud_of(points, header, meta: dict) -> Cloud:
    """A Cloud of laspy points (a whole file's or one chunk's): coordinates, 8-bit colour, extra dims."""
    xyz = np.column_stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)]).astype(np.float64)
    dims = set(header.point_format.dimension_names)
    rgb = None
    if {"red", "green", "blue"} <= dims:
        rgb16 = np.column_stack([np.asarray(points[c]) for c in ("red", "green", "blue")])
        if len(rgb16) and rgb16.max() > 255:
            rgb16 = rgb16 // 257
        rgb = rgb16.astype(np.uint8)
    extra = {name: np.asarray(points[name]) for name in header.point_format.extra_dimension_names}
    return Cloud(xyz=xyz, rgb=rgb, extra=extra, meta=dict(meta))


def _las_meta(header) -> dict:
    """Our meta VLR, completed with the CRS and unit the header names."""
    meta: dict = {}
    for vlr in header.vlrs:
        if vlr.user_id == META_USER_ID and vlr.record_id == META_RECORD_ID:
            meta = json.loads(bytes(vlr.record_data).decode() or "{}")
    crs, source = las_crs(header) if not {"crs", "units"} <= meta.keys() else (None, None)
    if crs is not None and "crs" not in meta:
        from storage.crs import crs_string

        meta["crs"], meta["crs_source"] = crs_string(crs), source
    if "units" not in meta:
        unit = _las_crs_units(crs)
        if unit:
            meta["units"] = unit
            meta["units_source"] = "las_crs"
    return meta


class LasChunks:
    """A LAS/LAZ read as a stream of Clouds of at most `points` points each (laspy's chunk iterator), so
    a cloud of any length is read in bounded memory; `len()`, `meta`, `lo` and `hi` come from the header.
    Each pass over it (`for piece in chunks`) reads the file again; a short file fails as `read_cloud` would."""

    def __init__(self, path: str | os.PathLike, points: int = 1_000_000):
        import laspy

        self.path = Path(path)
        if self.path.suffix.lower() not in (".las", ".laz"):
            raise CloudError(f"{self.path}: only LAS/LAZ can be streamed; convert {self.path.suffix} to LAZ first")
        if not self.path.is_file():
            raise CloudError(f"{self.path}: no such file")
        _check_las_size(self.path)
        self.points = points
        with laspy.open(self.path) as reader:
            self.header = reader.header
        self.meta = _las_meta(self.header)
        self.lo, self.hi = np.asarray(self.header.mins, dtype=np.float64), np.asarray(self.header.maxs, dtype=np.float64)

    def __len__(self) -> int:
        return int(self.header.point_count)

    def __iter__(self):
        import laspy

        n = 0
        try:
            with laspy.open(self.path) as reader:
                for points in reader.chunk_iterator(self.points):
                    n += len(points)
                    yield _cloud_of(points, self.header, self.meta)
        except CloudError:
            raise
        except Exception as exc:
            raise _unreadable(self.path, exc) from None
        if n != len(self):
            raise CloudError(f"{self.path}: truncated: the header promises {len(self)} points, the file holds {n}; "
                             "copy it again")


def las_header_problem(path: Path) -> str | None:
    """What is wrong with a LAS header's layout, read raw: laspy would loop over a corrupt VLR count
    for minutes and gigabytes before failing."""
    import struct

    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(104)
    if len(head) < 104 or head[:4] != b"LASF":
        return "truncated header or no LASF signature"
    header_size, offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    if not (227 <= header_size <= offset <= size) or n_vlrs * 54 > offset - header_size:
        return f"corrupt header: {n_vlrs} VLRs, points at byte {offset} of {size}"
    return None


def _check_las_size(path: Path) -> None:
    """Refuse a header whose point count the file cannot hold before reading allocates for it (a
    corrupt count would ask for any amount of memory; a short LAS is a truncated copy)."""
    import laspy

    problem = las_header_problem(path)
    if problem:
        raise CloudError(f"{path}: not a readable LAS/LAZ file ({problem})")
    try:
        with laspy.open(path) as reader:
            header = reader.header
    except Exception as exc:
        raise CloudError(f"{path}: not a readable LAS/LAZ file (bad header: {type(exc).__name__})") from None
    n, record = int(header.point_count), int(header.point_format.size)
    room = path.stat().st_size - int(header.offset_to_point_data)
    if not header.are_points_compressed and n * record > room:
        raise CloudError(f"{path}: truncated: the header promises {n} points, the file holds {max(room, 0) // record}; "
                         "copy it again")
    # LAZ of real scans is 5-15x smaller than LAS; a regular synthetic grid of one colour reaches ~800x
    if header.are_points_compressed and n * record > 4000 * max(room, 1):
        raise CloudError(f"{path}: corrupt LAZ header: {n} points cannot fit in {room} bytes")


def las_crs(header) -> tuple[object | None, str | None]:
    """The pyproj CRS a LAS header names (its WKT VLR first, else its GeoTIFF keys) and which it was."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    vlrs = [*header.vlrs, *(header.evlrs or [])]
    for kind, source in ((WktCoordinateSystemVlr, "las_wkt"), (GeoKeyDirectoryVlr, "las_geotiff")):
        for vlr in vlrs:
            if isinstance(vlr, kind):
                try:
                    crs = vlr.parse_crs()
                except Exception:  # a CRS record pyproj cannot read counts as none
                    crs = None
                if crs is not None:
                    return crs, source
    return None, None


def _las_crs_units(crs) -> str | None:
    """Linear unit named by the LAS CRS (WKT/GeoTIFF keys), if it is one we know."""
    if crs is None:
        return None
    from storage.crs import unit_name

    try:
        return unit_name(crs)
    except Exception:
        return None


_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _header_points(path: Path) -> tuple[int | None, int | None]:
    """(points the PLY/PCD header promises, points the rest of the file can hold) as far as the header
    tells; None where it cannot tell (ascii layouts, list properties)."""
    with open(path, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header\n") if path.suffix.lower() == ".ply" else head.find(b"\nDATA ")
    if end < 0:
        return None, None
    lines = head[:end].decode("ascii", "replace").splitlines()
    size = path.stat().st_size
    if path.suffix.lower() == ".ply":
        data_start = end + len(b"end_header\n")
        binary = any(ln.startswith("format binary") for ln in lines)
        count, record, element = None, 0, None
        for ln in lines:
            words = ln.split()
            if words[:1] == ["element"]:
                element = words[1] if len(words) > 1 else None
                if element == "vertex" and len(words) > 2 and words[2].isdigit():
                    count = int(words[2])
            elif words[:1] == ["property"] and element == "vertex":
                if len(words) < 3 or words[1] == "list" or words[1] not in _PLY_SIZES:
                    return count, None
                record += _PLY_SIZES[words[1]]
        if count is None:
            return None, None
        if not binary:
            return count, _count_lines(path, data_start)
        return count, (size - data_start) // record if record else None
    fields = dict(ln.split(None, 1) for ln in lines if " " in ln and not ln.startswith("#"))
    points = int(fields["POINTS"]) if fields.get("POINTS", "").strip().isdigit() else None
    data_line_end = head.find(b"\n", end + 1)
    if points is not None and head[end + 1:data_line_end].strip() == b"DATA ascii":
        return points, _count_lines(path, data_line_end + 1)
    return points, None


def _count_lines(path: Path, start: int) -> int:
    """Lines from byte `start` on (a last line without a newline counts): an ascii cloud's records."""
    n, last = 0, b"\n"
    with open(path, "rb") as f:
        f.seek(start)
        while block := f.read(1 << 20):
            n += block.count(b"\n")
            last = block[-1:]
    return n + (last != b"\n")


def _read_open3d(path: Path) -> Cloud:
    import open3d as o3d

    promised, room = _header_points(path)
    if promised is not None and room is not None and room < promised:
        raise CloudError(f"{path}: truncated: the header promises {promised} points, the file holds {room}; "
                         "copy it again")
    pcd = o3d.io.read_point_cloud(str(path), format="auto", print_progress=False)
    xyz = np.asarray(pcd.points, dtype=np.float64)
    if len(xyz) == 0:
        raise CloudError(f"{path}: no points could be read (empty, truncated or not a {path.suffix} cloud)")
    if promised is not None and len(xyz) != promised:
        raise CloudError(f"{path}: truncated: the header promises {promised} points, {len(xyz)} could be read; "
                         "copy it again")
    rgb = (np.asarray(pcd.colors) * 255.0 + 0.5).astype(np.uint8) if pcd.has_colors() else None
    return Cloud(xyz=xyz, rgb=rgb)


def read_cloud(path: str | os.PathLike) -> Cloud:
    """Read LAS/LAZ/PLY/PCD; raise CloudError with a one-line reason for anything unusable."""
    path = Path(path)
    if not path.exists():
        raise CloudError(f"{path}: no such file")
    if path.is_dir():
        raise CloudError(f"{path}: is a directory, not a point cloud file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED:
        raise CloudError(f"{path}: unknown point cloud format {suffix or '(no suffix)'}; use one of {', '.join(SUPPORTED)}")
    if path.stat().st_size == 0:
        raise CloudError(f"{path}: file is empty")
    if suffix in (".las", ".laz"):
        with open(path, "rb") as f:
            if f.read(4) != b"LASF":
                raise CloudError(f"{path}: not a LAS/LAZ file (missing LASF signature)")
        return _read_las(path)
    return _read_open3d(path)


def write_cloud(path: str | os.PathLike, cloud: Cloud) -> Path:
    path = Path(path)
    if path.suffix.lower() in (".las", ".laz"):
        return write_las(path, cloud)
    if path.suffix.lower() in (".ply", ".pcd"):
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
        if cloud.rgb is not None:
            pcd.colors = o3d.utility.Vector3dVector(cloud.rgb.astype(np.float64) / 255.0)
        with atomic_path(path) as tmp:
            final_tmp = tmp.with_suffix(path.suffix)
            if not o3d.io.write_point_cloud(str(final_tmp), pcd):
                raise CloudError(f"{path}: open3d could not write the cloud")
            os.replace(final_tmp, tmp)
        return path
    raise CloudError(f"{path}: cannot write format {path.suffix}")
