"""The distress classifier: straightedge gaps, and a generated road with lids, a rut and a patch run through
the declared pothole chain into a store (lids are manholes and never potholes; both tables indexed)."""

import math
from pathlib import Path

import numpy as np
import pytest

from flows import pipelines
from flows.pipelines import POTHOLES
from stages.potholes.distresses import KINDS, severity, straightedge_gap
from stages.synth.cloud import CloudParams, sample_cloud
from stages.synth.road import RoadParams, make_road
from storage.catalog import Catalog
from storage.pointcloud import write_las
from storage.runner import Session
from storage.tables import read_rows


def test_straightedge_gap_measures_a_trough_on_a_slope_and_not_a_ridge():
    t = np.arange(0, 3.0, 0.05)
    slope = 0.02 * t
    trough = np.clip(1 - ((t - 1.5) / 0.3) ** 2, 0, None) ** 2 * 0.010
    gap = straightedge_gap((slope - trough)[:, None], 0, 12)[:, 0]
    assert gap[30] == pytest.approx(0.010, abs=2e-4)  # the rut's depth under a 1.2 m straightedge
    assert np.nanmax(gap[:8]) < 1e-9  # a plane: nothing under it
    ridge = -0.02 * np.abs(t - 1.5)
    assert np.nanmax(straightedge_gap(ridge[:, None], 0, 12)) < 1e-9  # the crown: nothing under it


def test_astm_severity_classes():
    assert [severity("rut", d) for d in (0.004, 0.010, 0.020, 0.030)] == ["none", "low", "medium", "high"]
    assert [severity("depression", d) for d in (0.002, 0.020, 0.030, 0.060)] == ["none", "low", "medium", "high"]


@pytest.fixture(scope="module")
def road_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distress")
    scene = make_road(RoadParams(seed=4, length_m=24.0, n_potholes=3, n_low_severity=0, n_clustered=0, n_edge=0,
                                 n_dips=0, n_patches=1, n_water=0, n_parked_cars=0, n_bushes=0, n_trees=0, n_cones=0,
                                 n_manholes=2, n_ruts=1))
    cloud = sample_cloud(scene, CloudParams(n_points=500_000, seed=4, clutter=False, n_dropouts=0))
    path = write_las(tmp / "road.laz", cloud)
    store = tmp / "store"
    with Session.open(store, survey_id="d1", survey_meta={"route_id": "r", "survey_date": "2026-09-01"}) as session:
        res = pipelines.run(session, POTHOLES, {"input": path})
    return scene, res, Catalog(store / "catalog.duckdb")


def test_lids_are_manholes_never_potholes_and_the_rut_is_measured(road_run):
    scene, res, _ = road_run
    rows = read_rows(res["distresses"].outputs["distresses"].path)
    potholes = read_rows(res["distresses"].outputs["potholes"].path)
    candidates = read_rows(res["potholes"].outputs["potholes"].path)
    assert {r["kind"] for r in rows} <= set(KINDS) and all(r["reason"] for r in rows)
    assert {p["pothole_id"] for p in potholes} <= {c["pothole_id"] for c in candidates}
    truth = scene.truth_table()
    assert [t["kind"] for t in truth].count("manhole") == 2
    for t in truth:
        near = [r for r in rows if math.hypot(r["x"] - t["x"], r["y"] - t["y"]) < (1.0 if t["kind"] == "rut" else 0.3)]
        if t["kind"] == "manhole":
            assert [r["kind"] for r in near] == ["manhole"], near
            assert not any(math.hypot(p["x"] - t["x"], p["y"] - t["y"]) < 0.4 for p in potholes)
        elif t["kind"] == "rut":
            rut = [r for r in near if r["kind"] == "rut"]
            assert len(rut) == 1
            assert abs(rut[0]["depth_m"] - scene.feature(t["pothole_id"]).rut_depth_m) < 0.003
        elif t["kind"] == "pothole" and t["max_depth_m"] >= 0.025 and t["diameter_m"] >= 0.15:
            assert any(math.hypot(p["x"] - t["x"], p["y"] - t["y"]) < max(0.5 * t["diameter_m"], 0.1) for p in potholes)
        elif t["kind"] == "patch":
            patch = [r for r in near if r["kind"] == "patch"]
            assert len(patch) == 1 and abs(patch[0]["area_m2"] - t["area_m2"]) < 0.15 * t["area_m2"]


def test_both_tables_are_the_surveys_rows_in_the_catalog(road_run):
    _, res, cat = road_run
    n = len(read_rows(res["distresses"].outputs["distresses"].path))
    assert cat.rows("SELECT count(*) AS n FROM distresses WHERE survey_id = 'd1'") == [{"n": n}]
    kinds = {r["kind"] for r in cat.rows("SELECT kind FROM distresses")}
    assert "manhole" in kinds
    ids = {r["pothole_id"] for r in cat.rows("SELECT pothole_id FROM potholes WHERE survey_id = 'd1'")}
    assert ids == {p["pothole_id"] for p in read_rows(res["distresses"].outputs["potholes"].path)}


def test_distresses_are_tracked_within_their_kind_across_two_surveys(road_run, tmp_path):
    """The fixture's road surveyed again six weeks later (another drive: start, speed, lateral offset), its potholes
    and its rut deepened: lids pair with lids, the rut with the rut, and distress_growth says how much deeper."""
    from dataclasses import replace

    from flows.compare import compare_surveys
    from stages.synth.repeat import RepeatParams, evolve, repeat_cloud_params
    from storage.store import Store

    scene, _, cat = road_run
    rp = RepeatParams(weeks=6.0, n_new=1, n_repaired=0, sag_growth=(1.5, 1.5))
    later, _ = evolve(scene, rp)
    cp = replace(repeat_cloud_params(scene, CloudParams(n_points=500_000, seed=4, clutter=False, n_dropouts=0), rp),
                 frame="world")  # a shared (GNSS) frame: the matching aligns nothing, it pairs
    path = write_las(tmp_path / "b.laz", sample_cloud(later, cp))
    store = Store(cat.path.parent)
    with Session.open(store, survey_id="d2", survey_meta={"route_id": "r", "survey_date": "2026-10-13"}) as session:
        pipelines.run(session, POTHOLES, {"input": path})
    out = compare_surveys(store, "d2", "d1", {"pothole_match": {"align": "none"}})
    matches = read_rows(out["distress_result"].outputs["matches"].path)
    tracks = cat.rows("SELECT track_id, min(kind) AS kind, count(DISTINCT kind) AS kinds, count(DISTINCT survey_id) "
                      "AS surveys FROM distress_history WHERE track_id IS NOT NULL GROUP BY track_id")
    assert all(r["kinds"] == 1 for r in tracks)  # matched within their kind
    lids = [m for m in matches if m["kind"] == "manhole"]
    # a lid seen as a lid in both surveys is one track of both (the later survey may call a raised lid a patch)
    assert lids and all(m["status"] == "matched" for m in lids if m["distress_id"]) and \
        [r["surveys"] for r in tracks if r["kind"] == "manhole"].count(2) == sum(m["status"] == "matched" for m in lids)
    rut = cat.rows("SELECT * FROM distress_growth WHERE kind = 'rut' AND survey_id = 'd2'")
    assert len(rut) == 1 and rut[0]["days_between"] == 42
    deeper = next(f for f in scene.potholes if f.kind == "rut").rut_depth_m * 0.5  # deepened by half in 6 weeks
    assert abs(rut[0]["depth_change_m"] - deeper) < 0.003
    assert rut[0]["depth_change_m_per_30d"] == pytest.approx(rut[0]["depth_change_m"] * 30 / 42)
    # a pothole's distress is paired as its pothole is
    pairs = {(m["pothole_id"], m["previous_pothole_id"]) for m in read_rows(out["result"].outputs["matches"].path)}
    pid = {(r["survey_id"], r["distress_id"]): r["pothole_id"] for r in cat.rows("SELECT * FROM distresses")}
    paired = [(pid["d2", m["distress_id"]], pid["d1", m["previous_distress_id"]]) for m in matches
              if m["kind"] == "pothole" and m["status"] == "matched"]
    assert paired and set(paired) <= pairs
    assert {m["kind"] for m in matches if m["status"] == "matched"} >= {"manhole", "rut", "pothole"}


def test_the_pothole_layer_and_potholes_laz_hold_final_potholes_only(road_run):
    from storage.pointcloud import read_cloud
    from storage.recording import entity_summary
    from storage.tables import table_meta

    _, res, cat = road_run
    potholes = read_rows(res["distresses"].outputs["potholes"].path)
    not_potholes = table_meta(res["distresses"].outputs["potholes"].path)["not_potholes"]
    assert "manhole" in not_potholes.values()  # the pothole stage proposed a lid
    path = cat.rows("SELECT recording_path FROM flow_runs WHERE survey_id = 'd1'")[0]["recording_path"]
    summary = entity_summary(Path(cat.path).parent / path)
    layer = {e.split("/")[4] for e in summary if e.startswith("/world/d1/potholes/")} - {"rejected", "table"}
    assert layer == {p["pothole_id"] for p in potholes}
    rows = read_rows(res["distresses"].outputs["distresses"].path)
    for r in rows:
        if r["kind"] != "pothole":
            assert summary[f"/world/d1/distresses/{r['kind']}/{r['distress_id']}"]["strips"] == 1
    # potholes.laz: the final potholes' points, numbered as their candidates; the candidates' cloud has the lids' too
    final = read_cloud(res["distresses"].outputs["cloud"].path)
    every = read_cloud(res["potholes"].outputs["cloud"].path)
    rank = {c["pothole_id"]: i + 1 for i, c in enumerate(read_rows(res["potholes"].outputs["potholes"].path))}
    assert set(np.unique(final.extra["pothole"])) == {rank[p["pothole_id"]] for p in potholes}
    lids = {rank[pid] for pid, kind in not_potholes.items() if kind == "manhole"}
    assert lids & set(np.unique(every.extra["pothole"])) and not lids & set(np.unique(final.extra["pothole"]))
    assert sum(p["n_points"] for p in potholes) == len(final)
