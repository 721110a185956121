"""The nightly job on an inbox of point-cloud drives: potholes per survey, tracked across the route."""

from __future__ import annotations

import json
from pathlib import Path

from stages.synth import synth_cloud
from storage.catalog import Catalog
from storage.recording import entity_summary
from storage.stage import run_plain
from storage.tables import read_rows


def _drive(inbox, survey_id, date, weeks, frame):
    folder = inbox / survey_id
    io = run_plain(synth_cloud.STAGE, synth_cloud.SynthCloudParams(seed=3, n_points=400_000, weeks_later=weeks,
                                                                  frame=frame, length_m=40.0), {}, folder)
    (folder / "drive.json").write_text(json.dumps({"survey_id": survey_id, "route_id": "r7", "survey_date": date,
                                                   "cloud": io.outputs["cloud"].name}))
    return read_rows(io.outputs["truth_links"])


def test_nightly_tracks_growth_and_reruns_from_cache(tmp_path, cli):
    inbox = tmp_path / "inbox"
    _drive(inbox, "s-2026-09-01", "2026-09-01", 0.0, "world")
    links = _drive(inbox, "s-2026-10-13", "2026-10-13", 6.0, "local")
    (inbox / "broken").mkdir()
    (inbox / "broken" / "drive.json").write_text("{not json")
    store = tmp_path / "store"
    rc, out, err = cli("--store", store, "nightly", inbox)
    assert rc == 1 and "FAILED broken" in err  # the bad drive fails alone
    assert out.count("ok     ") == 2 and "tracked" in out
    cat = Catalog(store / "catalog.duckdb")
    n_tracked = cat.rows("SELECT count(*) AS n FROM pothole_growth WHERE survey_id = 's-2026-10-13' "
                         "AND depth_change_m IS NOT NULL")[0]["n"]
    carried = [r for r in links if r["old_id"] is not None and r["new_id"] is not None]
    assert len(carried) >= 2 and n_tracked >= 2
    growth = cat.rows("SELECT depth_change_m FROM pothole_growth WHERE depth_change_m IS NOT NULL")
    assert sum(g["depth_change_m"] > 0 for g in growth) >= len(growth) / 2  # the generator deepens potholes
    rc, out, _ = cli("--store", store, "sql", "SELECT ST_Area(ST_GeomFromText(outline_wkt)) / area_m2 AS ratio, "
                     "ST_Distance(ST_Point(x, y), ST_Centroid(ST_GeomFromText(outline_wkt))) AS off "
                     "FROM potholes WHERE survey_id = 's-2026-09-01'", "--json", check=True)
    shapes = json.loads(out)
    assert shapes and all(0.5 < r["ratio"] < 2.0 and r["off"] < 0.3 for r in shapes)  # outlines fit the potholes
    pothole = cat.rows("SELECT pothole_id FROM potholes WHERE survey_id = 's-2026-10-13' LIMIT 1")[0]["pothole_id"]
    rc, out, _ = cli("--store", store, "lineage", f"s-2026-10-13:{pothole}", check=True)
    assert "stage=potholes" in out and "stage=pointcloud_import" in out and "source file" in out

    rc, out, err = cli("--store", store, "nightly", inbox)
    assert "(0 cached)" not in out and out.count("cached)") == 2
    rc, out, _ = cli("--store", store, "open", "s-2026-10-13", "--all", "--no-viewer", check=True)
    recordings = [Path(p) for p in out.split()]
    assert len(recordings) == 4 and all(p.suffix == ".rrd" and p.exists() for p in recordings)  # 2 jobs, 2 compares
    first_run = max((entity_summary(p) for p in recordings), key=len)  # the run that computed everything
    assert any(e.startswith("/world/s-2026-10-13/potholes/") for e in first_run)
    assert any("/tiles/" in e for e in first_run)

    n_growth = len(growth)
    rc, out, _ = cli("--store", store, "nightly", inbox, "--gc")
    assert "gc: freed" in out and out.count("cached)") == 2
    assert first_run == max((entity_summary(p) for p in recordings if p.exists()), key=len)  # the audit trail stays
    assert len(cat.rows("SELECT * FROM pothole_growth WHERE depth_change_m IS NOT NULL")) == n_growth
    rc, out, _ = cli("--store", store, "lineage", f"s-2026-10-13:{pothole}", check=True)
    assert "stage=pointcloud_import" in out and "source file" in out
