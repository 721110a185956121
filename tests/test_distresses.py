"""The distress classifier: straightedge gaps, and a generated road with lids, a rut and a patch run through
the declared pothole chain into a store (lids are manholes and never potholes; both tables indexed)."""

import math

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
    with Session.open(store, survey_id="d1") as session:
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
