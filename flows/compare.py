"""`roadhealth compare`: match a survey's potholes to the previous survey of its route and track growth."""

from __future__ import annotations

from stages.potholes import pothole_match
from storage.runner import Artifact, Session
from storage.stage import StageError
from storage.store import Store, record_pothole_tracks
from storage.tables import read_rows


def previous_survey(store: Store, survey_id: str) -> str | None:
    """The latest earlier survey of the same route that has a pothole result (even an empty one)."""
    return store.catalog.previous_survey(survey_id)


def potholes_artifact(store: Store, survey_id: str) -> Artifact:
    """The survey's latest pothole table: the one the catalog's `potholes` rows were indexed from."""
    row = store.catalog.latest_potholes_artifact(survey_id)
    if row is None:
        raise StageError(f"survey {survey_id!r} has no pothole results in {store.root}; run the survey first")
    return Artifact(row["artifact_id"], store.resolve(row["path"]), "potholes", "potholes")


def compare_surveys(store: Store, current: str, previous: str | None = None,
                    params: pothole_match.MatchParams | None = None) -> dict:
    """Match `current` against `previous` (default: the route's previous survey) and record tracks."""
    previous = previous or previous_survey(store, current)
    if previous is None:
        raise StageError(f"survey {current!r} has no earlier survey of its route to compare with")
    inputs = {"previous": potholes_artifact(store, previous), "current": potholes_artifact(store, current)}
    with Session.open(store, survey_id=current, flow="compare", args={"previous": previous}) as session:
        result = session.run(pothole_match.STAGE, params or pothole_match.MatchParams(), inputs)
    matches = read_rows(result.outputs["matches"].path)
    tracks = record_pothole_tracks(store, previous, current, result.run_id, matches)
    return {"previous": previous, "current": current, "result": result, "tracks": tracks,
            "recording": session.recording_path}


def cmd_compare(args) -> int:
    from flows.store_cmds import format_table

    store = Store(args.store)
    params = pothole_match.STAGE.make_params({"align": args.align, "match_radius_m": args.match_radius})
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
    p.add_argument("--align", default="auto", choices=("auto", "none"),
                   help="auto: find the rigid transform between reconstruction frames; none: shared frame")
    p.add_argument("--match-radius", type=float, default=pothole_match.MatchParams.match_radius_m)
    p.set_defaults(func=cmd_compare)

