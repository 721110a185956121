"""`roadhealth demo` (`make demo`): two generated surveys of one road, weeks apart, through the
pothole job into the store, then tracked against each other so growth can be queried in SQL.

Everything goes through the same Session as a real run, so a second `make demo` is all cache hits.
"""

from __future__ import annotations

from flows.cli import store_option

ROUTE = "demo-route"
SURVEYS = (  # survey id, date, weeks after the first, reconstruction frame
    ("demo-2026-10-01", "2026-10-01", 0.0, "world"),
    ("demo-2026-11-12", "2026-11-12", 6.0, "local"),
)


def run_demo(store, n_points: int = 1_000_000, seed: int = 0) -> list[dict]:
    from flows.compare import compare_surveys
    from flows.potholes import detect_potholes
    from stages.synth import synth_cloud
    from storage.runner import Session

    done = []
    for survey_id, date, weeks, frame in SURVEYS:
        meta = {"route_id": ROUTE, "survey_date": date, "camera": {"kind": "synthetic photogrammetry"}}
        with Session.open(store, survey_id=survey_id, survey_meta=meta, flow="demo",
                          args={"n_points": n_points, "seed": seed}) as session:
            synth = session.run(synth_cloud.STAGE, synth_cloud.SynthCloudParams(
                seed=seed, n_points=n_points, weeks_later=weeks, frame=frame), {})
            results = detect_potholes(session, synth.outputs["cloud"])
        done.append({"survey_id": survey_id, "session": session, "results": results})
    comparison = compare_surveys(store, SURVEYS[-1][0], SURVEYS[0][0])
    done.append({"survey_id": "compare", "comparison": comparison})
    return done


def cmd_demo(args) -> int:
    from flows.store_cmds import format_table
    from storage.store import Store

    store = Store(args.store)
    done = run_demo(store, n_points=args.points)
    for item in done[:-1]:
        s = item["session"]
        statuses = [r.status for r in s.results]
        print(f"\n{item['survey_id']}: {statuses.count('cached')} of {len(statuses)} stages were cache hits")
        print(s.summary())
        print(f"  potholes : {item['results']['potholes'].outputs['potholes'].path}")
        print(f"  heatmap  : {item['results']['heatmap'].outputs['heatmap'].path}")
        print(f"  recording: {s.recording_path}")
    cmp = done[-1]["comparison"]
    m = cmp["result"].metrics
    print(f"\ncompare {cmp['current']} vs {cmp['previous']}: {m['n_matched']} matched, {m['n_new']} new, "
          f"{m['n_gone']} gone ({cmp['result'].status})")
    cols, rows = store.catalog.pothole_growth_summary(cmp["current"])
    print(format_table(cols, rows))
    rh = f"roadhealth --store {args.store}"
    pothole = store.catalog.deepest_pothole(SURVEYS[-1][0]) or "<pothole_id>"
    print(f"""
store    : {store.root}
catalog  : {store.catalog.path}
query    : {rh} sql "SELECT survey_id, pothole_id, max_depth_m, area_m2, severity_astm FROM potholes"
           {rh} sql "SELECT * FROM pothole_growth ORDER BY depth_change_m DESC"
           {rh} sql "SELECT stage, status, seconds FROM runs ORDER BY started_at"
lineage  : {rh} lineage {SURVEYS[-1][0]}:{pothole}
recording: {rh} open {SURVEYS[-1][0]}
(roadhealth is .venv/bin/roadhealth; `source .venv/bin/activate` puts it on PATH)""")
    return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="two generated surveys of one road -> potholes -> growth, into the store")
    p.add_argument("--points", type=int, default=1_000_000, help="points per generated survey cloud")
    store_option(p)
    p.set_defaults(func=cmd_demo)
