"""`roadhealth compare`: match a survey's potholes to the previous survey of its route and track growth."""

from __future__ import annotations

from flows import pipelines
from flows.cli import param_option, store_option
from flows.pipelines import COMPARE
from storage.errors import StageError

_POTHOLE_RESULTS = """SELECT a.artifact_id, a.path, r.survey_id, r.finished_at FROM artifacts a
    JOIN run_outputs o ON o.artifact_id = a.artifact_id JOIN runs r ON r.run_id = o.run_id
    WHERE a.kind = 'potholes' AND r.status IN ('ok', 'cached')"""


def previous_survey(store, survey_id: str) -> str | None:
    """The latest earlier survey of the same route that has a pothole result (even an empty one)."""
    rows = store.catalog.rows(
        f"""SELECT p.survey_id FROM surveys p JOIN surveys c ON p.route_id = c.route_id
            WHERE c.survey_id = ? AND p.survey_id <> c.survey_id AND p.survey_date < c.survey_date
              AND p.survey_id IN (SELECT survey_id FROM ({_POTHOLE_RESULTS}))
            ORDER BY p.survey_date DESC LIMIT 1""", [survey_id])
    return rows[0]["survey_id"] if rows else None


def potholes_artifact(store, survey_id: str):
    from storage.runner import Artifact

    """The survey's latest pothole table: the one the catalog's `potholes` rows were indexed from."""
    rows = store.catalog.rows(f"SELECT * FROM ({_POTHOLE_RESULTS}) WHERE survey_id = ? ORDER BY finished_at DESC LIMIT 1",
                              [survey_id])
    if not rows:
        raise StageError(f"survey {survey_id!r} has no pothole results in {store.root}; run the survey first")
    return Artifact(rows[0]["artifact_id"], store.resolve(rows[0]["path"]), "potholes", "potholes")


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
    cols, rows = store.catalog.query(
        """SELECT track_id, pothole_id, previous_date, days_between, round(max_depth_m*1000, 1) AS depth_mm,
                  round(depth_change_m*1000, 1) AS depth_change_mm, round(area_m2, 3) AS area_m2,
                  round(area_change_m2, 3) AS area_change_m2, round(volume_change_m3*1e3, 2) AS volume_change_l
           FROM pothole_growth WHERE survey_id = ? ORDER BY depth_change_m DESC NULLS LAST""", [out["current"]])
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

