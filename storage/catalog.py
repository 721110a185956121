"""The DuckDB catalog: what was run, on what, with which params and code, and what it produced.

DuckDB allows one writing process at a time, so every write holds an exclusive file lock for
the few milliseconds of its transaction and closes the connection; readers take a shared lock.
Two pipelines writing to one store therefore queue instead of failing or corrupting the file.
The schema is versioned; `migrate` brings an older store up to date on open.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import duckdb

SCHEMA_VERSION = 3

# Each migration brings the schema from version i to i+1; never edit a released one, append.
MIGRATIONS: list[list[str]] = [
    [  # 0 -> 1: provenance core
        """CREATE TABLE surveys (
            survey_id VARCHAR PRIMARY KEY, route_id VARCHAR, survey_date DATE,
            source_path VARCHAR, source_sha256 VARCHAR, camera JSON, meta JSON,
            created_at TIMESTAMP DEFAULT current_timestamp)""",
        """CREATE TABLE flow_runs (
            flow_run_id VARCHAR PRIMARY KEY, flow VARCHAR, survey_id VARCHAR, args JSON,
            started_at TIMESTAMP, finished_at TIMESTAMP, status VARCHAR, error VARCHAR,
            recording_path VARCHAR)""",
        """CREATE TABLE runs (
            run_id VARCHAR PRIMARY KEY, flow_run_id VARCHAR, survey_id VARCHAR, stage VARCHAR,
            params JSON, params_hash VARCHAR, input_ids JSON, cache_key VARCHAR,
            code_version VARCHAR, code_hash VARCHAR, git_commit VARCHAR, git_dirty BOOLEAN,
            library_versions JSON, host VARCHAR, pid INTEGER,
            started_at TIMESTAMP, finished_at TIMESTAMP, seconds DOUBLE,
            status VARCHAR, cached_from VARCHAR, error VARCHAR, metrics JSON, warnings JSON)""",
        """CREATE TABLE artifacts (
            artifact_id VARCHAR PRIMARY KEY, run_id VARCHAR, survey_id VARCHAR, stage VARCHAR,
            name VARCHAR, kind VARCHAR, path VARCHAR, format VARCHAR, bytes BIGINT,
            n_rows BIGINT, n_points BIGINT, external BOOLEAN DEFAULT false,
            created_at TIMESTAMP DEFAULT current_timestamp)""",
        "CREATE TABLE run_outputs (run_id VARCHAR, name VARCHAR, artifact_id VARCHAR)",
        "CREATE TABLE lineage (artifact_id VARCHAR, input_artifact_id VARCHAR, input_name VARCHAR, run_id VARCHAR)",
        "CREATE INDEX runs_cache ON runs (cache_key)",
    ],
    [  # 1 -> 2: domain results indexed from artifacts, and their history views
        """CREATE TABLE potholes (
            survey_id VARCHAR, run_id VARCHAR, artifact_id VARCHAR, pothole_id VARCHAR,
            x DOUBLE, y DOUBLE, z DOUBLE, max_depth_m DOUBLE, mean_depth_m DOUBLE,
            area_m2 DOUBLE, volume_m3 DOUBLE, diameter_m DOUBLE, length_m DOUBLE, width_m DOUBLE,
            severity_fhwa VARCHAR, severity_astm VARCHAR, n_points BIGINT, tile_id VARCHAR,
            confidence DOUBLE, outline_wkt VARCHAR)""",
        """CREATE TABLE pothole_tracks (
            track_id VARCHAR, survey_id VARCHAR, pothole_id VARCHAR, run_id VARCHAR,
            match_distance_m DOUBLE, previous_survey_id VARCHAR, previous_pothole_id VARCHAR)""",
        """CREATE TABLE sign_boxes (
            survey_id VARCHAR, run_id VARCHAR, artifact_id VARCHAR, frame VARCHAR, sign_id VARCHAR,
            cls VARCHAR, x DOUBLE, y DOUBLE, z DOUBLE, w DOUBLE, h DOUBLE, t DOUBLE, yaw DOUBLE,
            reproj_error_init DOUBLE, reproj_error_rln DOUBLE, reproj_error_refined DOUBLE)""",
        """CREATE VIEW pothole_history AS
            SELECT t.track_id, p.*, s.route_id, s.survey_date
            FROM potholes p JOIN surveys s USING (survey_id)
            LEFT JOIN pothole_tracks t ON t.survey_id = p.survey_id AND t.pothole_id = p.pothole_id
            ORDER BY t.track_id, s.survey_date""",
        """CREATE VIEW pothole_growth AS
            SELECT track_id, route_id, survey_id, survey_date, pothole_id,
                   max_depth_m, area_m2, volume_m3,
                   lag(survey_date) OVER w AS previous_date,
                   max_depth_m - lag(max_depth_m) OVER w AS depth_change_m,
                   area_m2 - lag(area_m2) OVER w AS area_change_m2,
                   volume_m3 - lag(volume_m3) OVER w AS volume_change_m3,
                   date_diff('day', lag(survey_date) OVER w, survey_date) AS days_between
            FROM pothole_history WHERE track_id IS NOT NULL
            WINDOW w AS (PARTITION BY track_id ORDER BY survey_date)""",
    ],
    [  # 2 -> 3: garbage collection keeps the rows and says when the bytes went
        "ALTER TABLE artifacts ADD COLUMN collected_at TIMESTAMP",
        "ALTER TABLE flow_runs ADD COLUMN recording_collected_at TIMESTAMP",
    ],
]


# Artifact kinds whose rows are indexed into a domain table: the current result per survey.
DOMAIN_TABLES = {"potholes": "potholes", "sign_boxes": "sign_boxes"}
# Rows that depend on a survey's domain rows and go stale when those are replaced.
DEPENDENT_ROWS = {"potholes": ("pothole_tracks",)}


def index_domain_rows(con: duckdb.DuckDBPyConnection, kind: str, survey_id: str, run_id: str,
                      artifact_id: str, parquet_path: Path) -> int:
    """Make `parquet_path` the survey's current rows of the domain table for `kind`.

    Columns are matched by name; ones the file lacks stay NULL, so the table can grow new
    columns without breaking older artifacts.
    """
    table = DOMAIN_TABLES[kind]
    current = con.execute(f"SELECT DISTINCT artifact_id FROM {table} WHERE survey_id = ?", [survey_id]).fetchall()
    if current == [(artifact_id,)]:
        return 0
    con.execute(f"DELETE FROM {table} WHERE survey_id = ?", [survey_id])
    for dependent in DEPENDENT_ROWS.get(kind, ()):
        con.execute(f"DELETE FROM {dependent} WHERE survey_id = ?", [survey_id])
    table_cols = [r[0] for r in con.execute(
        "SELECT column_name FROM information_schema.columns WHERE table_name = ? ORDER BY ordinal_position",
        [table]).fetchall()]
    file_cols = {r[0] for r in con.execute("DESCRIBE SELECT * FROM read_parquet(?)", [str(parquet_path)]).fetchall()}
    data_cols = [c for c in table_cols if c not in ("survey_id", "run_id", "artifact_id") and c in file_cols]
    select = ", ".join(f'"{c}"' for c in data_cols)
    con.execute(f"INSERT INTO {table} (survey_id, run_id, artifact_id{', ' if select else ''}{select}) "
                f"SELECT ?, ?, ?{', ' if select else ''}{select} FROM read_parquet(?)",
                [survey_id, run_id, artifact_id, str(parquet_path)])
    return con.execute(f"SELECT count(*) FROM {table} WHERE survey_id = ?", [survey_id]).fetchone()[0]


class CatalogBusy(RuntimeError):
    """Another process held the catalog longer than we were willing to wait."""


def packaged_extension(name: str) -> Path | None:
    """A DuckDB extension shipped as a PyPI package (the extension server is unreachable)."""
    try:
        module = importlib.import_module(f"duckdb_extension_{name}")
    except ImportError:
        return None
    root = Path(module.__file__).parent / "extensions"
    found = sorted(root.glob(f"v{duckdb.__version__}/**/{name}.duckdb_extension"))
    return found[0] if found else None


def load_spatial(con: duckdb.DuckDBPyConnection) -> bool:
    path = packaged_extension("spatial")
    if path is None:
        return False
    con.execute(f"LOAD '{path}'")
    return True


def install_extensions(names: tuple[str, ...] = ("spatial", "ducklake")) -> list[Path]:
    """Install packaged extensions into DuckDB's extension dir so `LOAD spatial` works in any client."""
    installed = []
    con = duckdb.connect()
    for name in names:
        path = packaged_extension(name)
        if path is not None:
            con.execute(f"INSTALL '{path}'")
            installed.append(path)
    con.close()
    return installed


class Catalog:
    def __init__(self, path: str | os.PathLike, timeout_s: float = 120.0):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.timeout_s = timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.migrate()

    @contextlib.contextmanager
    def _locked(self, exclusive: bool) -> Iterator[None]:
        with open(self.lock_path, "a+") as fh:
            mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
            deadline = time.monotonic() + self.timeout_s
            while True:
                try:
                    fcntl.flock(fh, mode | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise CatalogBusy(f"{self.path}: catalog busy for {self.timeout_s:.0f}s") from None
                    time.sleep(0.02)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    @contextlib.contextmanager
    def write(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """One write transaction under the exclusive lock; rolled back if the block raises."""
        with self._locked(exclusive=True):
            con = duckdb.connect(str(self.path))
            try:
                con.execute("BEGIN TRANSACTION")
                yield con
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(duckdb.Error):
                    con.execute("ROLLBACK")
                raise
            finally:
                con.close()

    @contextlib.contextmanager
    def read(self, spatial: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
        """A read-only connection; `spatial` loads ST_* functions (0.5 s, so only for user queries)."""
        with self._locked(exclusive=False):
            con = duckdb.connect(str(self.path), read_only=True)
            try:
                if spatial:
                    load_spatial(con)
                yield con
            finally:
                con.close()

    def schema_version(self) -> int:
        with self._locked(exclusive=False):
            if not self.path.exists():
                return 0
            con = duckdb.connect(str(self.path), read_only=True)
            try:
                return _version(con)
            finally:
                con.close()

    def migrate(self) -> int:
        with self.write() as con:
            con.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER, applied_at TIMESTAMP)")
            current = _version(con)
            if current > SCHEMA_VERSION:
                raise RuntimeError(f"{self.path}: catalog schema v{current} is newer than this roadhealth (v{SCHEMA_VERSION})")
            for version in range(current, SCHEMA_VERSION):
                for statement in MIGRATIONS[version]:
                    con.execute(statement)
                con.execute("INSERT INTO schema_version VALUES (?, current_timestamp)", [version + 1])
            return SCHEMA_VERSION

    def query(self, sql: str, params: list | None = None, spatial: bool = False) -> tuple[list[str], list[tuple]]:
        with self.read(spatial=spatial) as con:
            cur = con.execute(sql, params or [])
            cols = [d[0] for d in cur.description] if cur.description else []
            return cols, cur.fetchall()

    def rows(self, sql: str, params: list | None = None) -> list[dict]:
        cols, rows = self.query(sql, params)
        return [dict(zip(cols, r)) for r in rows]


def _version(con: duckdb.DuckDBPyConnection) -> int:
    exists = con.execute(
        "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_version'").fetchone()[0]
    if not exists:
        return 0
    return int(con.execute("SELECT coalesce(max(version), 0) FROM schema_version").fetchone()[0])


def to_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


if __name__ == "__main__":
    for p in install_extensions():
        print(f"installed DuckDB extension {p.stem}")
