"""`roadhealth compare`: match a survey's potholes (and its other distresses, within each kind) to the previous
survey of its route and track growth."""

from __future__ import annotations

from flows import pipelines
from flows.cli import param_option, store_option
from flows.pipelines import COMPARE
from storage.errors import StageError


def previous_survey(store, survey_id: str) -> str | None:
    """The latest earlier survey of the same route that has a pothole result (even an empty one)."""
    return store.catalog.previous_survey(survey_id)


def potholes_artifact(store, survey_id: str, kind: str = "potholes"):
    """The survey's latest pothole table: the one the catalog's `potholes` rows were indexed from (kind
    "distresses": its distress table, None when it has none, e.g. a survey from before the classifier)."""
    from storage.runner import Artifact

    row = store.catalog.latest_potholes_artifact(survey_id, kind)
    if row is None:
        if kind != "potholes":
            return None
        raise StageError(f"survey {survey_id!r} has no pothole results in {store.root}; run the survey first")
    return Artifact(row["artifact_id"], store.resolve(row["path"]), kind, kind)


def compare_surveys(store, current: str, previous: str | None = None, params: dict | None = None) -> dict:
    """Match `current` against `previous` (default: the route's previous survey) and record tracks."""
    from storage.runner import Session
    from storage.store import record_pothole_tracks
    from storage.tables import read_rows

    previous = previous or previous_survey(store, current)
    if previous is None:
        raise StageError(f"survey {current!r} has no earlier survey of its route to compare with")
    inputs = {"previous": potholes_artifact(store, previous), "current": potholes_artifact(store, current)}
    distresses = {"previous_distresses": potholes_artifact(store, previous, "distresses"),
                  "current_distresses": potholes_artifact(store, current, "distresses")}
    if all(distresses.values()):  # both surveys classified: their distresses are tracked too, within each kind
        inputs |= distresses
    with Session.open(store, survey_id=current, flow="compare", args={"previous": previous}) as session:
        results = pipelines.run(session, COMPARE, inputs, params)
    result = results["pothole_match"]
    matches = read_rows(result.outputs["matches"].path)
    tracks = record_pothole_tracks(store, previous, current, result.run_id, matches)
    out = {"previous": previous, "current": current, "result": result, "tracks": tracks,
           "recording": session.recording_path}
    if "distress_match" in results:
        d = results["distress_match"]
        out["distress_result"] = d
        out["distress_tracks"] = store.catalog.record_distress_tracks(previous, current, d.run_id,
                                                                     read_rows(d.outputs["matches"].path))
    return out


def cmd_compare(args) -> int:
    from flows.store_cmds import format_table
    from storage.store import Store

    shorthands = [f"pothole_match.{k}={v}" for k, v in (("align", args.align), ("match_radius_m", args.match_radius))
                  if v is not None]
    params = pipelines.parse_params(COMPARE, shorthands + args.param)
    store = Store(args.store)
    out = compare_surveys(store, args.survey, args.previous, params)
    m = out["result"].metrics
    print(f"{out['current']} vs {out['previous']}: {m['n_matched']} matched, {m['n_new']} new, "
          f"{m['n_gone']} gone ({out['result'].status})")
    cols, rows = store.catalog.pothole_growth_report(out["current"])
    print(format_table(cols, rows))
    if "distress_result" in out:
        dm = out["distress_result"].metrics
        print(f"\ndistresses (within each kind): matched {dm['n_matched']}, new {dm['n_new']}, gone {dm['n_gone']}")
        cols, rows = store.catalog.distress_growth_report(out["current"])
        print(format_table(cols, rows))
    print(f"\nquery it:  roadhealth --store {args.store} sql \"SELECT * FROM pothole_growth WHERE survey_id='{out['current']}'\"")
    return 0


def register(sub) -> None:
    p = sub.add_parser("compare", help="track potholes of a survey against the previous survey of its route")
    p.add_argument("survey", help="the current survey id")
    p.add_argument("--previous", help="survey to compare with (default: the route's previous survey)")
    p.add_argument("--align", default=None, choices=("auto", "none"),
                   help="auto (default): find the rigid transform between reconstruction frames; none: shared frame; "
                        "= -p pothole_match.align=...")
    p.add_argument("--match-radius", type=float, default=None, help="metres; = -p pothole_match.match_radius_m=...")
    param_option(p, pipelines.params_pointer(COMPARE))
    store_option(p)
    p.set_defaults(func=cmd_compare)

