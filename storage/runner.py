"""Executing stages with provenance: hash inputs, params and code; skip what is cached; write
outputs atomically into the store; index runs, artifacts and lineage in the catalog.

A `Session` is one flow run over one survey. With a store it records everything and keeps one
rerun recording; without one (store=None) it runs the same stages in a throwaway workspace, so
flows have a single code path whether or not the user asked for a catalog.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import shutil
import tempfile
import time
import traceback
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from storage import provenance
from storage.artifact import Artifact, StageResult
from storage.atomic import atomic_dir, sha256_path
from storage.catalog import CatalogBusy, to_json
from storage.errors import StoreError, one_line, stops_kept
from storage.stage import NullRecorder, Stage, StageError, StageIO, canonical_json, params_dict
from storage.store import Store, artifact_stats

__all__ = ["Artifact", "Session", "StageResult"]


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


# A throwaway workspace is named after its process, so the next one can remove it if that process died.
_WORKSPACE_PREFIX = "roadhealth-"
_WORKSPACE_NAME = re.compile(rf"^{_WORKSPACE_PREFIX}(\d+)-")


def sweep_dead_workspaces(tmpdir: str | os.PathLike | None = None) -> list[Path]:
    """Remove throwaway workspaces whose process is gone (killed runs without a store)."""
    removed = []
    root = Path(tmpdir or tempfile.gettempdir())
    with contextlib.suppress(OSError):
        for path in root.glob(f"{_WORKSPACE_PREFIX}*"):
            m = _WORKSPACE_NAME.match(path.name)
            if m and path.is_dir() and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                shutil.rmtree(path, ignore_errors=True)
                removed.append(path)
    return removed


def _disk_full(exc: BaseException) -> bool:
    return (isinstance(exc, OSError) and exc.errno == errno.ENOSPC) or "No space left on device" in str(exc)


def _call(stage: Stage, io: StageIO, params) -> None:
    """The stage's own code, stored run or not; an interrupt that native code in it re-raised as its own error
    is the interrupt again, so the run ends killed."""
    with stops_kept():
        stage.fn(io, params)


def _closing_status(exc: BaseException) -> str:
    """How a flow run that raised ends: interrupted or asked to exit is 'killed', the rest 'failed'."""
    return "killed" if isinstance(exc, KeyboardInterrupt | SystemExit) else "failed"


def _run_row(run_id: str, session: Session, stage: str, key: CacheKey, **columns) -> dict:
    """One `runs` row with the provenance every run carries, plus `columns` (status, timings, ...)."""
    commit, dirty = provenance.git_state()
    return {"run_id": run_id, "flow_run_id": session.flow_run_id, "survey_id": session.survey_id, "stage": stage,
            **key.columns(), "code_version": provenance.code_version(), "git_commit": commit, "git_dirty": dirty,
            "library_versions": to_json(provenance.library_versions()), "host": provenance.host(),
            "pid": os.getpid(), "started_at": _now(), **columns}


@dataclass(frozen=True)
class CacheKey:
    """What identifies a stage run: its params, input artifacts and code; equal keys, equal outputs."""

    params: dict
    params_hash: str
    input_ids: dict[str, str]
    code_hash: str
    cache_key: str

    def columns(self) -> dict:
        return {"params": to_json(self.params), "params_hash": self.params_hash,
                "input_ids": to_json(self.input_ids), "cache_key": self.cache_key, "code_hash": self.code_hash}


@dataclass
class _Outputs:
    """What a successful stage function left in the store: artifacts and their file stats."""

    artifacts: dict[str, Artifact]
    stats: dict[str, tuple]
    metrics: dict[str, Any]
    warnings: list[str]


class Session:
    """One flow run: executes stages (cached when possible) and owns the run's recording."""

    def __init__(self, store: Store | None, survey_id: str, flow: str, args: dict | None, recording: bool):
        self.store = store
        self.survey_id = survey_id
        self.flow = flow
        self.flow_run_id = _new_id("flow")
        self.results: list[StageResult] = []
        self._stage_index = 0
        self._open_run: str | None = None  # a stage run whose row is 'running'
        self._tmp: Path | None = None
        self.recorder: Any = NullRecorder()
        self.recording_path: Path | None = None
        if store is None:
            sweep_dead_workspaces()
            self._tmp = Path(tempfile.mkdtemp(prefix=f"{_WORKSPACE_PREFIX}{os.getpid()}-"))
            return
        self.catalog = store.catalog
        self._flows_lock = store.flows_lock(exclusive=False)
        self._flows_lock.__enter__()
        try:
            # Runs left 'running' by a killed process on this host become 'killed' (their temp dirs are ignored).
            self.catalog.mark_dead_runs(provenance.host(), _pid_alive)
            self.catalog.insert_flow_run(self.flow_run_id, flow, survey_id, args or {}, _now(),
                                         host=provenance.host(), pid=os.getpid())
        except BaseException:
            self._flows_lock.__exit__(None, None, None)
            raise
        if recording:
            from storage.recording import RerunRecorder

            self.recording_path = store.recording_path(survey_id, self.flow_run_id)
            self._recording_part = self.recording_path.with_name(self.recording_path.name + ".part")
            self.recorder = RerunRecorder(self._recording_part, recording_id=self.flow_run_id,
                                          world_prefix=f"world/{survey_id}", title=f"{flow} {survey_id}")

    @classmethod
    @contextlib.contextmanager
    def open(cls, store: str | os.PathLike | Store | None, survey_id: str, survey_meta: dict | None = None,
             flow: str = "adhoc", args: dict | None = None, recording: bool = True, replace_source: bool = False):
        """Context manager; registers the survey, marks the flow run ok/failed/killed on exit.

        A survey that cannot be registered (a bad id, another source under this id) still leaves a
        failed flow run, so every attempt shows in `flow_runs`. `replace_source` lets another source
        file take over an existing survey id (the user named the id, or asked to replace).
        """
        st = store if isinstance(store, Store) or store is None else Store(store)
        if st is not None:
            try:
                st.register_survey(survey_id, survey_meta or {}, replace_source=replace_source)
            except Exception as exc:
                if not isinstance(exc, CatalogBusy):  # held by another process: not worth a second wait
                    record_failed_flow_run(st, flow, survey_id, args, exc)
                raise
        session = cls(st, survey_id, flow, args, recording)
        try:
            yield session
        except BaseException as exc:
            # Closing must not hide why the run ended; if the catalog cannot take the row now (held
            # by another process: not worth a second wait; a disk still full), the next run on this
            # host marks it 'killed'.
            with contextlib.suppress(Exception):
                session.close(_closing_status(exc), f"{type(exc).__name__}: {one_line(exc)}",
                              catalog=not isinstance(exc, CatalogBusy), discard_recording=_disk_full(exc))
            raise
        session.close("ok")

    @contextlib.contextmanager
    def recording_under(self, scope: str, max_points: int = 100_000):
        """Stages run in this block log under `scope` (e.g. "chunks/003"), clouds decimated to `max_points`."""
        from storage.stage import ScopedRecorder

        base = self.recorder
        self.recorder = ScopedRecorder(base, scope, max_points)
        try:
            yield
        finally:
            self.recorder = base

    # ------------------------------------------------------------------ running stages
    def run(self, stage: Stage, params, inputs: dict[str, Artifact | Path | str]) -> StageResult:
        """Run `stage` on `inputs` (artifacts from earlier runs, or external files)."""
        self._stage_index += 1
        params = self._check_call(stage, params, inputs)
        if self.store is None:
            return self._run_ephemeral(stage, params, inputs)
        if hasattr(self.recorder, "set_stage"):
            self.recorder.set_stage(self._stage_index, stage.name)
        resolved = {name: self._resolve_input(name, value) for name, value in inputs.items()}
        key = self._cache_key(stage, params, resolved)
        hit = self._cache_lookup(key.cache_key)
        if hit is not None:
            return self._record_cache_hit(stage, hit, key)
        run_id = _new_id("run")
        self.catalog.insert_run(_run_row(run_id, self, stage.name, key, status="running"))
        self._open_run = run_id
        t0 = time.perf_counter()
        try:
            out = self._execute(stage, params, resolved, key)
        except BaseException as exc:
            self._record_failure(stage, run_id, exc, time.perf_counter() - t0)
            raise
        return self._record_success(stage, run_id, key, out, time.perf_counter() - t0)

    @staticmethod
    def _check_call(stage: Stage, params, inputs: dict) -> Any:
        """The params to run with (the defaults for None); a StageError for wrong params or missing inputs."""
        params = params if params is not None else stage.default_params()
        if not isinstance(params, stage.params):
            raise StageError(f"{stage.name}: params must be {stage.params.__name__}, got {type(params).__name__}")
        missing = [n for n in stage.inputs if n not in inputs]
        if missing:
            raise StageError(f"{stage.name}: missing input(s) {', '.join(missing)}")
        return params

    @staticmethod
    def _cache_key(stage: Stage, params, resolved: dict[str, Artifact]) -> CacheKey:
        """Hash of the stage name, params, input artifact ids and the stage's code."""
        pdict = params_dict(params)
        params_hash = hashlib.sha256(canonical_json(pdict).encode()).hexdigest()
        code_hash = provenance.code_hash(stage.fn.__module__)
        input_ids = {name: art.artifact_id for name, art in sorted(resolved.items())}
        cache_key = hashlib.sha256(canonical_json(
            {"stage": stage.name, "params": params_hash, "inputs": input_ids, "code": code_hash}).encode()).hexdigest()
        return CacheKey(pdict, params_hash, input_ids, code_hash, cache_key)

    def _execute(self, stage: Stage, params, resolved: dict[str, Artifact], key: CacheKey) -> _Outputs:
        """Call the stage function in a temp folder that becomes its store folder only if it succeeds."""
        final_dir = self.store.stage_dir(self.survey_id, stage.name, key.cache_key)
        with atomic_dir(final_dir) as tmp:
            io = StageIO(inputs={n: a.path for n, a in resolved.items()}, outdir=tmp, rec=self.recorder)
            _call(stage, io, params)
            absent = [n for n in stage.outputs if n not in io.outputs or not io.outputs[n].exists()]
            if absent:
                raise StageError(f"{stage.name}: did not write output(s) {', '.join(absent)}")
            rel_outputs = {n: p.relative_to(tmp) for n, p in io.outputs.items()}
            hashes = {n: sha256_path(p) for n, p in io.outputs.items()}
            stats = {n: artifact_stats(p) for n, p in io.outputs.items()}
        artifacts = {n: Artifact(hashes[n], final_dir / rel, io.kinds.get(n, n), n) for n, rel in rel_outputs.items()}
        return _Outputs(artifacts, stats, io.metrics, io.warnings)

    def _record_failure(self, stage: Stage, run_id: str, exc: BaseException, seconds: float) -> None:
        """Mark the run failed (killed when interrupted) with the error and a short trace; expected
        errors become one-line StageErrors. If the catalog cannot take the row now, the next run does."""
        message = one_line(exc)
        if not isinstance(exc, CatalogBusy):
            with contextlib.suppress(Exception):
                self.catalog.fail_run(run_id, f"{type(exc).__name__}: {message}\n{traceback.format_exc(limit=8)}",
                                      _now(), seconds, status=_closing_status(exc))
                self._open_run = None
        if isinstance(exc, StageError | ValueError | OSError) and not isinstance(exc, StoreError):
            raise StageError(f"{stage.name}: {message}") from exc

    def _record_success(self, stage: Stage, run_id: str, key: CacheKey, out: _Outputs, seconds: float) -> StageResult:
        """Index the outputs, their lineage and the domain rows, and mark the run ok."""
        rows = {}
        for name, art in out.artifacts.items():
            fmt, nbytes, n_rows, n_points = out.stats[name]
            rows[name] = {"artifact_id": art.artifact_id, "kind": art.kind, "path": self.store.relative(art.path),
                          "format": fmt, "bytes": nbytes, "n_rows": n_rows, "n_points": n_points, "file": art.path}
        self.catalog.finish_run(run_id, self.survey_id, stage.name, rows, key.input_ids, _now(), seconds,
                                out.metrics, out.warnings)
        self._open_run = None
        result = StageResult(stage.name, run_id, "ok", out.artifacts, out.metrics, out.warnings, seconds)
        self.results.append(result)
        return result

    def _run_ephemeral(self, stage: Stage, params, inputs) -> StageResult:
        assert self._tmp is not None
        outdir = self._tmp / f"{self._stage_index:02d}-{stage.name}"
        paths = {n: (v.path if isinstance(v, Artifact) else Path(v)) for n, v in inputs.items()}
        for name, path in paths.items():
            if not path.exists():
                raise StageError(f"{stage.name}: input {name}: {path}: no such file")
        t0 = time.perf_counter()
        io = StageIO(inputs=paths, outdir=outdir, rec=self.recorder)
        outdir.mkdir(parents=True, exist_ok=True)
        _call(stage, io, params)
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
        """The outputs of an earlier ok run with this key, if all are still on disk and intact."""
        hit = self.catalog.cache_hit(cache_key)
        if hit is None:
            return None
        outputs = {}
        for r in hit["outputs"]:
            path = self.store.root / r["path"]
            if not path.exists() or artifact_stats(path)[1] != r["bytes"]:
                return None  # artifact lost or damaged on disk: recompute
            outputs[r["name"]] = Artifact(r["artifact_id"], path, r["kind"], r["name"])
        return {**hit, "outputs": outputs}

    def _record_cache_hit(self, stage, hit, key: CacheKey) -> StageResult:
        run_id = _new_id("run")
        row = _run_row(run_id, self, stage.name, key, status="cached", finished_at=_now(), seconds=0.0,
                       cached_from=hit["run_id"], metrics=to_json(hit["metrics"]), warnings=to_json(hit["warnings"]))
        self.catalog.record_cache_hit(row, self.survey_id, [(name, art.artifact_id, art.kind, art.path)
                                                            for name, art in hit["outputs"].items()])
        self.recorder.text("log", f"{stage.name}: cache hit, outputs of {hit['run_id']} reused "
                                  f"(its recording holds what that run logged)")
        result = StageResult(stage.name, run_id, "cached", hit["outputs"], hit["metrics"], hit["warnings"])
        self.results.append(result)
        return result

    # ------------------------------------------------------------------ bookkeeping
    def close(self, status: str, error: str | None = None, catalog: bool = True,
              discard_recording: bool = False) -> None:
        """Finish the recording and the flow run's row (and a stage run's still open); `catalog=False`
        leaves the rows to the next run. `discard_recording` frees a full disk for the rows first."""
        if self.store is None:
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
            return
        try:
            rec_rel = None
            if self.recording_path is not None and discard_recording:
                with contextlib.suppress(Exception):
                    self.recorder.close()
                self._recording_part.unlink(missing_ok=True)
                error = f"{error}; its recording was discarded to free the disk"
            elif self.recording_path is not None:
                try:
                    self.recorder.close()
                    os.replace(self._recording_part, self.recording_path)
                    rec_rel = self.store.relative(self.recording_path)
                except OSError as exc:  # a full disk loses the recording, not the run's row
                    self._recording_part.unlink(missing_ok=True)
                    error = error or f"recording lost: {one_line(exc)}"
                    status = "failed"
            if catalog:
                if self._open_run is not None:
                    self.catalog.fail_run(self._open_run, error or status, _now(), 0.0, status=status)
                    self._open_run = None
                self.catalog.finish_flow_run(self.flow_run_id, status, error, _now(), rec_rel)
        finally:
            self._flows_lock.__exit__(None, None, None)

    def summary(self) -> str:
        lines = [f"{'stage':<20} {'status':<7} {'seconds':>8}  run_id"]
        for r in self.results:
            lines.append(f"{r.stage:<20} {r.status:<7} {r.seconds:>8.2f}  {r.run_id}")
        return "\n".join(lines)


def record_failed_flow_run(store: Store, flow: str, survey_id: str | None, args: dict | None,
                           exc: BaseException) -> str | None:
    """A flow run that failed before its session could start (bad drive, bad survey id), as a row."""
    flow_run_id = _new_id("flow")
    try:
        store.catalog.insert_flow_run(flow_run_id, flow, survey_id, args or {}, _now(), host=provenance.host(),
                                      pid=os.getpid(), status="failed", error=f"{type(exc).__name__}: {one_line(exc)}")
    except Exception:
        return None  # the catalog itself is what failed; the error still reaches the user
    return flow_run_id
