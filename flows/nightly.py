"""`roadhealth nightly INBOX`: every drive folder in the inbox through its pipeline, then tracked against
the previous survey of its route. Rerunning is cheap (finished stages are cache hits) and one bad
drive does not stop the others; the exit status says whether all of them went through.

A drive folder (format in the README) has a `drive.json` and either a camera source (video /
frames / MCAP: the `survey` pipeline) or `"cloud": "<file>"` naming a point cloud that was
reconstructed elsewhere (the `potholes` pipeline).

With `--workers N` (local processes) or `--executor ray` the drives' pipelines run at once, and
each route's surveys are compared in date order as soon as they and the route's earlier drives
are through, so the potholes and tracks are those of the serial run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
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
        except Exception:
            dated.append(("", d.name, d))  # surfaces as a failure when processed
            continue
        dated.append((str(drive.survey_date or ""), drive.survey_id, d))
    return [d for *_, d in sorted(dated)]


def run_drive(store, drive_dir: Path, params: dict | None = None) -> dict:
    """The drive's pipeline in one Session (one recording)."""
    from storage.drive import read_drive
    from storage.runner import Session, record_failed_flow_run

    try:
        drive = read_drive(drive_dir, require_json=True)
    except Exception as exc:  # no session yet: the failure still gets its flow run
        record_failed_flow_run(store, "nightly", None, {"drive": str(drive_dir)}, exc)
        raise
    if drive.cloud:
        pipeline, sources = pipelines.POTHOLES, {"input": drive.cloud}
        # the drive's own word on its units and CRS, unless -p says otherwise
        own = {"units": drive.units, **({"crs": drive.crs} if drive.crs else {})}
        params = {**(params or {}), "pointcloud_import": {**own, **(params or {}).get("pointcloud_import", {})}}
    else:
        pipeline, sources = pipelines.SURVEY, {"drive": drive_dir}
    with Session.open(store, survey_id=drive.survey_id, survey_meta=drive.survey_meta(), flow="nightly",
                      args={"drive": str(drive_dir)}, replace_source=True) as session:  # drive.json names the id
        pipelines.run(session, pipeline, sources, params)
    return {"survey_id": drive.survey_id, "results": session.results, "recording": session.recording_path}


def compare_drive(store, survey_id: str, params: dict | None = None) -> dict:
    """The comparison of a processed survey with its route's previous survey, when it has one."""
    from flows.compare import compare_surveys, previous_survey

    out = {"previous": previous_survey(store, survey_id)}
    if out["previous"]:
        out["comparison"] = compare_surveys(store, survey_id, out["previous"], params)
    return out


# ---------------------------------------------------------------------------------------- the schedule
# Tasks run where the executor puts them (flows/executors.py): they take the store's path and hand
# back plain values, and a failure a drive can cause comes back as its one-line message.
def drive_task(store_root: str, drive_dir: str, params: dict | None) -> dict:
    from storage.store import Store

    t0 = time.perf_counter()
    try:
        out = run_drive(Store(store_root), Path(drive_dir), params)
    except Exception as exc:  # whatever one drive causes is that drive's failure, recorded on its flow run
        return {"error": failure_line(exc)}
    return {"survey_id": out["survey_id"], "stages": [r.status for r in out["results"]],
            "seconds": time.perf_counter() - t0}


def compare_task(store_root: str, survey_id: str, params: dict | None) -> dict:
    from storage.store import Store

    t0 = time.perf_counter()
    try:
        out = compare_drive(Store(store_root), survey_id, params)
    except Exception as exc:  # a failed comparison is its drive's failure; the compare flow run records it
        return {"error": failure_line(exc)}
    metrics = out["comparison"]["result"].metrics if out.get("comparison") else None
    return {"previous": out["previous"], "seconds": time.perf_counter() - t0,
            "metrics": {k: metrics[k] for k in ("n_matched", "n_new", "n_gone")} if metrics else None}


def failure_line(exc: BaseException) -> str:
    """One line for a drive's failure; an error no check of ours expected also names its type."""
    from storage.errors import one_line
    from storage.stage import StageError

    expected = isinstance(exc, StageError | ValueError | OSError | LookupError)
    return f"{'' if expected else type(exc).__name__ + ': '}{one_line(exc)}"


@dataclass
class DriveJob:
    """One drive of the night: where it is, its route and survey (when drive.json says), what became of it."""

    folder: Path
    route: str | None = None
    survey_id: str | None = None
    outcome: dict = field(default_factory=dict)


def plan(drives: list[Path]) -> tuple[list[DriveJob], dict[object, list[DriveJob]]]:
    """The drives (oldest first) and their chains: a route's drives in date order. A drive without a
    route, or whose drive.json cannot be read, is a chain of its own."""
    from storage.drive import read_drive
    from storage.stage import StageError

    jobs, chains = [], {}
    for folder in drives:
        job = DriveJob(folder)
        try:
            drive = read_drive(folder, require_json=True)
            job.route, job.survey_id = drive.route_id, drive.survey_id
        except (StageError, ValueError):
            pass
        jobs.append(job)
        chains.setdefault(job.route if job.route is not None else ("alone", folder), []).append(job)
    return jobs, chains


def run_night(ex, store_root: Path, drives: list[Path], params: dict | None, report=None) -> list[DriveJob]:
    """Every drive's pipeline on the executor, then each route's comparisons in date order.

    A survey is compared once its pipeline and the comparisons of its route's earlier drives are
    done, so each comparison sees what it would in the serial run: the previous survey's potholes and
    tracks. Two drive folders of one survey run one after the other. `report(job)` is called as each
    drive finishes.
    """
    import concurrent.futures as cf

    from flows.executors import InProcess

    jobs, chains = plan(drives)
    root = str(store_root)
    running: dict[cf.Future, tuple[str, DriveJob]] = {}
    busy_surveys: set[str] = set()
    waiting = list(jobs)
    piped: dict[int, dict] = {}  # id(job) -> its pipeline's outcome
    heads = {key: 0 for key in chains}  # the next drive of each chain to compare
    comparing: set[object] = set()

    def submit(fn, *task_args):
        if isinstance(ex, InProcess):
            return ex.submit(fn, *task_args)
        try:
            return ex.submit(fn, *task_args)
        except Exception as exc:  # a pool that lost a worker takes no more tasks: each fails with its reason
            future = cf.Future()
            future.set_exception(exc)
            return future

    def start_pipelines():
        for job in list(waiting):
            if job.survey_id is None or job.survey_id not in busy_surveys:
                waiting.remove(job)
                if job.survey_id is not None:
                    busy_surveys.add(job.survey_id)
                running[submit(drive_task, root, str(job.folder), params)] = ("drive", job)

    def advance(key):
        chain = chains[key]
        while key not in comparing and heads[key] < len(chain) and id(chain[heads[key]]) in piped:
            job = chain[heads[key]]
            if "error" in piped[id(job)]:
                heads[key] += 1
                finish(job, piped[id(job)])
                continue
            comparing.add(key)
            running[submit(compare_task, root, job.survey_id, params)] = ("compare", job)

    def finish(job, outcome):
        job.outcome = outcome
        if report is not None:
            report(job)

    key_of = {id(job): key for key, chain in chains.items() for job in chain}
    start_pipelines()
    for key in chains:
        advance(key)
    while running:
        done, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
        for future in done:
            what, job = running.pop(future)
            try:
                outcome = future.result()
            except Exception as exc:  # the worker itself failed (died, lost its node): this drive fails alone
                outcome = {"error": f"worker failed: {failure_line(exc)}"}
            key = key_of[id(job)]
            if what == "drive":
                busy_surveys.discard(job.survey_id)
                piped[id(job)] = outcome
                start_pipelines()
            else:
                comparing.discard(key)
                heads[key] += 1
                compared = {**piped[id(job)], "previous": outcome.get("previous"), "metrics": outcome.get("metrics"),
                            "seconds_compare": outcome.get("seconds", 0.0)}
                if "error" in outcome:
                    compared["error"] = f"compare: {outcome['error']}"
                finish(job, compared)
            advance(key)
    return jobs


def cmd_nightly(args) -> int:
    from flows.executors import executor
    from storage.stage import StageError
    from storage.store import Store

    store = Store(args.store)
    crs = [f"pointcloud_import.crs={args.crs}"] if args.crs else []
    params = pipelines.parse_params((pipelines.SURVEY, pipelines.POTHOLES, pipelines.COMPARE), crs + args.param)
    drives = discover(args.inbox)
    if not drives:
        raise StageError(f"{args.inbox}: no drive folders (*/drive.json)")
    t0 = time.perf_counter()
    with executor(args.executor, args.workers, args.ray_address) as ex:
        if ex.workers > 1:
            print(f"{len(drives)} drive(s) on {ex.workers} {'Ray CPUs' if args.executor == 'ray' else 'workers'}",
                  flush=True)
        jobs = run_night(ex, store.root, drives, params, report=_print_outcome)
    failures = sum("error" in j.outcome for j in jobs)
    print(f"{len(drives) - failures} of {len(drives)} drive(s) processed into {store.root} "
          f"in {time.perf_counter() - t0:.1f} s")
    if args.gc:
        import storage.gc
        from flows.store_cmds import collect_garbage

        collect_garbage(store, storage.gc.GcPolicy(intermediates_days=args.gc_intermediates_days))
    return 1 if failures else 0


def _print_outcome(job: DriveJob) -> None:
    out = job.outcome
    if "error" in out:
        print(f"FAILED {job.folder.name}: {out['error']}", file=sys.stderr, flush=True)
        return
    stages = out["stages"]
    line = (f"ok     {job.folder.name}: {len(stages)} stages ({stages.count('cached')} cached) in "
            f"{out['seconds'] + out.get('seconds_compare', 0.0):.1f} s")
    if out.get("metrics"):
        m = out["metrics"]
        line += f"; vs {out['previous']}: {m['n_matched']} tracked, {m['n_new']} new, {m['n_gone']} gone"
    print(line, flush=True)


def register(sub) -> None:
    p = sub.add_parser("nightly", help="process every drive folder in an inbox and track potholes per route",
                       description=__doc__, epilog=pipelines.params_pointer(pipelines.SURVEY) + " Cloud drives run "
                       "the potholes pipeline: " + " -> ".join(s.name for s in pipelines.POTHOLES.steps) + ".")
    p.add_argument("inbox", type=Path, help="folder of drive folders (each with drive.json)")
    param_option(p, "Applies to every drive whose pipeline has that stage, and pothole_match.* to the comparisons.")
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="CRS of every cloud drive (EPSG:..., WKT), over what its file or drive.json names; "
                        "= -p pointcloud_import.crs=...")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="drives at once: N local worker processes (default 1: one after the other), or with "
                        "--executor ray the CPUs of the local Ray it starts")
    p.add_argument("--executor", default="local", choices=("local", "ray"),
                   help="local processes (default) or Ray tasks (a local Ray, or --ray-address)")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="with --executor ray: the cluster to join (e.g. ray://head:10001 or auto); the store "
                        "must be a path every node mounts")
    p.add_argument("--gc", action="store_true", help="then collect superseded outputs (as `roadhealth gc`)")
    p.add_argument("--gc-intermediates-days", type=int, default=None, metavar="D",
                   help="with --gc: surveys older than D days keep only their results and recordings")
    store_option(p)
    p.set_defaults(func=cmd_nightly)
