"""A night of three georeferenced cloud drives on two routes: serial, on 2 local workers and on a local Ray give
the same potholes and tracks; the export puts every pothole on the map in lon/lat."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from potholes_fixture import road_patch
from test_geo import UTM, gis_las

from storage.catalog import Catalog

ROUTES = {"r1": UTM, "r2": UTM + [0.0, 2_000.0, 0.0]}  # two roads 2 km apart
DATES = ("2026-09-01", "2026-10-13")


@pytest.fixture(scope="module")
def inbox(tmp_path_factory):
    """Three cloud drives: route r1's two LAZ files name their CRS, route r2's LAS file does not (drive.json does)."""
    root = tmp_path_factory.mktemp("inbox")
    for k, (route, offset) in enumerate(ROUTES.items()):
        for j, date in enumerate(DATES if route == "r1" else DATES[:1]):
            survey = f"{route}-{date}"
            folder = root / survey
            folder.mkdir()
            xyz, _ = road_patch(n=60_000, seed=10 * k + j)
            name = "cloud.laz" if route == "r1" else "cloud.las"
            gis_las(folder / name, xyz + offset, "EPSG:32633" if route == "r1" else None)
            meta = {"survey_id": survey, "route_id": route, "survey_date": date, "cloud": name}
            if route == "r2":
                meta["crs"] = "EPSG:32633"
            (folder / "drive.json").write_text(json.dumps(meta))
    return root


def results(store) -> tuple[list, list]:
    cat = Catalog(store / "catalog.duckdb")
    potholes = cat.query("""SELECT survey_id, pothole_id, round(x, 6), round(y, 6), round(max_depth_m, 9),
                                   round(area_m2, 9), round(lat, 10), round(lon, 10)
                            FROM potholes ORDER BY survey_id, pothole_id""")[1]
    tracks = cat.query("""SELECT survey_id, pothole_id, track_id, previous_survey_id, previous_pothole_id
                          FROM pothole_tracks ORDER BY survey_id, pothole_id""")[1]
    return potholes, tracks


@pytest.fixture(scope="module")
def serial(inbox, tmp_path_factory):
    import subprocess
    import sys

    from conftest import ROOT

    store = tmp_path_factory.mktemp("serial") / "store"
    proc = subprocess.run([sys.executable, "-m", "flows.cli", "nightly", str(inbox), "--store", str(store)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return store, proc.stdout


def test_serial_night_tracks_both_routes(serial):
    store, out = serial
    potholes, tracks = results(store)
    assert out.count("ok     ") == 3 and out.count("tracked") == 1
    assert {p[0] for p in potholes} == {"r1-2026-09-01", "r1-2026-10-13", "r2-2026-09-01"}
    assert all(p[6] is not None for p in potholes)  # every pothole has lat/lon, r2's from drive.json's CRS
    carried = [t for t in tracks if t[3] is not None]
    assert len(carried) >= 2 and all(t[3].split("-")[0] == t[0].split("-")[0] for t in carried)  # within a route


def test_two_local_workers_give_the_serial_result(inbox, serial, tmp_path, cli):
    store = tmp_path / "store"
    rc, out, err = cli("nightly", inbox, "--workers", "2", "--store", store)
    assert rc == 0, err
    assert "on 2 workers" in out and out.count("ok     ") == 3
    assert results(store) == results(serial[0])


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_a_local_ray_gives_the_serial_result(inbox, serial, tmp_path, cli):
    import shutil

    one_route = tmp_path / "inbox"  # route r1 alone: its two pipelines at once, then the comparison
    for date in DATES:
        shutil.copytree(inbox / f"r1-{date}", one_route / f"r1-{date}")
    store = tmp_path / "store"
    rc, out, err = cli("nightly", one_route, "--executor", "ray", "--workers", "2", "--store", store)
    assert rc == 0, err
    assert "on 2 Ray CPUs" in out and out.count("ok     ") == 2 and "tracked" in out
    potholes, tracks = results(serial[0])
    assert results(store) == ([p for p in potholes if p[0].startswith("r1-")], [t for t in tracks if t[0].startswith("r1-")])


def test_geojson_export_has_every_pothole_in_lon_lat(serial, tmp_path, cli):
    store, _ = serial
    geojson, csv_file = tmp_path / "p.geojson", tmp_path / "p.csv"
    cli("export", "--geojson", geojson, "--csv", csv_file, "--parquet", tmp_path / "p.parquet", "--store", store,
        check=True)
    doc = json.loads(geojson.read_text())
    potholes, tracks = results(store)
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(potholes)
    by_id = {f"{p[0]}:{p[1]}": p for p in potholes}
    for f in doc["features"]:
        ring = np.array(f["geometry"]["coordinates"][0])
        assert f["geometry"]["type"] == "Polygon" and np.array_equal(ring[0], ring[-1])
        assert np.all((15.9 < ring[:, 0]) & (ring[:, 0] < 16.0) & (41.0 < ring[:, 1]) & (ring[:, 1] < 41.2))  # lon, lat
        area2 = np.dot(ring[:-1, 0], ring[1:, 1]) - np.dot(ring[1:, 0], ring[:-1, 1])
        assert area2 > 0  # counterclockwise exterior (RFC 7946)
        lat, lon = by_id[f["id"]][6:8]
        assert abs(ring[:, 0].mean() - lon) < 1e-5 and abs(ring[:, 1].mean() - lat) < 1e-5  # outline around centre
        props = f["properties"]
        assert {"max_depth_m", "area_m2", "volume_m3", "severity_fhwa", "severity_astm", "track_id", "survey_id",
                "survey_date", "water_filled", "resolution_m", "depth_spread_m"} <= props.keys()
        assert props["water_filled"] is False and props["resolution_m"] is None  # dry; a cloud without a footprint
    assert len(csv_file.read_text().splitlines()) == len(potholes) + 1
    rc, out, _ = cli("export", "--geojson", tmp_path / "r1.geojson", "--route", "r1", "--since", DATES[1],
                     "--store", store, check=True)
    one = json.loads((tmp_path / "r1.geojson").read_text())["features"]
    assert one and {f["properties"]["survey_id"] for f in one} == {f"r1-{DATES[1]}"}
    rc, out, _ = cli("sql", "SELECT count(*) AS n FROM read_parquet('" + str(tmp_path / "p.parquet") + "') "
                     "WHERE ST_Within(ST_Point(lon, lat), geometry)", "--json", "--store", store,
                     check=True)
    assert json.loads(out)[0]["n"] == len(potholes)  # GeoParquet WKB outlines hold their centres


def test_history_views_and_the_readme_queries(serial, cli):
    import re
    import shlex

    from conftest import ROOT

    store, _ = serial
    cat = Catalog(store / "catalog.duckdb")
    status = cat.rows("SELECT track_id, route_id, last_survey_id, status, surveys_missed FROM pothole_track_status")
    assert status and {s["status"] for s in status} <= {"active", "not_seen"}
    for s in status:  # r1's two surveys: seen in the second is active, seen only in the first is not seen
        assert s["status"] == ("active" if s["last_survey_id"].endswith(DATES[1]) else "not_seen")
    grown = cat.rows("SELECT depth_change_m, depth_change_m_per_30d, days_between FROM pothole_growth "
                     "WHERE depth_change_m IS NOT NULL")
    assert grown and all(g["days_between"] == 42 and abs(g["depth_change_m_per_30d"] - g["depth_change_m"] * 30 / 42)
                         < 1e-12 for g in grown)
    readme = (ROOT / "README.md").read_text()
    queries = [shlex.split(line)[2] for line in re.findall(r"^roadhealth sql \"SELECT.*\"$", readme, re.M)]
    assert len(queries) >= 4
    for q in queries:
        cli("sql", q, "--store", store, check=True)
    rc, out, _ = cli("sql", queries[2], "--json", "--store", store, check=True)  # the README's track exists here
    assert len(json.loads(out)) == 2


def test_route_report_between_two_dates_in_the_reference_frame(serial, cli):
    store, _ = serial
    cat = Catalog(store / "catalog.duckdb")
    hist = cat.rows("SELECT track_id, survey_id, x, y, x_ref, y_ref, reference_survey_id FROM pothole_history "
                    "WHERE route_id = 'r1' AND track_id IS NOT NULL")
    assert hist and all(h["reference_survey_id"] == f"r1-{DATES[0]}" and h["x_ref"] is not None for h in hist)
    first = [h for h in hist if h["survey_id"] == f"r1-{DATES[0]}"]
    assert all(abs(h["x_ref"] - h["x"]) < 1e-9 and abs(h["y_ref"] - h["y"]) < 1e-9 for h in first)  # the reference
    by_track: dict[str, list] = {}
    for h in hist:
        by_track.setdefault(h["track_id"], []).append(h)
    seen_twice = [v for v in by_track.values() if len(v) == 2]
    assert seen_twice and all(np.hypot(a["x_ref"] - b["x_ref"], a["y_ref"] - b["y_ref"]) < 0.6 for a, b in seen_twice)
    rc, out, _ = cli("compare", "r1", "--from", DATES[0], "--to", DATES[1], "--store", store, check=True)
    assert f"r1-{DATES[0]} ({DATES[0]}) -> r1-{DATES[1]} ({DATES[1]})" in out
    n_tracks = len(by_track)
    assert sum(out.count(f" {s} ") for s in ("grown", "shrunk", "same", "new", "gone")) >= n_tracks
    rc, _, err = cli("compare", "r2", "--from", DATES[0], "--store", store)
    assert rc != 0 and "a change needs two" in err and len(err.strip().splitlines()) == 1
