"""Garbage collection: years of nightly runs must not fill the disk, nor lose what the history needs.

What is kept:
- every survey's current domain result (its `potholes` and `sign_boxes` rows) and, through the
  lineage, every artifact it was computed from, back to the source drive;
- the outputs of each survey's latest `keep_runs` successful flow runs of every flow, with their
  inputs' lineage, so that rerunning the nightly job is all cache hits;
- the recordings of those flow runs, and of the runs that computed the current results;
- external sources (not ours to delete) and every catalog row: a collected artifact keeps its
  runs, lineage and metrics, and gets `collected_at`, so audit queries still answer.

With `intermediates_days`, surveys older than that many days keep only their domain results and
recordings; their intermediate clouds and frames are collected (a rerun recomputes them).

Deleting is crash-safe: a stage folder is renamed to a hidden `.gc-*` name before it is removed,
so no half-deleted folder ever looks complete, and the catalog is marked after the files are gone;
the next collection finishes whatever a killed one left. Flows hold a shared lock on the store for
their lifetime and collection an exclusive one, so nothing a running flow reads can vanish.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from storage.store import Store


@dataclass(frozen=True)
class GcPolicy:
    keep_runs: int = 1  # latest successful flow runs kept whole, per survey and flow
    intermediates_days: int | None = None  # surveys older than this keep only results and recordings


@dataclass
class GcPlan:
    folders: list[Path] = field(default_factory=list)  # stage output folders no kept artifact lives in
    recordings: list[tuple[str, Path]] = field(default_factory=list)  # (flow_run_id, .rrd)
    leftovers: list[Path] = field(default_factory=list)  # temp files of killed runs and collections
    artifacts: list[str] = field(default_factory=list)  # artifact ids to mark collected
    bytes: int = 0
    kept_artifacts: int = 0


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _closure(lineage: dict[str, list[str]], roots: set[str]) -> set[str]:
    seen, todo = set(roots), list(roots)
    while todo:
        for parent in lineage.get(todo.pop(), ()):
            if parent not in seen:
                seen.add(parent)
                todo.append(parent)
    return seen


def plan(store: Store, policy: GcPolicy = GcPolicy(), today: dt.date | None = None) -> GcPlan:
    """What a collection under `policy` would delete; reads the catalog and the disk only."""
    cat = store.catalog
    today = today or dt.date.today()
    lineage: dict[str, list[str]] = {}
    for child, parent in cat.lineage_edges():
        lineage.setdefault(child, []).append(parent)
    results = cat.current_results()
    kept_runs = cat.latest_ok_flow_runs(max(policy.keep_runs, 0))
    old_surveys: set[str] = set()
    if policy.intermediates_days is not None:
        old_surveys = cat.surveys_before(today - dt.timedelta(days=policy.intermediates_days))

    # Roots belong to the survey that uses them (a cache hit may reuse another survey's artifact).
    recent_outputs = cat.flow_run_outputs([r["flow_run_id"] for r in kept_runs])
    roots = {r["artifact_id"] for r in [*results, *recent_outputs] if r["survey_id"] not in old_surveys}
    keep = _closure(lineage, roots) | {r["artifact_id"] for r in results}

    artifacts = cat.uncollected_artifacts()
    kept_folders = {store.resolve(a["path"]).parent for a in artifacts if a["artifact_id"] in keep}
    out = GcPlan(kept_artifacts=sum(a["artifact_id"] in keep for a in artifacts))
    surveys_root = store.root / "surveys"
    for folder in sorted(surveys_root.glob("*/*/*")):
        if folder.name.startswith("."):
            out.leftovers.append(folder)
        elif folder.is_dir() and folder not in kept_folders:
            out.folders.append(folder)
    gone = set(out.folders)
    out.artifacts = [a["artifact_id"] for a in artifacts
                     if (a["artifact_id"] not in keep and store.resolve(a["path"]).parent in gone)
                     or not store.resolve(a["path"]).exists()]

    keep_recordings = {r["flow_run_id"] for r in kept_runs}
    keep_recordings |= cat.origin_flow_runs([r["run_id"] for r in results])
    for r in cat.uncollected_recordings():
        path = store.resolve(r["recording_path"])
        if r["flow_run_id"] not in keep_recordings:
            out.recordings.append((r["flow_run_id"], path))
    out.leftovers += sorted((store.root / "recordings").glob("*/*.rrd.part"))
    out.bytes = sum(_size(p) for p in [*out.folders, *out.leftovers] if p.exists())
    out.bytes += sum(_size(p) for _, p in out.recordings if p.exists())
    return out


def _remove(path: Path) -> None:
    """A folder is hidden first, so a collection killed halfway leaves a leftover, never a partial result."""
    if path.is_dir() and not path.name.startswith("."):
        hidden = path.with_name(f".gc-{path.name}.{os.getpid()}")
        os.replace(path, hidden)
        path = hidden
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def collect(store: Store, policy: GcPolicy = GcPolicy(), dry_run: bool = False) -> GcPlan:
    """Delete what `plan` finds, under the store's exclusive flow lock; returns the plan carried out."""
    with store.flows_lock(exclusive=True):
        todo = plan(store, policy)
        if dry_run:
            return todo
        for path in [*todo.leftovers, *todo.folders, *(p for _, p in todo.recordings)]:
            _remove(path)
        now = dt.datetime.now(dt.UTC).replace(tzinfo=None)
        store.catalog.mark_collected(todo.artifacts, [f for f, _ in todo.recordings], now)
        return todo
