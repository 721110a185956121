"""The artifact store's layout on disk, and registering surveys and external source files.

    $STORE/catalog.duckdb
    $STORE/surveys/<survey_id>/<stage>/<cache_key[:16]>/<files>
    $STORE/recordings/<survey_id>/<flow_run_id>.rrd
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
from collections.abc import Iterator
from pathlib import Path

from storage.artifact import Artifact
from storage.atomic import sha256_file, sha256_path
from storage.catalog import Catalog
from storage.errors import StageError, StoreError

_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class StoreBusy(StoreError):
    """The store is locked by another process for something that needs it alone."""


class SurveyConflict(StageError):
    """A survey id already names a survey of another source."""


def check_id(kind: str, value: str) -> str:
    if not _SAFE_ID.match(value or ""):
        raise ValueError(f"bad {kind} {value!r}: use letters, digits, '.', '_' or '-' (max 128)")
    return value


def artifact_stats(path: Path) -> tuple[str, int, int | None, int | None]:
    """(format, bytes, n_rows, n_points) read cheaply from headers."""
    if path.is_dir():
        return "dir", sum(f.stat().st_size for f in path.rglob("*") if f.is_file()), None, None
    suffix = path.suffix.lower().lstrip(".")
    n_rows = n_points = None
    if suffix == "parquet":
        import pyarrow.parquet as pq

        n_rows = pq.ParquetFile(path).metadata.num_rows
    elif suffix in ("las", "laz"):
        import laspy

        from storage.pointcloud import las_header_problem

        if las_header_problem(path):
            return suffix, path.stat().st_size, None, None

        with laspy.open(path) as reader:
            n_points = int(reader.header.point_count)
    return suffix or "bin", path.stat().st_size, n_rows, n_points


class Store:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).resolve()
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"store {self.root} exists and is not a directory")
        self.root.mkdir(parents=True, exist_ok=True)
        self.catalog = Catalog(self.root / "catalog.duckdb")

    @contextlib.contextmanager
    def flows_lock(self, exclusive: bool) -> Iterator[None]:
        """Flows share the store; garbage collection needs it alone (and says so rather than waiting)."""
        with open(self.root / ".flows.lock", "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB if exclusive else fcntl.LOCK_SH)
            except BlockingIOError:
                raise StoreBusy(f"store {self.root} is in use by a running flow; try again when it finishes") from None
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def stage_dir(self, survey_id: str, stage: str, cache_key: str) -> Path:
        return self.root / "surveys" / check_id("survey id", survey_id) / stage / cache_key[:16]

    def recording_path(self, survey_id: str, flow_run_id: str) -> Path:
        return self.root / "recordings" / check_id("survey id", survey_id) / f"{flow_run_id}.rrd"

    def relative(self, path: Path) -> str:
        path = Path(path).resolve()
        try:
            return str(path.relative_to(self.root))
        except ValueError:
            return str(path)

    def resolve(self, stored_path: str) -> Path:
        p = Path(stored_path)
        return p if p.is_absolute() else self.root / p

    def register_survey(self, survey_id: str, meta: dict, replace_source: bool = False) -> None:
        """Insert or update the survey row (route, date, source, camera).

        A different source file (by content) under an existing survey id is refused unless
        `replace_source`: ids that default to a file's name would otherwise merge two roads.
        """
        check_id("survey id", survey_id)
        source = meta.get("source_path")
        sha = meta.get("source_sha256") or (sha256_file(source) if source and Path(source).is_file() else None)
        known = self.catalog.survey_source(survey_id) if sha else None
        if known and known["source_sha256"] and known["source_sha256"] != sha and not replace_source:
            raise SurveyConflict(
                f"survey {survey_id!r} already holds another source ({known['source_path']}, sha256 "
                f"{known['source_sha256'][:12]}); {source} differs (sha256 {sha[:12]}): name a new survey "
                f"(--survey ID) or pass --replace to make this its source")
        extra = {k: v for k, v in meta.items()
                 if k not in ("route_id", "survey_date", "source_path", "source_sha256", "camera")}
        self.catalog.register_survey(survey_id, meta.get("route_id"), meta.get("survey_date"),
                                     str(source) if source else None, sha, meta.get("camera") or {}, extra)

    def register_external(self, path: Path, survey_id: str, name: str) -> Artifact:
        """An input file from outside the store becomes an artifact (by content hash), not a copy."""
        path = Path(path)
        if not path.exists():
            raise ValueError(f"input {name}: {path}: no such file")
        sha = sha256_path(path)
        fmt, nbytes, n_rows, n_points = _safe_stats(path)
        self.catalog.register_external(sha, survey_id, name, str(path.resolve()), fmt, nbytes, n_rows, n_points)
        return Artifact(sha, path.resolve(), "source", name)


def _safe_stats(path: Path):
    try:
        return artifact_stats(path)
    except Exception:  # an unreadable source is still a source; the stage reports what is wrong with it
        return path.suffix.lower().lstrip(".") or "bin", path.stat().st_size, None, None
