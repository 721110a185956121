"""`roadhealth compare`: match a survey's potholes (and its other
distresses, within each kind) to the previous survey of its route and track growth.

    roadhealth compare SURVEY [--previous S]               one survey against the one before it
    roadhealth compare ROUTE --from DATE [--to DATE]       the route's change between two dates

A route is compared survey by survey in date order (each comparison chains the survey's frame to the
route's reference survey, so positions are comparable across the whole history); the route report
then sets the survey in force on --from (the latest on or before it, else the first after it)
against the one in force on --to.
"""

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
    from storage.tables import read_rows, table_meta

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
    tracks = store.catalog.record_pothole_tracks(
        previous, current, result.run_id, matches, table_meta(result.outputs["matches"].path)["current_to_previous"],
        result.metrics.get("n_landmark_inliers"))
    out = {"previous": previous, "current": current, "result": result, "tracks": tracks,
           "recording": session.recording_path}
    if "distress_match" in results:
        d = results["distress_match"]
        out["distress_result"] = d
        out["distress_tracks"] = store.catalog.record_distress_tracks(previous, current, d.run_id,
                                                                     read_rows(d.outputs["matches"].path))
    return out


def compare_route(store, route_id: str, date_from=None, date_to=None, params: dict | None = None) -> dict:
    """Compare every not yet compared survey of the route up to `date_to` with its predecessor, then
    the route's change from the survey in force on `date_from` to the one in force on `date_to`."""
    surveys = store.catalog.route_surveys(route_id, date_to)
    if len(surveys) < 2:
        raise StageError(f"route {route_id!r} has {len(surveys)} survey(s) with pothole results"
                         + (f" up to {date_to}" if date_to else "") + "; a change needs two")
    for prev, cur in zip(surveys, surveys[1:]):
        if not cur["compared"]:
            compare_surveys(store, cur["survey_id"], prev["survey_id"], params)
    before = [s for s in surveys if date_from is None or s["survey_date"] <= date_from]
    first = before[-1] if before else next(s for s in surveys if s["survey_date"] > date_from)
    last = surveys[-1]
    if first["survey_id"] == last["survey_id"]:
        raise StageError(f"route {route_id!r} has one survey between {date_from} and {date_to or 'now'} "
                         f"({last['survey_id']}); nothing to compare it with")
    cols, rows = store.catalog.pothole_change(first["survey_id"], last["survey_id"])
    return {"from": first, "to": last, "columns": cols, "rows": rows}


def _date(text: str):
    import datetime as dt

    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise StageError(f"not a date (YYYY-MM-DD): {text!r}") from None


def cmd_compare(args) -> int:
    from flows.store_cmds import format_table
    from storage.store import Store

    shorthands = [f"pothole_match.{k}={v}" for k, v in (("align", args.align), ("match_radius_m", args.match_radius))
                  if v is not None]
    params = pipelines.parse_params(COMPARE, shorthands + args.param)
    store = Store(args.store)
    if args.date_from or args.date_to:
        if args.previous:
            raise StageError("--previous compares two surveys; --from/--to compare a route: give one or the other")
        out = compare_route(store, args.survey, args.date_from and _date(args.date_from),
                            args.date_to and _date(args.date_to), params)
        counts = {}
        for row in out["rows"]:
            counts[row[out["columns"].index("status")]] = counts.get(row[out["columns"].index("status")], 0) + 1
        print(f"route {args.survey}: {out['from']['survey_id']} ({out['from']['survey_date']}) -> "
              f"{out['to']['survey_id']} ({out['to']['survey_date']}): "
              + ", ".join(f"{n} {status}" for status, n in sorted(counts.items())))
        print(format_table(out["columns"], out["rows"]))
        return 0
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
    p = sub.add_parser("compare", help="track potholes of a survey against the previous survey of its route, "
                                          "or report a route's change between two dates")
    p.add_argument("survey", metavar="SURVEY|ROUTE", help="the current survey id; a route id with --from/--to")
    p.add_argument("--from", dest="date_from", metavar="DATE", help="route report: the survey in force on this date")
    p.add_argument("--to", dest="date_to", metavar="DATE", help="route report: up to this date (default: the latest)")
    p.add_argument("--previous", help="survey to compare with (default: the route's previous survey)")
    p.add_argument("--align", default=None, choices=("auto", "none"),
                   help="auto (default): find the rigid transform between reconstruction frames; none: shared frame; "
                        "= -p pothole_match.align=...")
    p.add_argument("--match-radius", type=float, default=None, help="metres; = -p pothole_match.match_radius_m=...")
    param_option(p, pipelines.params_pointer(COMPARE))
    store_option(p)
    p.set_defaults(func=cmd_compare)

