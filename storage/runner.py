"""Executing stages with provenance: hash inputs, params and code; skip what is cached; write
outputs atomically into the store; index runs, artifacts and lineage in the catalog.

A `Session` is one flow run over one survey. With a store it records everything and keeps one
rerun recording; without one (store=None) it runs the same stages in a throwaway workspace, so
flows have a single code path whether or not the user asked for a catalog.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import time
import traceback
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from storage import provenance
from storage.atomic import atomic_dir, sha256_path
from storage.catalog import DOMAIN_TABLES, index_domain_rows, to_json
from storage.stage import NullRecorder, Stage, StageError, StageIO, canonical_json, params_dict
from storage.store import Store, artifact_stats


@dataclass(frozen=True)
class Artifact:
    artifact_id: str  # sha256 of the content
    path: Path
    kind: str = "file"
    name: str = ""


@dataclass
class StageResult:
    stage: str
    run_id: str
    status: str  # ok | cached
    outputs: dict[str, Artifact]
    metrics: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def cached(self) -> bool:
        return self.status == "cached"


def _now() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


def _new_id(prefix: str) -> str:
    return f"{prefix}-{datetime.now(UTC):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:8]}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _insert_run(con, run_id: str, session: Session, stage: str, key: dict, **columns) -> None:
    """One `runs` row with the provenance every run carries, plus `columns` (status, timings, ...)."""
    commit, dirty = provenance.git_state()
    row = {"run_id": run_id, "flow_run_id": session.flow_run_id, "survey_id": session.survey_id, "stage": stage,
           **key, "code_version": provenance.code_version(), "git_commit": commit, "git_dirty": dirty,
           "library_versions": to_json(provenance.library_versions()), "host": provenance.host(),
           "pid": os.getpid(), "started_at": _now(), **columns}
    con.execute(f"INSERT INTO runs ({', '.join(row)}) VALUES ({', '.join('?' * len(row))})", list(row.values()))


class Session:
    """One flow run: executes stages (cached when possible) and owns the run's recording."""

    def __init__(self, store: Store | None, survey_id: str, flow: str, args: dict | None, recording: bool):
        self.store = store
        self.survey_id = survey_id
        self.flow = flow
        self.flow_run_id = _new_id("flow")
        self.results: list[StageResult] = []
        self._stage_index = 0
        self._tmp: Path | None = None
        self.recorder: Any = NullRecorder()
        self.recording_path: Path | None = None
        if store is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="roadhealth-"))
            return
        self.catalog = store.catalog
        self._flows_lock = store.flows_lock(exclusive=False)
        self._flows_lock.__enter__()
        self._mark_dead_runs()
        with self.catalog.write() as con:
            con.execute("INSERT INTO flow_runs (flow_run_id, flow, survey_id, args, started_at, status) "
                        "VALUES (?, ?, ?, ?, ?, 'running')",
                        [self.flow_run_id, flow, survey_id, to_json(args or {}), _now()])
        if recording:
            from storage.recording import RerunRecorder

            self.recording_path = store.recording_path(survey_id, self.flow_run_id)
            self._recording_part = self.recording_path.with_name(self.recording_path.name + ".part")
            self.recorder = RerunRecorder(self._recording_part, recording_id=self.flow_run_id,
                                          world_prefix=f"world/{survey_id}")

    @classmethod
    @contextlib.contextmanager
    def open(cls, store: str | os.PathLike | Store | None, survey_id: str, survey_meta: dict | None = None,
             flow: str = "adhoc", args: dict | None = None, recording: bool = True):
        """Context manager; registers the survey, marks the flow run ok/failed on exit."""
        st = store if isinstance(store, Store) or store is None else Store(store)
        if st is not None:
            st.register_survey(survey_id, survey_meta or {})
        session = cls(st, survey_id, flow, args, recording)
        try:
            yield session
        except BaseException as exc:
            session.close("failed", f"{type(exc).__name__}: {exc}")
            raise
        session.close("ok")

    # ------------------------------------------------------------------ running stages
    def run(self, stage: Stage, params, inputs: dict[str, Artifact | Path | str], context: dict | None = None
            ) -> StageResult:
        """Run `stage` on `inputs` (artifacts from earlier runs, or external files)."""
        self._stage_index += 1
        params = params if params is not None else stage.default_params()
        if not isinstance(params, stage.params):
            raise StageError(f"{stage.name}: params must be {stage.params.__name__}, got {type(params).__name__}")
        missing = [n for n in stage.inputs if n not in inputs]
        if missing:
            raise StageError(f"{stage.name}: missing input(s) {', '.join(missing)}")
        if self.store is None:
            return self._run_ephemeral(stage, params, inputs, context)
        if hasattr(self.recorder, "set_stage"):
            self.recorder.set_stage(self._stage_index, stage.name)
        resolved = {name: self._resolve_input(name, value) for name, value in inputs.items()}
        pdict = params_dict(params)
        params_hash = hashlib.sha256(canonical_json(pdict).encode()).hexdigest()
        module = stage.fn.__module__
        code_hash = provenance.code_hash(module)
        input_ids = {name: art.artifact_id for name, art in sorted(resolved.items())}
        cache_key = hashlib.sha256(canonical_json(
            {"stage": stage.name, "params": params_hash, "inputs": input_ids, "code": code_hash,
             "context": context or {}}).encode()).hexdigest()

        key = {"params": to_json(pdict), "params_hash": params_hash, "input_ids": to_json(input_ids),
               "cache_key": cache_key, "code_hash": code_hash}
        hit = self._cache_lookup(cache_key)
        if hit is not None:
            return self._record_cache_hit(stage, hit, key)

        run_id = _new_id("run")
        with self.catalog.write() as con:
            _insert_run(con, run_id, self, stage.name, key, status="running")
        t0 = time.perf_counter()
        final_dir = self.store.stage_dir(self.survey_id, stage.name, cache_key)
        try:
            with atomic_dir(final_dir) as tmp:
                io = StageIO(inputs={n: a.path for n, a in resolved.items()}, outdir=tmp, rec=self.recorder,
                             context=dict(context or {}))
                stage.fn(io, params)
                absent = [n for n in stage.outputs if n not in io.outputs or not io.outputs[n].exists()]
                if absent:
                    raise StageError(f"{stage.name}: did not write output(s) {', '.join(absent)}")
                rel_outputs = {n: p.relative_to(tmp) for n, p in io.outputs.items()}
                hashes = {n: sha256_path(p) for n, p in io.outputs.items()}
                stats = {n: artifact_stats(p) for n, p in io.outputs.items()}
        except BaseException as exc:
            seconds = time.perf_counter() - t0
            message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            with self.catalog.write() as con:
                con.execute("UPDATE runs SET status='failed', error=?, finished_at=?, seconds=? WHERE run_id=?",
                            [f"{type(exc).__name__}: {message}\n{traceback.format_exc(limit=8)}", _now(),
                             seconds, run_id])
            if isinstance(exc, StageError | ValueError | OSError):
                raise StageError(f"{stage.name}: {message}") from exc
            raise
        seconds = time.perf_counter() - t0
        outputs = {n: Artifact(hashes[n], final_dir / rel, io.kinds.get(n, n), n) for n, rel in rel_outputs.items()}
        with self.catalog.write() as con:
            for name, art in outputs.items():
                fmt, nbytes, n_rows, n_points = stats[name]
                con.execute(
                    """INSERT INTO artifacts (artifact_id, run_id, survey_id, stage, name, kind, path, format,
                       bytes, n_rows, n_points, external) VALUES (?,?,?,?,?,?,?,?,?,?,?, false)
                       ON CONFLICT DO UPDATE SET path = excluded.path, collected_at = NULL
                       WHERE artifacts.collected_at IS NOT NULL""",
                    [art.artifact_id, run_id, self.survey_id, stage.name, name, art.kind,
                     self.store.relative(art.path), fmt, nbytes, n_rows, n_points])
                con.execute("INSERT INTO run_outputs VALUES (?, ?, ?)", [run_id, name, art.artifact_id])
                for in_name, in_id in input_ids.items():
                    con.execute("INSERT INTO lineage VALUES (?, ?, ?, ?)", [art.artifact_id, in_id, in_name, run_id])
            con.execute("UPDATE runs SET status='ok', finished_at=?, seconds=?, metrics=?, warnings=? WHERE run_id=?",
                        [_now(), seconds, to_json(io.metrics), to_json(io.warnings), run_id])
            self._index_domain(con, outputs, run_id)
        result = StageResult(stage.name, run_id, "ok", outputs, io.metrics, io.warnings, seconds)
        self.results.append(result)
        return result

    def _run_ephemeral(self, stage: Stage, params, inputs, context) -> StageResult:
        assert self._tmp is not None
        outdir = self._tmp / f"{self._stage_index:02d}-{stage.name}"
        paths = {n: (v.path if isinstance(v, Artifact) else Path(v)) for n, v in inputs.items()}
        for name, path in paths.items():
            if not path.exists():
                raise StageError(f"{stage.name}: input {name}: {path}: no such file")
        t0 = time.perf_counter()
        io = StageIO(inputs=paths, outdir=outdir, rec=self.recorder, context=dict(context or {}))
        outdir.mkdir(parents=True, exist_ok=True)
        stage.fn(io, params)
        absent = [n for n in stage.outputs if n not in io.outputs]
        if absent:
            raise StageError(f"{stage.name}: did not write output(s) {', '.join(absent)}")
        outputs = {n: Artifact("", p, io.kinds.get(n, n), n) for n, p in io.outputs.items()}
        result = StageResult(stage.name, "", "ok", outputs, io.metrics, io.warnings, time.perf_counter() - t0)
        self.results.append(result)
        return result

    def _resolve_input(self, name: str, value: Artifact | Path | str) -> Artifact:
        if isinstance(value, Artifact):
            return value
        return self.store.register_external(Path(value), self.survey_id, name)

    def _cache_lookup(self, cache_key: str) -> dict | None:
        rows = self.catalog.rows(
            """SELECT r.run_id, r.metrics, r.warnings, r.seconds, o.name, a.artifact_id, a.path, a.kind, a.bytes
               FROM runs r JOIN run_outputs o USING (run_id) JOIN artifacts a ON a.artifact_id = o.artifact_id
               WHERE r.cache_key = ? AND r.status = 'ok'
               ORDER BY r.finished_at DESC""", [cache_key])
        if not rows:
            return None
        run_id = rows[0]["run_id"]
        mine = [r for r in rows if r["run_id"] == run_id]
        outputs = {}
        for r in mine:
            path = self.store.root / r["path"]
            if not path.exists() or artifact_stats(path)[1] != r["bytes"]:
                return None  # artifact lost or damaged on disk: recompute
            outputs[r["name"]] = Artifact(r["artifact_id"], path, r["kind"], r["name"])
        return {"run_id": run_id, "outputs": outputs, "metrics": json.loads(mine[0]["metrics"] or "{}"),
                "warnings": json.loads(mine[0]["warnings"] or "[]")}

    def _record_cache_hit(self, stage, hit, key: dict) -> StageResult:
        run_id = _new_id("run")
        with self.catalog.write() as con:
            _insert_run(con, run_id, self, stage.name, key, status="cached", finished_at=_now(), seconds=0.0,
                        cached_from=hit["run_id"], metrics=to_json(hit["metrics"]), warnings=to_json(hit["warnings"]))
            for name, art in hit["outputs"].items():
                con.execute("INSERT INTO run_outputs VALUES (?, ?, ?)", [run_id, name, art.artifact_id])
            self._index_domain(con, hit["outputs"], run_id)
        self.recorder.text("log", f"{stage.name}: cache hit, outputs of {hit['run_id']} reused "
                                  f"(its recording holds what that run logged)")
        result = StageResult(stage.name, run_id, "cached", hit["outputs"], hit["metrics"], hit["warnings"])
        self.results.append(result)
        return result

    def _index_domain(self, con, outputs: dict[str, Artifact], run_id: str) -> None:
        for art in outputs.values():
            if art.kind in DOMAIN_TABLES and art.path.suffix == ".parquet":
                index_domain_rows(con, art.kind, self.survey_id, run_id, art.artifact_id, art.path)

    # ------------------------------------------------------------------ bookkeeping
    def _mark_dead_runs(self) -> None:
        """Runs left 'running' by a killed process on this host become 'killed' (their temp dirs are ignored)."""
        rows = self.catalog.rows("SELECT run_id, pid FROM runs WHERE status='running' AND host=?", [provenance.host()])
        dead = [r["run_id"] for r in rows if r["pid"] is None or not _pid_alive(int(r["pid"]))]
        if dead:
            with self.catalog.write() as con:
                for run_id in dead:
                    con.execute("UPDATE runs SET status='killed', error='process died before finishing' "
                                "WHERE run_id=?", [run_id])

    def close(self, status: str, error: str | None = None) -> None:
        if self.store is None:
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
            return
        rec_rel = None
        if self.recording_path is not None:
            self.recorder.close()
            os.replace(self._recording_part, self.recording_path)
            rec_rel = self.store.relative(self.recording_path)
        try:
            with self.catalog.write() as con:
                con.execute("UPDATE flow_runs SET status=?, error=?, finished_at=?, recording_path=? "
                            "WHERE flow_run_id=?", [status, error, _now(), rec_rel, self.flow_run_id])
        finally:
            self._flows_lock.__exit__(None, None, None)

    def summary(self) -> str:
        lines = [f"{'stage':<20} {'status':<7} {'seconds':>8}  run_id"]
        for r in self.results:
            lines.append(f"{r.stage:<20} {r.status:<7} {r.seconds:>8.2f}  {r.run_id}")
        return "\n".join(lines)
