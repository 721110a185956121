"""The DuckDB catalog: what was run, on what, with which params and code, and what it produced.

DuckDB allows one writing process at a time, so every write holds an exclusive file lock for
the few milliseconds of its transaction and closes the connection; readers take a shared lock.
Two pipelines writing to one store therefore queue instead of failing or corrupting the file.
A connection DuckDB itself refuses (someone else's `duckdb.connect(..., read_only=True)` held
open) is retried with backoff for the same timeout, then a one-line `CatalogBusy`; a full or
read-only disk is a one-line `StoreError`, never a DuckDB traceback.
The schema is versioned; `migrate` brings an older store up to date on open.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import duckdb
import numpy as np

from storage.errors import StoreError, one_line

SCHEMA_VERSION = 12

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
    [  # 3 -> 4: flow runs say which process runs them, so the next run can close the dead ones
        "ALTER TABLE flow_runs ADD COLUMN host VARCHAR",
        "ALTER TABLE flow_runs ADD COLUMN pid INTEGER",
    ],
    [  # 4 -> 5: WGS 84 position of each pothole (NULL when its survey has no CRS; pothole_history's p.* has them),
        # growth per 30 days, and each track's status
        "ALTER TABLE potholes ADD COLUMN lat DOUBLE",
        "ALTER TABLE potholes ADD COLUMN lon DOUBLE",
        """CREATE OR REPLACE VIEW pothole_growth AS
            SELECT track_id, route_id, survey_id, survey_date, pothole_id, lat, lon,
                   max_depth_m, area_m2, volume_m3, severity_astm,
                   lag(survey_date) OVER w AS previous_date,
                   lag(severity_astm) OVER w AS previous_severity_astm,
                   max_depth_m - lag(max_depth_m) OVER w AS depth_change_m,
                   area_m2 - lag(area_m2) OVER w AS area_change_m2,
                   volume_m3 - lag(volume_m3) OVER w AS volume_change_m3,
                   date_diff('day', lag(survey_date) OVER w, survey_date) AS days_between,
                   (max_depth_m - lag(max_depth_m) OVER w) * 30.0
                       / nullif(date_diff('day', lag(survey_date) OVER w, survey_date), 0) AS depth_change_m_per_30d,
                   (area_m2 - lag(area_m2) OVER w) * 30.0
                       / nullif(date_diff('day', lag(survey_date) OVER w, survey_date), 0) AS area_change_m2_per_30d,
                   (volume_m3 - lag(volume_m3) OVER w) * 30.0
                       / nullif(date_diff('day', lag(survey_date) OVER w, survey_date), 0) AS volume_change_m3_per_30d
            FROM pothole_history WHERE track_id IS NOT NULL
            WINDOW w AS (PARTITION BY track_id ORDER BY survey_date)""",
        # a track is active while its route's latest survey with a pothole result still has it, not_seen when
        # one later survey did not find it, repaired when two or more did not
        """CREATE VIEW pothole_track_status AS
            WITH surveyed AS (
                SELECT DISTINCT s.route_id, s.survey_id, s.survey_date FROM surveys s
                JOIN runs r ON r.survey_id = s.survey_id AND r.status IN ('ok', 'cached')
                JOIN run_outputs o ON o.run_id = r.run_id
                JOIN artifacts a ON a.artifact_id = o.artifact_id AND a.kind = 'potholes'
                WHERE s.route_id IS NOT NULL AND s.survey_date IS NOT NULL),
            tracks AS (
                SELECT track_id, route_id, min(survey_date) AS first_seen, max(survey_date) AS last_seen,
                       count(*) AS n_surveys_seen, arg_max(survey_id, survey_date) AS last_survey_id,
                       arg_max(pothole_id, survey_date) AS last_pothole_id, arg_max(lat, survey_date) AS lat,
                       arg_max(lon, survey_date) AS lon, arg_max(max_depth_m, survey_date) AS max_depth_m,
                       arg_max(area_m2, survey_date) AS area_m2, arg_max(severity_astm, survey_date) AS severity_astm
                FROM pothole_history WHERE track_id IS NOT NULL GROUP BY track_id, route_id),
            missed AS (
                SELECT t.track_id, count(s.survey_id) AS surveys_missed FROM tracks t
                LEFT JOIN surveyed s ON s.route_id = t.route_id AND s.survey_date > t.last_seen
                GROUP BY t.track_id)
            SELECT t.*, m.surveys_missed,
                   CASE WHEN m.surveys_missed = 0 THEN 'active' WHEN m.surveys_missed = 1 THEN 'not_seen'
                        ELSE 'repaired' END AS status
            FROM tracks t JOIN missed m USING (track_id)""",
    ],
    [  # 5 -> 6: every distress on the road surface (potholes, ruts, depressions, patches, lids, water)
        """CREATE TABLE distresses (
            survey_id VARCHAR, run_id VARCHAR, artifact_id VARCHAR, distress_id VARCHAR, kind VARCHAR,
            x DOUBLE, y DOUBLE, z DOUBLE, depth_m DOUBLE, length_m DOUBLE, width_m DOUBLE, area_m2 DOUBLE,
            severity_astm VARCHAR, confidence DOUBLE, outline_wkt VARCHAR, pothole_id VARCHAR, reason VARCHAR)""",
    ],
    [  # 6 -> 7: each survey's rigid transform to its route's reference (first compared) survey, chained through
        # the comparisons, and every pothole's position in that frame: one place per pothole across surveys
        """CREATE TABLE survey_frames (
            survey_id VARCHAR PRIMARY KEY, route_id VARCHAR, reference_survey_id VARCHAR, previous_survey_id VARCHAR,
            run_id VARCHAR, landmark_inliers INTEGER,
            t00 DOUBLE, t01 DOUBLE, t02 DOUBLE, t03 DOUBLE, t10 DOUBLE, t11 DOUBLE, t12 DOUBLE, t13 DOUBLE,
            t20 DOUBLE, t21 DOUBLE, t22 DOUBLE, t23 DOUBLE)""",
        """CREATE OR REPLACE VIEW pothole_history AS
            SELECT t.track_id, p.*, s.route_id, s.survey_date, f.reference_survey_id,
                   f.t00 * p.x + f.t01 * p.y + f.t02 * p.z + f.t03 AS x_ref,
                   f.t10 * p.x + f.t11 * p.y + f.t12 * p.z + f.t13 AS y_ref,
                   f.t20 * p.x + f.t21 * p.y + f.t22 * p.z + f.t23 AS z_ref
            FROM potholes p JOIN surveys s USING (survey_id)
            LEFT JOIN pothole_tracks t ON t.survey_id = p.survey_id AND t.pothole_id = p.pothole_id
            LEFT JOIN survey_frames f ON f.survey_id = p.survey_id
            ORDER BY t.track_id, s.survey_date""",
    ],
    [  # 7 -> 8: a pothole under standing water (its max depth the waterline's: a lower bound)
        "ALTER TABLE potholes ADD COLUMN water_filled BOOLEAN",
    ],
    [  # 8 -> 9: distresses tracked across surveys like potholes (within their kind), and their WGS 84 position
        "ALTER TABLE distresses ADD COLUMN lat DOUBLE",
        "ALTER TABLE distresses ADD COLUMN lon DOUBLE",
        """CREATE TABLE distress_tracks (
            track_id VARCHAR, survey_id VARCHAR, distress_id VARCHAR, run_id VARCHAR,
            match_distance_m DOUBLE, previous_survey_id VARCHAR, previous_distress_id VARCHAR)""",
        """CREATE VIEW distress_history AS
            SELECT t.track_id, d.*, s.route_id, s.survey_date
            FROM distresses d JOIN surveys s USING (survey_id)
            LEFT JOIN distress_tracks t ON t.survey_id = d.survey_id AND t.distress_id = d.distress_id
            ORDER BY t.track_id, s.survey_date""",
        """CREATE VIEW distress_growth AS
            SELECT track_id, route_id, survey_id, survey_date, distress_id, kind, lat, lon,
                   depth_m, length_m, width_m, area_m2, severity_astm,
                   lag(survey_date) OVER w AS previous_date,
                   lag(severity_astm) OVER w AS previous_severity_astm,
                   depth_m - lag(depth_m) OVER w AS depth_change_m,
                   length_m - lag(length_m) OVER w AS length_change_m,
                   area_m2 - lag(area_m2) OVER w AS area_change_m2,
                   date_diff('day', lag(survey_date) OVER w, survey_date) AS days_between,
                   (depth_m - lag(depth_m) OVER w) * 30.0
                       / nullif(date_diff('day', lag(survey_date) OVER w, survey_date), 0) AS depth_change_m_per_30d,
                   (area_m2 - lag(area_m2) OVER w) * 30.0
                       / nullif(date_diff('day', lag(survey_date) OVER w, survey_date), 0) AS area_change_m2_per_30d
            FROM distress_history WHERE track_id IS NOT NULL
            WINDOW w AS (PARTITION BY track_id ORDER BY survey_date)""",
    ],
    [  # 9 -> 10: the sign inventory (one row per physical sign per survey), the boxes behind each sign, and
        # each sign's track across surveys of its route (kept, moved, new; missing rows name the previous sign)
        """CREATE TABLE signs (
            survey_id VARCHAR, run_id VARCHAR, artifact_id VARCHAR, sign_id VARCHAR, cls VARCHAR, category VARCHAR,
            x DOUBLE, y DOUBLE, z DOUBLE, lat DOUBLE, lon DOUBLE, width_m DOUBLE, height_m DOUBLE,
            facing_deg DOUBLE, first_frame VARCHAR, last_frame VARCHAR, n_views INTEGER, position_std_m DOUBLE,
            std_x DOUBLE, std_y DOUBLE, std_z DOUBLE, view_spread_m DOUBLE, reproj_rms_px DOUBLE,
            range_min_m DOUBLE, range_max_m DOUBLE, score DOUBLE)""",
        """CREATE TABLE sign_views (
            survey_id VARCHAR, run_id VARCHAR, artifact_id VARCHAR, sign_id VARCHAR, frame VARCHAR,
            box_sign_id VARCHAR, cls VARCHAR, u1 DOUBLE, v1 DOUBLE, u2 DOUBLE, v2 DOUBLE, score DOUBLE,
            range_m DOUBLE, wx DOUBLE, wy DOUBLE, wz DOUBLE, deviation_m DOUBLE, reproj_px DOUBLE)""",
        """CREATE TABLE sign_tracks (
            track_id VARCHAR, survey_id VARCHAR, sign_id VARCHAR, run_id VARCHAR, status VARCHAR,
            distance_m DOUBLE, moved_threshold_m DOUBLE, previous_survey_id VARCHAR, previous_sign_id VARCHAR)""",
        """CREATE VIEW sign_history AS
            SELECT t.track_id, t.status, t.distance_m, t.previous_survey_id, t.previous_sign_id,
                   s.route_id, s.survey_date, g.*
            FROM signs g JOIN surveys s USING (survey_id)
            LEFT JOIN sign_tracks t ON t.survey_id = g.survey_id AND t.sign_id = g.sign_id
            ORDER BY t.track_id, s.survey_date""",
    ],
    [  # 10 -> 11: how finely each pothole was measured (the dense matching window's footprint on the road
        # there, m; NULL for a cloud that does not say): a depth change between two surveys measured at very
        # different resolutions is partly the resolution's
        "ALTER TABLE potholes ADD COLUMN resolution_m DOUBLE",
    ],
    [  # 11 -> 12: how far apart the max depths at the grid's phases were (m): a depth change between two
        # surveys under their spreads is the grid's, not the road's
        "ALTER TABLE potholes ADD COLUMN depth_spread_m DOUBLE",
    ],
]


# Artifact kinds whose rows are indexed into a domain table: the current result per survey.
DOMAIN_TABLES = {"potholes": "potholes", "sign_boxes": "sign_boxes", "distresses": "distresses", "signs": "signs",
                 "sign_views": "sign_views"}
# Rows that depend on a survey's domain rows and go stale when those are replaced.
DEPENDENT_ROWS = {"potholes": ("pothole_tracks", "survey_frames"), "distresses": ("distress_tracks",),
                  "signs": ("sign_tracks",)}
# What is tracked across surveys: its tracks table and the domain table of its rows.
_TRACKED = {"pothole": ("pothole_tracks", "potholes"), "distress": ("distress_tracks", "distresses")}
# The pothole tables stage runs produced or reused, with the survey and finish time of the run.
_RESULTS = """SELECT a.artifact_id, a.path, r.survey_id, r.finished_at FROM artifacts a
    JOIN run_outputs o ON o.artifact_id = a.artifact_id JOIN runs r ON r.run_id = o.run_id
    WHERE a.kind = '{kind}' AND r.status IN ('ok', 'cached')"""
_POTHOLE_RESULTS = _RESULTS.format(kind="potholes")
_SIGN_RESULTS = _RESULTS.format(kind="signs")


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

_FRAME_COLS = [f"t{i}{j}" for i in range(3) for j in range(4)]


def _record_survey_frame(con: duckdb.DuckDBPyConnection, previous_survey: str, current_survey: str, run_id: str,
                         current_to_previous: np.ndarray, landmark_inliers: int | None) -> None:
    """current -> reference = (previous -> reference) @ (current -> previous); a previous survey with no
    frame yet is its route's reference (identity)."""
    cols = ", ".join(_FRAME_COLS)
    row = con.execute(f"SELECT reference_survey_id, {cols} FROM survey_frames WHERE survey_id = ?",
                      [previous_survey]).fetchone()
    route = con.execute("SELECT route_id FROM surveys WHERE survey_id = ?", [current_survey]).fetchone()
    if row is None:
        reference, prev_to_ref = previous_survey, np.eye(4)
        con.execute(f"INSERT INTO survey_frames VALUES (?, ?, ?, NULL, ?, NULL, {', '.join('?' * 12)})",
                    [previous_survey, route[0] if route else None, previous_survey, run_id,
                     *np.eye(4)[:3].ravel().tolist()])
    else:
        reference, prev_to_ref = row[0], np.vstack([np.array(row[1:], dtype=float).reshape(3, 4), [0, 0, 0, 1]])
    to_ref = prev_to_ref @ current_to_previous
    con.execute("DELETE FROM survey_frames WHERE survey_id = ?", [current_survey])
    con.execute(f"INSERT INTO survey_frames VALUES (?, ?, ?, ?, ?, ?, {', '.join('?' * 12)})",
                [current_survey, route[0] if route else None, reference, previous_survey, run_id,
                 landmark_inliers, *to_ref[:3].ravel().tolist()])


class CatalogBusy(StoreError):
    """Another process held the catalog longer than we were willing to wait."""


# How long a writer waits for the catalog (our lock, or a reader's DuckDB lock) before failing.
DEFAULT_TIMEOUT_S = 120.0
TIMEOUT_ENV = "ROADHEALTH_CATALOG_TIMEOUT_S"


def _lock_conflict(exc: duckdb.Error) -> bool:
    return isinstance(exc, duckdb.IOException) and "lock" in str(exc).lower()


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
    def __init__(self, path: str | os.PathLike, timeout_s: float | None = None, read_only: bool = False):
        """`read_only` opens an existing catalog for queries only: no migration, and a store on a
        read-only disk (or whose lock file cannot be written) is still readable."""
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.timeout_s = timeout_s if timeout_s is not None else float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
        self.read_only = read_only
        if read_only:
            if not self.path.exists():
                raise StoreError(f"{self.path}: no catalog")
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.migrate()

    def _open_lock_file(self):
        try:
            return open(self.lock_path, "a+")
        except OSError:
            if not self.read_only:
                raise
        try:
            return open(self.lock_path)  # a shared flock needs no write access
        except OSError:
            return None  # nothing can write a store whose folder we cannot write either

    @contextlib.contextmanager
    def _locked(self, exclusive: bool) -> Iterator[float]:
        """Hold our file lock; yields the monotonic deadline the rest of the operation keeps to."""
        deadline = time.monotonic() + self.timeout_s
        fh = self._open_lock_file()
        if fh is None:
            yield deadline
            return
        with fh:
            mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
            while True:
                try:
                    fcntl.flock(fh, mode | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise CatalogBusy(f"{self.path}: catalog busy for {self.timeout_s:.0f}s") from None
                    time.sleep(0.02)
            try:
                yield deadline
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def _connect(self, read_only: bool, deadline: float) -> duckdb.DuckDBPyConnection:
        """A DuckDB connection, waiting with backoff while another process's connection holds the file."""
        pause = 0.02
        while True:
            try:
                return duckdb.connect(str(self.path), read_only=read_only)
            except duckdb.Error as exc:
                if not _lock_conflict(exc):
                    raise StoreError(f"{self.path}: {one_line(exc)}") from None
                if time.monotonic() + pause > deadline:
                    holder = str(exc).split("Conflicting lock is held in", 1)[-1].split(".", 1)[0].strip()
                    raise CatalogBusy(f"{self.path}: catalog held open by another process ({holder}) for "
                                      f"{self.timeout_s:.0f}s; close it, or read a snapshot "
                                      f"(roadhealth snapshot)") from None
                time.sleep(pause)
                pause = min(pause * 2, 1.0)

    @contextlib.contextmanager
    def write(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """One write transaction under the exclusive lock; rolled back if the block raises."""
        if self.read_only:
            raise StoreError(f"{self.path}: opened read-only")
        with self._locked(exclusive=True) as deadline:
            con = self._connect(False, deadline)
            try:
                con.execute("BEGIN TRANSACTION")
                yield con
                try:
                    con.execute("COMMIT")
                except duckdb.Error as exc:  # a full disk shows here (as a TransactionException)
                    raise StoreError(f"{self.path}: {one_line(exc)}") from None
            except BaseException as exc:
                with contextlib.suppress(duckdb.Error):
                    con.execute("ROLLBACK")
                if isinstance(exc, duckdb.IOException):  # disk full, file gone: not the caller's bug
                    raise StoreError(f"{self.path}: {one_line(exc)}") from None
                raise
            finally:
                with contextlib.suppress(duckdb.Error):
                    con.close()

    @contextlib.contextmanager
    def read(self, spatial: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
        """A read-only connection; `spatial` loads ST_* functions (0.5 s, so only for user queries)."""
        with self._locked(exclusive=False) as deadline:
            con = self._connect(True, deadline)
            try:
                if spatial:
                    load_spatial(con)
                yield con
            finally:
                con.close()

    def snapshot(self, dest: str | os.PathLike) -> Path:
        """A consistent copy of the catalog (under the shared lock) that any tool may hold open."""
        dest = Path(dest)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")
        with self._locked(exclusive=False) as deadline:
            self._connect(True, deadline).close()  # waits out a foreign writer
            try:
                shutil.copyfile(self.path, tmp)
                wal = self.path.with_name(self.path.name + ".wal")
                if wal.exists():
                    shutil.copyfile(wal, tmp.with_name(tmp.name + ".wal"))
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
        if tmp.with_name(tmp.name + ".wal").exists():
            os.replace(tmp.with_name(tmp.name + ".wal"), dest.with_name(dest.name + ".wal"))
        os.replace(tmp, dest)
        return dest

    def schema_version(self) -> int:
        with self._locked(exclusive=False) as deadline:
            if not self.path.exists():
                return 0
            con = self._connect(True, deadline)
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

    # The rest of roadhealth reads and writes the catalog's tables through the methods below, so
    # each table's SQL lives here. `query`/`rows` above stay for user SQL (`roadhealth sql`).

    # ------------------------------------------------------------------ surveys
    def register_survey(self, survey_id: str, route_id: str | None, survey_date: str | None,
                        source_path: str | None, source_sha256: str | None, camera: dict, meta: dict) -> None:
        """Insert the survey row, or update it keeping the known values the new ones leave NULL."""
        values = [route_id, survey_date, source_path, source_sha256, to_json(camera), to_json(meta)]
        with self.write() as con:
            exists = con.execute("SELECT count(*) FROM surveys WHERE survey_id=?", [survey_id]).fetchone()[0]
            if exists:
                con.execute("""UPDATE surveys SET route_id=coalesce(?, route_id), survey_date=coalesce(?, survey_date),
                               source_path=coalesce(?, source_path), source_sha256=coalesce(?, source_sha256),
                               camera=?, meta=? WHERE survey_id=?""", values + [survey_id])
            else:
                con.execute("INSERT INTO surveys (route_id, survey_date, source_path, source_sha256, camera, meta,"
                            " survey_id) VALUES (?,?,?,?,?,?,?)", values + [survey_id])

    def survey_source(self, survey_id: str) -> dict | None:
        """The survey's source_path and source_sha256, None when there is no such survey."""
        rows = self.rows("SELECT source_path, source_sha256 FROM surveys WHERE survey_id = ?", [survey_id])
        return rows[0] if rows else None

    def previous_survey(self, survey_id: str) -> str | None:
        """The latest earlier survey of the same route that has a pothole result (even an empty one)."""
        rows = self.rows(
            f"""SELECT p.survey_id FROM surveys p JOIN surveys c ON p.route_id = c.route_id
                WHERE c.survey_id = ? AND p.survey_id <> c.survey_id AND p.survey_date < c.survey_date
                  AND p.survey_id IN (SELECT survey_id FROM ({_POTHOLE_RESULTS}))
                ORDER BY p.survey_date DESC LIMIT 1""", [survey_id])
        return rows[0]["survey_id"] if rows else None

    # ------------------------------------------------------------------ flow runs
    def insert_flow_run(self, flow_run_id: str, flow: str, survey_id: str | None, args: dict, started_at,
                        host: str | None = None, pid: int | None = None, status: str = "running",
                        error: str | None = None) -> None:
        """A flow run's row; a run that failed before it could start is inserted finished."""
        finished = None if status == "running" else started_at
        with self.write() as con:
            con.execute("INSERT INTO flow_runs (flow_run_id, flow, survey_id, args, started_at, status, host, pid, "
                        "error, finished_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [flow_run_id, flow, survey_id, to_json(args), started_at, status, host, pid, error, finished])

    def finish_flow_run(self, flow_run_id: str, status: str, error: str | None, finished_at,
                        recording_path: str | None) -> None:
        with self.write() as con:
            con.execute("UPDATE flow_runs SET status=?, error=?, finished_at=?, recording_path=? "
                        "WHERE flow_run_id=?", [status, error, finished_at, recording_path, flow_run_id])

    def latest_recordings(self, survey_id: str, limit: int) -> list[str]:
        """Store-relative paths of the survey's newest recordings that were not collected."""
        rows = self.rows("""SELECT recording_path FROM flow_runs WHERE survey_id = ? AND recording_path IS NOT NULL
                            AND recording_collected_at IS NULL ORDER BY finished_at DESC LIMIT ?""", [survey_id, limit])
        return [r["recording_path"] for r in rows]

    # ------------------------------------------------------------------ stage runs
    def insert_run(self, row: dict) -> None:
        """One `runs` row; `row` maps column names to values."""
        with self.write() as con:
            _insert_row(con, "runs", row)

    def fail_run(self, run_id: str, error: str, finished_at, seconds: float, status: str = "failed") -> None:
        with self.write() as con:
            con.execute("UPDATE runs SET status=?, error=?, finished_at=?, seconds=? WHERE run_id=?",
                        [status, error, finished_at, seconds, run_id])

    def finish_run(self, run_id: str, survey_id: str, stage: str, outputs: dict[str, dict],
                   input_ids: dict[str, str], finished_at, seconds: float, metrics: dict, warnings: list) -> None:
        """Mark a run ok and record, in one transaction, its output artifacts and their lineage.

        `outputs` maps output name -> artifact_id, kind, path (store-relative), format, bytes,
        n_rows, n_points and file (the absolute path, for indexing domain rows).
        """
        with self.write() as con:
            for name, art in outputs.items():
                con.execute(
                    """INSERT INTO artifacts (artifact_id, run_id, survey_id, stage, name, kind, path, format,
                       bytes, n_rows, n_points, external) VALUES (?,?,?,?,?,?,?,?,?,?,?, false)
                       ON CONFLICT DO UPDATE SET path = excluded.path, collected_at = NULL
                       WHERE artifacts.collected_at IS NOT NULL""",
                    [art["artifact_id"], run_id, survey_id, stage, name, art["kind"], art["path"], art["format"],
                     art["bytes"], art["n_rows"], art["n_points"]])
                con.execute("INSERT INTO run_outputs VALUES (?, ?, ?)", [run_id, name, art["artifact_id"]])
                for in_name, in_id in input_ids.items():
                    con.execute("INSERT INTO lineage VALUES (?, ?, ?, ?)", [art["artifact_id"], in_id, in_name, run_id])
            con.execute("UPDATE runs SET status='ok', finished_at=?, seconds=?, metrics=?, warnings=? WHERE run_id=?",
                        [finished_at, seconds, to_json(metrics), to_json(warnings), run_id])
            _index_domain(con, survey_id, run_id, [(a["kind"], a["artifact_id"], a["file"]) for a in outputs.values()])

    def cache_hit(self, cache_key: str) -> dict | None:
        """The newest ok run with this cache key: run_id, metrics, warnings and its outputs as rows of
        name, artifact_id, path (store-relative), kind, bytes; None when there is none."""
        rows = self.rows(
            """SELECT r.run_id, r.metrics, r.warnings, r.seconds, o.name, a.artifact_id, a.path, a.kind, a.bytes
               FROM runs r JOIN run_outputs o USING (run_id) JOIN artifacts a ON a.artifact_id = o.artifact_id
               WHERE r.cache_key = ? AND r.status = 'ok'
               ORDER BY r.finished_at DESC""", [cache_key])
        if not rows:
            return None
        run_id = rows[0]["run_id"]
        mine = [r for r in rows if r["run_id"] == run_id]
        return {"run_id": run_id, "metrics": json.loads(mine[0]["metrics"] or "{}"),
                "warnings": json.loads(mine[0]["warnings"] or "[]"),
                "outputs": [{k: r[k] for k in ("name", "artifact_id", "path", "kind", "bytes")} for r in mine]}

    def record_cache_hit(self, row: dict, survey_id: str, outputs: list[tuple[str, str, str, Path]]) -> None:
        """A cached run's row and the outputs it reuses, as (name, artifact_id, kind, file) tuples."""
        with self.write() as con:
            _insert_row(con, "runs", row)
            for name, artifact_id, _, _ in outputs:
                con.execute("INSERT INTO run_outputs VALUES (?, ?, ?)", [row["run_id"], name, artifact_id])
            _index_domain(con, survey_id, row["run_id"], [(kind, aid, file) for _, aid, kind, file in outputs])

    def mark_dead_runs(self, host: str, alive: Callable[[int], bool]) -> list[str]:
        """Stage runs and flow runs of `host` left 'running' whose process is gone (per `alive(pid)`)
        become 'killed'. Returns the ids closed."""
        rows = self.rows("SELECT run_id AS id, pid, 'runs' AS t FROM runs WHERE status='running' AND host=? UNION ALL "
                         "SELECT flow_run_id, pid, 'flow_runs' FROM flow_runs WHERE status='running' AND host=?",
                         [host, host])
        dead = [r for r in rows if r["pid"] is None or not alive(int(r["pid"]))]
        if dead:
            with self.write() as con:
                for r in dead:
                    key = "run_id" if r["t"] == "runs" else "flow_run_id"
                    con.execute(f"UPDATE {r['t']} SET status='killed', error='process died before finishing' "
                                f"WHERE {key}=? AND status='running'", [r["id"]])
        return [r["id"] for r in dead]

    def run(self, run_id: str) -> dict | None:
        rows = self.rows("SELECT * FROM runs WHERE run_id = ?", [run_id])
        return rows[0] if rows else None

    # ------------------------------------------------------------------ artifacts and lineage
    def register_external(self, artifact_id: str, survey_id: str, name: str, path: str, fmt: str, nbytes: int,
                          n_rows: int | None, n_points: int | None) -> None:
        """A source file from outside the store, once per content hash."""
        with self.write() as con:
            con.execute("""INSERT INTO artifacts (artifact_id, run_id, survey_id, stage, name, kind, path, format,
                           bytes, n_rows, n_points, external) VALUES (?, NULL, ?, 'source', ?, 'source', ?, ?, ?, ?, ?, true)
                           ON CONFLICT DO NOTHING""",
                        [artifact_id, survey_id, name, path, fmt, nbytes, n_rows, n_points])

    def artifact(self, artifact_id: str) -> dict | None:
        rows = self.rows("SELECT * FROM artifacts WHERE artifact_id = ?", [artifact_id])
        return rows[0] if rows else None

    def find_artifacts(self, ident: str) -> list[str]:
        """Artifact ids `ident` names: an artifact id prefix, else a run's outputs, else a pothole
        (`pothole_id` or `survey_id:pothole_id`)."""
        hits = self.rows("SELECT artifact_id FROM artifacts WHERE artifact_id LIKE ? || '%'", [ident])
        if not hits:
            hits = self.rows("SELECT artifact_id FROM run_outputs WHERE run_id = ?", [ident])
        if not hits:
            hits = self.rows("SELECT artifact_id FROM potholes WHERE pothole_id = ? OR survey_id || ':' || pothole_id = ?",
                             [ident, ident])
        return [h["artifact_id"] for h in hits]

    def run_inputs(self, artifact_id: str, run_id: str) -> list[dict]:
        """The inputs (input_name, input_artifact_id) run `run_id` computed `artifact_id` from."""
        return self.rows("SELECT input_name, input_artifact_id FROM lineage WHERE artifact_id=? AND run_id=?",
                         [artifact_id, run_id])

    def latest_potholes_artifact(self, survey_id: str, kind: str = "potholes") -> dict | None:
        """The survey's newest pothole table (artifact_id, path): the one its `potholes` rows came from; with
        kind="distresses", its newest distress table."""
        if kind not in DOMAIN_TABLES:
            raise ValueError(f"no domain table of kind {kind!r}")
        rows = self.rows(f"SELECT * FROM ({_RESULTS.format(kind=kind)}) WHERE survey_id = ? ORDER BY finished_at DESC "
                         "LIMIT 1", [survey_id])
        return rows[0] if rows else None

    # ------------------------------------------------------------------ potholes
    def record_pothole_tracks(self, previous_survey: str, current_survey: str, run_id: str,
                              matches: list[dict], current_to_previous=None, landmark_inliers: int | None = None
                              ) -> dict[str, str]:
        """Give each current pothole a track id: its predecessor's track if matched, a new one if not,
        and record the current survey's frame on its route (`survey_frames`, in the same transaction).

        Tracks of the previous survey are created on first use, so the first survey of a route
        needs no comparison of its own. Returns current pothole id -> track id.
        """
        frame = (np.eye(4) if current_to_previous is None else np.asarray(current_to_previous), landmark_inliers)
        return self._record_tracks("pothole", previous_survey, current_survey, run_id, matches, frame)

    def record_distress_tracks(self, previous_survey: str, current_survey: str, run_id: str,
                               matches: list[dict]) -> dict[str, str]:
        """`record_pothole_tracks` for the distresses (matched within their kind): distress id -> track id."""
        return self._record_tracks("distress", previous_survey, current_survey, run_id, matches)

    def _record_tracks(self, what: str, previous_survey: str, current_survey: str, run_id: str,
                       matches: list[dict], frame: tuple | None = None) -> dict[str, str]:
        tracks, rows = _TRACKED[what]
        key = f"{what}_id"
        with self.write() as con:
            if frame is not None:  # the current survey's frame on its route, with its tracks
                _record_survey_frame(con, previous_survey, current_survey, run_id, *frame)
            prev_tracks = dict(con.execute(f"SELECT {key}, track_id FROM {tracks} WHERE survey_id = ?",
                                           [previous_survey]).fetchall())
            if not prev_tracks:
                for (pid,) in con.execute(f"SELECT {key} FROM {rows} WHERE survey_id = ?",
                                          [previous_survey]).fetchall():
                    prev_tracks[pid] = f"{previous_survey}:{pid}"
                    con.execute(f"INSERT INTO {tracks} VALUES (?, ?, ?, ?, NULL, NULL, NULL)",
                                [prev_tracks[pid], previous_survey, pid, run_id])
            con.execute(f"DELETE FROM {tracks} WHERE survey_id = ?", [current_survey])
            assigned = {}
            for m in matches:
                pid = m.get(key)
                if pid is None:
                    continue
                prev_pid = m.get(f"previous_{key}")
                track = prev_tracks.get(prev_pid) if prev_pid is not None else None
                assigned[pid] = track or f"{current_survey}:{pid}"
                con.execute(f"INSERT INTO {tracks} VALUES (?, ?, ?, ?, ?, ?, ?)",
                            [assigned[pid], current_survey, pid, run_id, m.get("distance_m"),
                             previous_survey if prev_pid is not None else None, prev_pid])
        return assigned

    def deepest_pothole(self, survey_id: str) -> str | None:
        rows = self.rows("SELECT pothole_id FROM potholes WHERE survey_id = ? ORDER BY max_depth_m DESC LIMIT 1",
                         [survey_id])
        return rows[0]["pothole_id"] if rows else None

    def pothole_track(self, survey_id: str, pothole_id: str) -> list[dict]:
        """The pothole and every sighting of its track (one row per survey, oldest first): survey_id,
        pothole_id, x, y, z, max_depth_m, survey_date, track_id."""
        rows = self.rows("""SELECT h.track_id, h.survey_id, h.pothole_id, h.x, h.y, h.z, h.max_depth_m, h.survey_date
                            FROM pothole_history h WHERE h.track_id = (SELECT track_id FROM pothole_tracks
                                 WHERE survey_id = ? AND pothole_id = ? LIMIT 1)
                            ORDER BY h.survey_date, h.survey_id""", [survey_id, pothole_id])
        return rows or self.rows("""SELECT NULL AS track_id, survey_id, pothole_id, x, y, z, max_depth_m, NULL AS survey_date
                                    FROM potholes WHERE survey_id = ? AND pothole_id = ?""", [survey_id, pothole_id])

    def pothole_growth_report(self, survey_id: str) -> tuple[list[str], list[tuple]]:
        """The survey's tracked potholes with their change since the previous survey (mm, m², litres)."""
        return self.query(
            """SELECT track_id, pothole_id, previous_date, days_between, round(max_depth_m*1000, 1) AS depth_mm,
                      round(depth_change_m*1000, 1) AS depth_change_mm, round(area_m2, 3) AS area_m2,
                      round(area_change_m2, 3) AS area_change_m2, round(volume_change_m3*1e3, 2) AS volume_change_l
               FROM pothole_growth WHERE survey_id = ? ORDER BY depth_change_m DESC NULLS LAST""", [survey_id])

    def route_surveys(self, route_id: str, until=None) -> list[dict]:
        """The route's surveys with a pothole result, oldest first (up to `until`), each with
        `compared`: whether its frame on the route is recorded."""
        return self.rows(
            f"""SELECT s.survey_id, s.survey_date, f.survey_id IS NOT NULL AS compared FROM surveys s
                LEFT JOIN survey_frames f USING (survey_id)
                WHERE s.route_id = ? AND s.survey_date IS NOT NULL AND (?::DATE IS NULL OR s.survey_date <= ?)
                  AND s.survey_id IN (SELECT survey_id FROM ({_POTHOLE_RESULTS}))
                ORDER BY s.survey_date, s.survey_id""", [route_id, until, until])

    def pothole_change(self, from_survey: str, to_survey: str) -> tuple[list[str], list[tuple]]:
        """Each track seen in either survey: its depth and area in both, the change (also per 30 days) and
        `status` (grown / shrunk / same, new since, gone since), in the route's reference frame. 'same' is a
        change within 2 mm or within half the two depths' spreads over the grid's phases (depth_spread_m),
        whichever is more: a change that moving the grid makes is not the road's."""
        return self.query(
            """WITH a AS (SELECT * FROM pothole_history WHERE survey_id = ? AND track_id IS NOT NULL),
                    b AS (SELECT * FROM pothole_history WHERE survey_id = ? AND track_id IS NOT NULL)
               SELECT coalesce(b.track_id, a.track_id) AS track_id, a.pothole_id AS from_pothole,
                      b.pothole_id AS to_pothole,
                      CASE WHEN a.track_id IS NULL THEN 'new' WHEN b.track_id IS NULL THEN 'gone'
                           WHEN b.max_depth_m - a.max_depth_m > greatest(0.002, (coalesce(a.depth_spread_m, 0)
                                + coalesce(b.depth_spread_m, 0)) / 2) THEN 'grown'
                           WHEN a.max_depth_m - b.max_depth_m > greatest(0.002, (coalesce(a.depth_spread_m, 0)
                                + coalesce(b.depth_spread_m, 0)) / 2) THEN 'shrunk' ELSE 'same' END AS status,
                      round(a.max_depth_m*1000, 1) AS depth_from_mm, round(b.max_depth_m*1000, 1) AS depth_to_mm,
                      round((b.max_depth_m - a.max_depth_m)*1000, 1) AS depth_change_mm,
                      round((b.max_depth_m - a.max_depth_m)*1000*30.0
                            / nullif(date_diff('day', a.survey_date, b.survey_date), 0), 2) AS depth_mm_per_30d,
                      round(a.area_m2, 3) AS area_from_m2, round(b.area_m2, 3) AS area_to_m2,
                      b.severity_astm AS severity_to, round(coalesce(b.x_ref, a.x_ref), 3) AS x_ref,
                      round(coalesce(b.y_ref, a.y_ref), 3) AS y_ref, coalesce(b.lat, a.lat) AS lat,
                      coalesce(b.lon, a.lon) AS lon
               FROM a FULL OUTER JOIN b USING (track_id)
               ORDER BY status = 'gone', depth_change_mm DESC NULLS LAST, track_id""", [from_survey, to_survey])

    def distress_growth_report(self, survey_id: str) -> tuple[list[str], list[tuple]]:
        """The survey's tracked distresses other than potholes with their change since the previous survey."""
        return self.query(
            """SELECT track_id, kind, distress_id, days_between, round(depth_m*1000, 1) AS depth_mm,
                      round(depth_change_m*1000, 1) AS depth_change_mm,
                      round(depth_change_m_per_30d*1000, 2) AS depth_mm_per_30d, round(area_m2, 2) AS area_m2,
                      round(area_change_m2, 3) AS area_change_m2, severity_astm, previous_severity_astm
               FROM distress_growth WHERE survey_id = ? AND kind <> 'pothole' AND previous_date IS NOT NULL
               ORDER BY kind, depth_change_m DESC NULLS LAST""", [survey_id])

    def pothole_growth_summary(self, survey_id: str) -> tuple[list[str], list[tuple]]:
        """A shorter `pothole_growth_report`: track, depth and its change, area change, days between."""
        return self.query(
            """SELECT track_id, round(max_depth_m*1000, 1) AS depth_mm, round(depth_change_m*1000, 1) AS depth_change_mm,
                      round(area_change_m2, 3) AS area_change_m2, days_between
               FROM pothole_growth WHERE survey_id = ? ORDER BY depth_change_m DESC NULLS LAST""", [survey_id])

    def pothole_export(self, route_id: str | None = None, since=None) -> list[dict]:
        """Every current pothole (of one route, of surveys on or after `since`) with its survey, track and the
        path of the pothole table it came from (whose metadata names the CRS), oldest survey first."""
        return self.rows(
            """SELECT h.track_id, h.route_id, h.survey_id, h.survey_date, h.pothole_id, h.lat, h.lon, h.x, h.y, h.z,
                      h.max_depth_m, h.mean_depth_m, h.area_m2, h.volume_m3, h.diameter_m, h.length_m, h.width_m,
                      h.severity_fhwa, h.severity_astm, h.confidence, h.n_points, h.water_filled, h.resolution_m,
                      h.depth_spread_m, h.outline_wkt, h.artifact_id,
                      a.path AS artifact_path
               FROM pothole_history h LEFT JOIN artifacts a USING (artifact_id)
               WHERE (?::VARCHAR IS NULL OR h.route_id = ?) AND (?::DATE IS NULL OR h.survey_date >= ?)
               ORDER BY h.route_id, h.survey_date, h.survey_id, h.pothole_id""", [route_id, route_id, since, since])

    # ------------------------------------------------------------------ signs
    def previous_sign_survey(self, survey_id: str) -> str | None:
        """The latest earlier survey of the same route that has a sign inventory (even an empty one)."""
        rows = self.rows(
            f"""SELECT p.survey_id FROM surveys p JOIN surveys c ON p.route_id = c.route_id
                WHERE c.survey_id = ? AND p.survey_id <> c.survey_id AND p.survey_date < c.survey_date
                  AND p.survey_id IN (SELECT survey_id FROM ({_SIGN_RESULTS}))
                ORDER BY p.survey_date DESC LIMIT 1""", [survey_id])
        return rows[0]["survey_id"] if rows else None

    def latest_signs_artifact(self, survey_id: str) -> dict | None:
        """The survey's newest sign inventory (artifact_id, path): the one its `signs` rows came from."""
        rows = self.rows(f"SELECT * FROM ({_SIGN_RESULTS}) WHERE survey_id = ? ORDER BY finished_at DESC LIMIT 1",
                         [survey_id])
        return rows[0] if rows else None

    def record_sign_tracks(self, previous_survey: str, current_survey: str, run_id: str,
                           matches: list[dict]) -> dict[str, str]:
        """The comparison's rows in `sign_tracks` (previous_survey_id: the survey compared with): each current
        sign keeps its predecessor's track (kept, moved) or starts one (new); a previous sign not found again
        is a `missing` row of the current survey on its track. The previous survey's tracks are created on
        first use (status new, no previous survey). Returns sign id -> track id."""
        with self.write() as con:
            prev_tracks = dict(con.execute("SELECT sign_id, track_id FROM sign_tracks WHERE survey_id = ? "
                                           "AND sign_id IS NOT NULL", [previous_survey]).fetchall())
            if not prev_tracks:
                for (sid,) in con.execute("SELECT sign_id FROM signs WHERE survey_id = ?", [previous_survey]).fetchall():
                    prev_tracks[sid] = f"{previous_survey}:{sid}"
                    con.execute("INSERT INTO sign_tracks VALUES (?, ?, ?, ?, 'new', NULL, NULL, NULL, NULL)",
                                [prev_tracks[sid], previous_survey, sid, run_id])
            con.execute("DELETE FROM sign_tracks WHERE survey_id = ?", [current_survey])
            assigned = {}
            for m in matches:
                sid, prev = m.get("sign_id"), m.get("previous_sign_id")
                track = prev_tracks.get(prev) if prev is not None else None
                track = track or f"{current_survey}:{sid}"
                if sid is not None:
                    assigned[sid] = track
                con.execute("INSERT INTO sign_tracks VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                            [track, current_survey, sid, run_id, m["status"], m.get("distance_m"),
                             m.get("moved_threshold_m"), previous_survey, prev])
        return assigned

    # ------------------------------------------------------------------ garbage collection
    def lineage_edges(self) -> list[tuple[str, str]]:
        """Every (artifact_id, input_artifact_id) pair."""
        return self.query("SELECT artifact_id, input_artifact_id FROM lineage")[1]

    def current_results(self) -> list[dict]:
        """(survey_id, run_id, artifact_id) of every survey's current domain rows."""
        return self.rows(" UNION ".join(f"SELECT DISTINCT survey_id, run_id, artifact_id FROM {t}"
                                        for t in sorted(set(DOMAIN_TABLES.values()))))

    def latest_ok_flow_runs(self, keep: int) -> list[dict]:
        """flow_run_id, survey_id, recording_path of the `keep` newest ok flow runs per survey and flow."""
        return self.rows(
            """SELECT flow_run_id, survey_id, recording_path FROM (
                   SELECT *, row_number() OVER (PARTITION BY survey_id, flow ORDER BY started_at DESC) AS k
                   FROM flow_runs WHERE status = 'ok') WHERE k <= ?""", [keep])

    def surveys_before(self, cutoff) -> set[str]:
        """Surveys dated before `cutoff` (undated ones are never old)."""
        return {r["survey_id"] for r in self.rows(
            "SELECT survey_id FROM surveys WHERE survey_date IS NOT NULL AND survey_date < ?", [cutoff])}

    def flow_run_outputs(self, flow_run_ids: list[str]) -> list[dict]:
        """artifact_id and the run's survey_id of every output of the stage runs of these flow runs."""
        return self.rows(
            """SELECT o.artifact_id, r.survey_id FROM run_outputs o JOIN runs r USING (run_id)
               WHERE r.flow_run_id IN (SELECT unnest(?::VARCHAR[]))""", [flow_run_ids])

    def uncollected_artifacts(self) -> list[dict]:
        """artifact_id and path of every artifact of ours (not external) whose files are still kept."""
        return self.rows("SELECT artifact_id, path FROM artifacts WHERE NOT external AND collected_at IS NULL")

    def origin_flow_runs(self, run_ids: list[str]) -> set[str]:
        """The flow runs that computed these runs' outputs (for a cache hit, the run it reused)."""
        return {r["flow_run_id"] for r in self.rows(
            """SELECT coalesce(origin.flow_run_id, r.flow_run_id) AS flow_run_id
               FROM runs r LEFT JOIN runs origin ON origin.run_id = r.cached_from
               WHERE r.run_id IN (SELECT unnest(?::VARCHAR[]))""", [run_ids])}

    def uncollected_recordings(self) -> list[dict]:
        """flow_run_id and recording_path of finished flow runs whose recording is still kept."""
        return self.rows("""SELECT flow_run_id, recording_path FROM flow_runs
                            WHERE recording_path IS NOT NULL AND recording_collected_at IS NULL
                            AND status IN ('ok', 'failed', 'killed')""")

    def mark_collected(self, artifact_ids: list[str], flow_run_ids: list[str], when) -> None:
        """Artifacts whose files and flow runs whose recordings were deleted, at `when`."""
        with self.write() as con:
            if artifact_ids:
                con.execute("UPDATE artifacts SET collected_at = ? WHERE artifact_id IN (SELECT unnest(?::VARCHAR[]))",
                            [when, artifact_ids])
            if flow_run_ids:
                con.execute("UPDATE flow_runs SET recording_collected_at = ? "
                            "WHERE flow_run_id IN (SELECT unnest(?::VARCHAR[]))", [when, flow_run_ids])


def _version(con: duckdb.DuckDBPyConnection) -> int:
    exists = con.execute(
        "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_version'").fetchone()[0]
    if not exists:
        return 0
    return int(con.execute("SELECT coalesce(max(version), 0) FROM schema_version").fetchone()[0])


def _insert_row(con: duckdb.DuckDBPyConnection, table: str, row: dict) -> None:
    con.execute(f"INSERT INTO {table} ({', '.join(row)}) VALUES ({', '.join('?' * len(row))})", list(row.values()))


def _index_domain(con: duckdb.DuckDBPyConnection, survey_id: str, run_id: str,
                  outputs: list[tuple[str, str, Path]]) -> None:
    """Index the (kind, artifact_id, file) outputs that are domain tables as the survey's current rows."""
    for kind, artifact_id, file in outputs:
        if kind in DOMAIN_TABLES and Path(file).suffix == ".parquet":
            index_domain_rows(con, kind, survey_id, run_id, artifact_id, Path(file))


def to_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


if __name__ == "__main__":
    for p in install_extensions():
        print(f"installed DuckDB extension {p.stem}")
