"""Store sub-commands: import a cloud, query the catalog in SQL, trace lineage, open recordings."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from flows.cli import store_option
from storage.errors import StageError


def _catalog(store: Path, read_only: bool = True):
    """The store's catalog; for queries read-only, so a store on a read-only disk answers too."""
    from storage.catalog import Catalog

    path = Path(store) / "catalog.duckdb"
    if not path.exists():
        raise StageError(f"no catalog at {path}; run a flow with --store {store} first")
    return Catalog(path, read_only=read_only)


def cmd_import(args) -> int:
    from stages.potholes import pointcloud_import
    from storage.runner import Session

    params = pointcloud_import.STAGE.make_params({"units": args.units, "nan_policy": args.nan_policy,
                                                  "crs": args.crs or ""})
    if not Path(args.input).is_file():
        raise StageError(f"{args.input}: {'is a folder, not a point cloud file' if Path(args.input).is_dir() else 'no such file'}")
    with Session.open(args.store, survey_id=args.survey or "adhoc", flow="import",
                      survey_meta={"source_path": str(args.input)}, args={"input": str(args.input)},
                      replace_source=bool(args.survey or args.replace)) as session:
        result = session.run(pointcloud_import.STAGE, params, {"source": args.input})
    art = result.outputs["cloud"]
    print(f"{result.status}: {art.path}  ({result.metrics.get('n_points')} points, "
          f"units {result.metrics.get('units_assumed')} from {result.metrics.get('units_source')}, "
          f"CRS {result.metrics.get('crs') or 'none'})")
    print(f"artifact {art.artifact_id}   recording {session.recording_path}")
    return 0


def format_table(cols: list[str], rows: list[tuple], max_width: int = 48) -> str:
    def cell(v) -> str:
        s = "NULL" if v is None else (f"{v:.10g}" if isinstance(v, float) else str(v))  # 1e-7 deg, 1 mm at UTM sizes
        return s if len(s) <= max_width else s[: max_width - 1] + "…"

    cells = [[cell(v) for v in row] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


def cmd_sql(args) -> int:
    import duckdb

    if not args.query.strip().strip(";").strip():
        raise StageError("SQL: empty query; e.g. roadhealth sql \"SELECT * FROM potholes\"")
    try:
        cols, rows = _catalog(args.store).query(args.query, spatial=True)
    except duckdb.Error as exc:
        raise StageError(f"SQL: {str(exc).splitlines()[0]}") from None
    if args.csv:
        writer = csv.writer(sys.stdout)
        writer.writerow(cols)
        writer.writerows(rows)
    elif args.json:
        print(json.dumps([dict(zip(cols, r)) for r in rows], default=str, indent=1))
    else:
        print(format_table(cols, rows))
    return 0


def lineage_chain(catalog, ident: str) -> list[str]:
    """Lines describing how an artifact (or a run's outputs, or a pothole) came to be, back to sources."""
    hits = catalog.find_artifacts(ident)
    if not hits:
        raise StageError(f"no artifact, run or pothole matches {ident!r}")
    lines: list[str] = []
    seen: set[str] = set()

    def walk(artifact_id: str, depth: int) -> None:
        pad = "  " * depth
        art = catalog.artifact(artifact_id)
        size = f"{art['n_points']} points" if art["n_points"] is not None else (
            f"{art['n_rows']} rows" if art["n_rows"] is not None else f"{art['bytes']} bytes")
        lines.append(f"{pad}artifact {artifact_id[:16]}  {art['kind']} {art['path']} ({size})")
        if artifact_id in seen:
            return
        seen.add(artifact_id)
        if art["external"]:
            lines.append(f"{pad}  source file (sha256 {artifact_id})")
            return
        run = catalog.run(art["run_id"])
        lines.append(f"{pad}  <- run {run['run_id']} stage={run['stage']} status={run['status']} "
                     f"code={run['code_version']} finished={run['finished_at']}")
        lines.append(f"{pad}     params {run['params']}")
        for inp in catalog.run_inputs(artifact_id, run["run_id"]):
            lines.append(f"{pad}     input {inp['input_name']}:")
            walk(inp["input_artifact_id"], depth + 3)

    for hit in hits:
        walk(hit, 0)
    return lines


def cmd_snapshot(args) -> int:
    """A copy of the catalog to hold open as long as one likes (a notebook, a viewer) without
    keeping running flows from writing."""
    out = _catalog(args.store).snapshot(args.out)
    print(f"catalog snapshot at {out}; open it with duckdb.connect({str(out)!r}, read_only=True)")
    return 0


def cmd_lineage(args) -> int:
    print("\n".join(lineage_chain(_catalog(args.store), args.id)))
    return 0


def cmd_open(args) -> int:
    """Print a survey's latest recording(s) and open the viewer on them: native with a screen, the web viewer
    with --web; with --pothole, every survey of the pothole's track, the 3D view focused on it in each."""
    from storage.store import Store

    cat = _catalog(args.store)
    sightings = cat.pothole_track(args.survey, args.pothole) if args.pothole else []
    if args.pothole and not sightings:
        raise StageError(f"no pothole {args.pothole!r} in survey {args.survey!r}")
    surveys = [r["survey_id"] for r in sightings] or [args.survey]
    paths = []
    for survey in surveys:
        rows = cat.latest_recordings(survey, 1 if not args.all else 1000)
        if not rows and survey == args.survey:
            raise StageError(f"no recording for survey {args.survey!r} in {args.store}")
        paths += [str(Store(args.store).resolve(r)) for r in rows]
    if sightings:
        from storage.recording import focus_blueprint

        paths.append(str(focus_blueprint(sightings, paths)))
        for r in sightings:
            print(f"{r['survey_id']}:{r['pothole_id']}  {r['survey_date'] or ''}  "
                  f"{1000 * r['max_depth_m']:.0f} mm at ({r['x']:.3f}, {r['y']:.3f})")
    print("\n".join(paths))
    if args.no_viewer:
        return 0
    viewer = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    has_screen = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"
    if not Path(viewer).exists():
        print(f"(no rerun viewer here; on a machine with one: rerun {' '.join(paths)})")
    elif args.web:
        print("web viewer on http://localhost:9090 (Ctrl-C stops it)")
        return subprocess.call([viewer, "--web-viewer", *paths])
    elif has_screen:
        subprocess.Popen([viewer, *paths])
    else:
        print(f"(no screen here: roadhealth open {args.survey} --web, or on a machine with one: "
              f"rerun {' '.join(paths)})")
    return 0


def _megabytes(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def collect_garbage(store, policy, dry_run: bool = False):
    import storage.gc

    """`roadhealth gc`, printing one summary line (and with `dry_run` what would go)."""
    from storage.store import StoreBusy

    try:
        done = storage.gc.collect(store, policy, dry_run=dry_run)
    except StoreBusy as exc:
        raise StageError(str(exc)) from None
    verb = "would free" if dry_run else "freed"
    print(f"gc: {verb} {_megabytes(done.bytes)}: {len(done.folders)} stage folders ({len(done.artifacts)} artifacts), "
          f"{len(done.recordings)} recordings, {len(done.leftovers)} leftovers of killed runs; "
          f"{done.kept_artifacts} artifacts kept")
    if dry_run:
        for path in [*done.folders, *(p for _, p in done.recordings), *done.leftovers]:
            print(f"  {path}")
    return done


def cmd_gc(args) -> int:
    import storage.gc
    from storage.store import Store

    _catalog(args.store, read_only=False)
    policy = storage.gc.GcPolicy(keep_runs=args.keep_runs, intermediates_days=args.intermediates_days)
    collect_garbage(Store(args.store), policy, dry_run=args.dry_run)
    return 0


def register(sub) -> None:
    p = sub.add_parser("import", help="import a LAS/LAZ/PLY/PCD cloud into the store")
    p.add_argument("input", type=Path)
    p.add_argument("--survey", default=None, help="survey id (default adhoc; a different file under an existing "
                                                   "id is refused unless --survey or --replace)")
    p.add_argument("--replace", action="store_true", help="let this file replace the source of the survey of that id")
    p.add_argument("--units", default="auto", help="auto | m | cm | mm | ft | us-ft")
    p.add_argument("--nan-policy", default="drop", choices=("drop", "refuse"))
    p.add_argument("--crs", default=None, help="CRS of the input (EPSG:..., WKT; default: what the LAS/LAZ names)")
    store_option(p)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("sql", help="run SQL on the catalog and print the result")
    p.add_argument("query")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true")
    fmt.add_argument("--json", action="store_true")
    store_option(p)
    p.set_defaults(func=cmd_sql)

    p = sub.add_parser("snapshot", help="copy the catalog for long-running readers (notebooks, viewers)",
                       description=cmd_snapshot.__doc__)
    p.add_argument("out", type=Path, help="the copy to write (a .duckdb file)")
    store_option(p)
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("lineage", help="trace an artifact, run or pothole back to its source drive")
    p.add_argument("id", help="artifact id (or prefix), run id, or pothole id (SURVEY:POTHOLE)")
    store_option(p)
    p.set_defaults(func=cmd_lineage)

    p = sub.add_parser("open", help="open a survey's latest recording in the rerun viewer (native or --web)")
    p.add_argument("survey")
    p.add_argument("--all", action="store_true", help="all recordings of the survey")
    p.add_argument("--pothole", metavar="ID", help="every survey of this pothole's track, focused on it")
    p.add_argument("--web", action="store_true", help="the web viewer (http://localhost:9090) instead of a window")
    p.add_argument("--no-viewer", action="store_true", help="print the paths only")
    store_option(p)
    p.set_defaults(func=cmd_open)

    p = sub.add_parser("gc", help="delete superseded artifacts and recordings; results and their lineage stay",
                       description="Keeps every survey's current result with its whole lineage and the latest "
                                   "successful run of each flow; deletes the rest (catalog rows stay, marked collected).")
    p.add_argument("--keep-runs", type=int, default=1, metavar="N",
                   help="keep the outputs of each survey's latest N successful runs of every flow (default 1)")
    p.add_argument("--intermediates-days", type=int, default=None, metavar="D",
                   help="surveys older than D days keep only their results and recordings")
    p.add_argument("--dry-run", action="store_true", help="list what would go; delete nothing")
    store_option(p)
    p.set_defaults(func=cmd_gc)

