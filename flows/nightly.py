"""`roadhealth nightly INBOX`: every drive folder in the inbox through its job, then tracked against
the previous survey of its route. Rerunning is cheap (finished stages are cache hits) and one bad
drive does not stop the others; the exit status says whether all of them went through.

A drive folder has a `drive.json` (survey_id, route_id, survey_date, camera_height_m, camera_pitch_deg,
intrinsics, ...) and either a camera source (video / frames / MCAP: the survey job) or
`"cloud": "<file>"` naming a point cloud that was reconstructed elsewhere (the pothole job).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import storage.gc
from storage.stage import StageError
from storage.store import Store


def read_drive(drive_dir: Path) -> dict:
    path = drive_dir / "drive.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StageError(f"{path}: unreadable drive.json ({exc})") from None
    if not isinstance(meta, dict) or "survey_id" not in meta:
        raise StageError(f"{path}: drive.json needs at least a survey_id")
    return meta


def discover(inbox: Path) -> list[Path]:
    """Drive folders in the inbox (or the inbox itself), oldest survey first."""
    if not inbox.is_dir():
        raise StageError(f"{inbox}: not a folder")
    drives = [inbox] if (inbox / "drive.json").exists() else sorted(p.parent for p in inbox.glob("*/drive.json"))
    dated = []
    for d in drives:
        try:
            meta = read_drive(d)
        except StageError:
            dated.append(("", d.name, d))  # surfaces as a failure when processed
            continue
        dated.append((str(meta.get("survey_date", "")), str(meta["survey_id"]), d))
    return [d for *_, d in sorted(dated)]


def run_cloud_drive(session, drive_dir: Path, meta: dict) -> None:
    from flows.potholes import detect_potholes
    from stages.potholes import pointcloud_import

    imported = session.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(units=meta.get("units", "auto")),
                           {"source": drive_dir / meta["cloud"]})
    detect_potholes(session, imported.outputs["cloud"])


def run_camera_drive(session, drive_dir: Path, meta: dict) -> None:
    from flows.survey import SurveyOptions, run_survey

    run_survey(session, drive_dir, SurveyOptions(), meta)


def process_drive(store: Store, drive_dir: Path) -> dict:
    """The drive's job in one Session (one recording), then the comparison with the route's last survey."""
    from flows.compare import compare_surveys, previous_survey
    from storage.runner import Session

    meta = read_drive(drive_dir)
    survey_id = meta["survey_id"]
    survey_meta = {k: meta[k] for k in ("route_id", "survey_date", "camera_height_m") if k in meta}
    if meta.get("cloud"):
        survey_meta["source_path"] = str(drive_dir / meta["cloud"])
    job = run_cloud_drive if meta.get("cloud") else run_camera_drive
    with Session.open(store, survey_id=survey_id, survey_meta=survey_meta, flow="nightly",
                      args={"drive": str(drive_dir)}) as session:
        job(session, drive_dir, meta)
    out = {"results": session.results, "recording": session.recording_path,
           "previous": previous_survey(store, survey_id)}
    if out["previous"]:
        out["comparison"] = compare_surveys(store, survey_id, out["previous"])
    return out


def cmd_nightly(args) -> int:
    store = Store(args.store)
    drives = discover(args.inbox)
    if not drives:
        raise StageError(f"{args.inbox}: no drive folders (*/drive.json)")
    failures = 0
    for drive in drives:
        t0 = time.perf_counter()
        try:
            out = process_drive(store, drive)
        except (StageError, ValueError, OSError) as exc:
            failures += 1
            print(f"FAILED {drive.name}: {str(exc).splitlines()[0]}", file=sys.stderr)
            continue
        stages = [r.status for r in out.get("results", [])]
        line = f"ok     {drive.name}: {len(stages)} stages ({stages.count('cached')} cached) in {time.perf_counter() - t0:.1f} s"
        if out.get("comparison"):
            m = out["comparison"]["result"].metrics
            line += f"; vs {out['previous']}: {m['n_matched']} tracked, {m['n_new']} new, {m['n_gone']} gone"
        print(line, flush=True)
    print(f"{len(drives) - failures} of {len(drives)} drive(s) processed into {store.root}")
    if args.gc:
        from flows.store_cmds import collect_garbage

        collect_garbage(store, storage.gc.GcPolicy(intermediates_days=args.gc_intermediates_days))
    return 1 if failures else 0


def register(sub) -> None:
    p = sub.add_parser("nightly", help="process every drive folder in an inbox and track potholes per route")
    p.add_argument("inbox", type=Path, help="folder of drive folders (each with drive.json)")
    p.add_argument("--gc", action="store_true", help="then collect superseded outputs (as `roadhealth gc`)")
    p.add_argument("--gc-intermediates-days", type=int, default=None, metavar="D",
                   help="with --gc: surveys older than D days keep only their results and recordings")
    p.set_defaults(func=cmd_nightly)
