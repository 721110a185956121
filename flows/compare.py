"""`roadhealth compare`: match a survey's potholes to the previous survey of its route and track growth."""

from __future__ import annotations

from flows import pipelines
from flows.cli import param_option, store_option
from flows.pipelines import COMPARE
from storage.errors import StageError


def previous_survey(store, survey_id: str) -> str | None:
    """The latest earlier survey of the same route that has a pothole result (even an empty one)."""
    return store.catalog.previous_survey(survey_id)


def potholes_artifact(store, survey_id: str):
    from storage.runner import Artifact

    """The survey's latest pothole table: the one the catalog's `potholes` rows were indexed from."""
    row = store.catalog.latest_potholes_artifact(survey_id)
    if row is None:
        raise StageError(f"survey {survey_id!r} has no pothole results in {store.root}; run the survey first")
    return Artifact(row["artifact_id"], store.resolve(row["path"]), "potholes", "potholes")


def compare_surveys(store, current: str, previous: str | None = None, params: dict | None = None) -> dict:
    """Match `current` against `previous` (default: the route's previous survey) and record tracks."""
    from storage.runner import Session
    from storage.store import record_pothole_tracks
    from storage.tables import read_rows

    previous = previous or previous_survey(store, current)
    if previous is None:
        raise StageError(f"survey {current!r} has no earlier survey of its route to compare with")
    inputs = {"previous": potholes_artifact(store, previous), "current": potholes_artifact(store, current)}
    with Session.open(store, survey_id=current, flow="compare", args={"previous": previous}) as session:
        result = pipelines.run(session, COMPARE, inputs, params)["pothole_match"]
    matches = read_rows(result.outputs["matches"].path)
    tracks = record_pothole_tracks(store, previous, current, result.run_id, matches)
    return {"previous": previous, "current": current, "result": result, "tracks": tracks,
            "recording": session.recording_path}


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

