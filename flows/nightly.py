"""`roadhealth nightly INBOX`: every drive folder in the inbox through its pipeline, then tracked against
the previous survey of its route. Rerunning is cheap (finished stages are cache hits) and one bad
drive does not stop the others; the exit status says whether all of them went through.

A drive folder (format in the README) has a `drive.json` and either a camera source (video /
frames / MCAP: the `survey` pipeline) or `"cloud": "<file>"` naming a point cloud that was
reconstructed elsewhere (the `potholes` pipeline).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from flows import pipelines
from flows.cli import param_option, store_option


def discover(inbox: Path) -> list[Path]:
    """Drive folders in the inbox (or the inbox itself), oldest survey first."""
    from storage.drive import read_drive
    from storage.stage import StageError

    if not inbox.is_dir():
        raise StageError(f"{inbox}: not a folder")
    drives = [inbox] if (inbox / "drive.json").exists() else sorted(p.parent for p in inbox.glob("*/drive.json"))
    dated = []
    for d in drives:
        try:
            drive = read_drive(d, require_json=True)
        except (StageError, ValueError):
            dated.append(("", d.name, d))  # surfaces as a failure when processed
            continue
        dated.append((str(drive.survey_date or ""), drive.survey_id, d))
    return [d for *_, d in sorted(dated)]


def process_drive(store, drive_dir: Path, params: dict | None = None) -> dict:
    """The drive's pipeline in one Session (one recording), then the comparison with the route's last survey."""
    from flows.compare import compare_surveys, previous_survey
    from storage.drive import read_drive
    from storage.runner import Session

    drive = read_drive(drive_dir, require_json=True)
    if drive.cloud:
        pipeline, sources = pipelines.POTHOLES, {"input": drive.cloud}
        # the drive's own word on its units, unless -p says otherwise
        own = {"units": drive.units, **({"crs": drive.crs} if drive.crs else {})}
        params = {**(params or {}), "pointcloud_import": {**own, **(params or {}).get("pointcloud_import", {})}}
    else:
        pipeline, sources = pipelines.SURVEY, {"drive": drive_dir}
    with Session.open(store, survey_id=drive.survey_id, survey_meta=drive.survey_meta(), flow="nightly",
                      args={"drive": str(drive_dir)}) as session:
        pipelines.run(session, pipeline, sources, params)
    out = {"results": session.results, "recording": session.recording_path,
           "previous": previous_survey(store, drive.survey_id)}
    if out["previous"]:
        out["comparison"] = compare_surveys(store, drive.survey_id, out["previous"], params)
    return out


def cmd_nightly(args) -> int:
    from storage.stage import StageError
    from storage.store import Store

    store = Store(args.store)
    params = pipelines.parse_params((pipelines.SURVEY, pipelines.POTHOLES, pipelines.COMPARE), args.param)
    drives = discover(args.inbox)
    if not drives:
        raise StageError(f"{args.inbox}: no drive folders (*/drive.json)")
    failures = 0
    for drive in drives:
        t0 = time.perf_counter()
        try:
            out = process_drive(store, drive, params)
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
        import storage.gc
        from flows.store_cmds import collect_garbage

        collect_garbage(store, storage.gc.GcPolicy(intermediates_days=args.gc_intermediates_days))
    return 1 if failures else 0


def register(sub) -> None:
    p = sub.add_parser("nightly", help="process every drive folder in an inbox and track potholes per route",
                       description=__doc__, epilog=pipelines.params_pointer(pipelines.SURVEY) + " Cloud drives run "
                       "the potholes pipeline: " + " -> ".join(s.name for s in pipelines.POTHOLES.steps) + ".")
    p.add_argument("inbox", type=Path, help="folder of drive folders (each with drive.json)")
    param_option(p, "Applies to every drive whose pipeline has that stage, and pothole_match.* to the comparisons.")
    p.add_argument("--gc", action="store_true", help="then collect superseded outputs (as `roadhealth gc`)")
    p.add_argument("--gc-intermediates-days", type=int, default=None, metavar="D",
                   help="with --gc: surveys older than D days keep only their results and recordings")
    store_option(p)
    p.set_defaults(func=cmd_nightly)
