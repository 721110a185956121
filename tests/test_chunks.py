"""Long drives in chunks: the split streams in bounded pieces, the merge keeps each pothole once and whole,
and a chunked run gives the unchunked run's potholes (real LAZ, real stages, real DuckDB and recording)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flows import pipelines
from flows.pipelines import POTHOLES, POTHOLES_CHUNKED, Chunked
from stages.potholes.chunk_split import ChunkParams, read_plan
from stages.synth.long_road import long_road_params, planned_cuts, plant_potholes, write_long_cloud
from stages.synth.road import make_road
from storage.catalog import Catalog
from storage.pointcloud import Cloud, LasAppender, LasChunks, read_cloud, write_las
from storage.runner import Session
from storage.stage import run_plain
from storage.tables import read_rows

LENGTH, POINTS = 40.0, 300_000
SPLIT = {"chunk_m": 20.0, "overlap_m": 5.0}


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 40 m road with a pothole planted on the cut a 20 m chunking makes, run whole and in chunks."""
    folder = tmp_path_factory.mktemp("chunks")
    scene = make_road(long_road_params(LENGTH, seed=3))
    before = {f.pothole_id for f in scene.potholes}
    cuts = planned_cuts(scene, POINTS, ChunkParams(**SPLIT), seed=3)
    scene = plant_potholes(scene, cuts, seed=3)
    planted = [t for t in scene.truth_table() if t["pothole_id"] not in before]
    path = folder / "drive.laz"
    write_long_cloud(path, scene, POINTS, seed=3, piece_m=15.0)
    with Session.open(None, survey_id="whole") as session:
        whole = pipelines.run(session, POTHOLES, {"input": path})
        whole_rows = read_rows(whole["distresses"].outputs["potholes"].path)
    store = folder / "store"
    with Session.open(store, survey_id="long", flow="potholes") as session:
        res = pipelines.run_chunked(session, POTHOLES_CHUNKED, {"input": path}, {"chunk_split": SPLIT})
        recording = session.recording_path
        chunk_rows = [read_rows(c["distresses"].outputs["potholes"].path) for c in res["chunks"]]
        merged = read_rows(res["merge"].outputs["potholes"].path)
        plan = res["split"].outputs["plan"].path
    return {"path": path, "cuts": cuts, "planted": planted, "truth": scene.truth_table(), "whole": whole_rows,
            "merged": merged,
            "chunks": chunk_rows, "plan": plan, "store": store, "recording": recording, "folder": folder}


def near(rows, x, y, r):
    return [f for f in rows if math.hypot(f["x"] - x, f["y"] - y) <= r]


def test_a_pothole_on_a_cut_is_found_once_and_whole(drive):
    plan, axis = read_plan(drive["plan"])
    assert len(plan["chunks"]) == 2 and len(drive["planted"]) == 1
    p = drive["planted"][0]
    r = max(0.5 * p["diameter_m"], 0.1)
    cut = plan["chunks"][1]["core"][0]
    assert abs(axis.station(np.array([[p["x"], p["y"], p["z"]]]))[0] - cut) < 0.5 * p["diameter_m"]  # on the cut
    assert all(len(near(rows, p["x"], p["y"], r)) == 1 for rows in drive["chunks"])  # both chunks saw it ...
    merged, whole = near(drive["merged"], p["x"], p["y"], r), near(drive["whole"], p["x"], p["y"], r)
    assert len(merged) == 1 and len(whole) == 1  # ... the survey has it once
    # each within the pothole bench's 1 mm of the truth (so within 2 mm of each other: a chunk's own road
    # plane, fitted over a shorter stretch, may put it a millimetre the other side)
    assert abs(merged[0]["max_depth_m"] - p["max_depth_m"]) <= 0.001
    assert abs(whole[0]["max_depth_m"] - p["max_depth_m"]) <= 0.001
    # whole, not a half: the two runs' grids differ (each chunk levels its own stretch), and one ring of 2 cm
    # cells round this 0.62 m pothole is 13% of its area (truth 0.301 m2: whole run 0.256, merged 0.298)
    assert abs(merged[0]["area_m2"] - whole[0]["area_m2"]) <= 0.2 * whole[0]["area_m2"]


def test_chunked_run_finds_the_unchunked_runs_potholes(drive):
    merged, whole = drive["merged"], drive["whole"]
    assert len({m["pothole_id"] for m in merged}) == len(merged)
    assert [m["s_m"] for m in merged] == sorted(m["s_m"] for m in merged)
    for w in whole:  # every pothole of some size (the smallest are at the grid's mercy in either run)
        if w["diameter_m"] >= 0.3:
            m = near(merged, w["x"], w["y"], 0.5 * w["diameter_m"])
            assert len(m) == 1, f"{w['pothole_id']} at ({w['x']:.2f}, {w['y']:.2f}) found {len(m)} times"
            # under water the points are the water's: its depth is the waterline's, which each grid draws
            # differently (a 130 mm pothole the water filled: 59 and 65 mm)
            if not any(t["water_filled"] for t in near(drive["truth"], w["x"], w["y"], 0.5 * w["diameter_m"])):
                assert abs(m[0]["max_depth_m"] - w["max_depth_m"]) <= 0.003
    large = [m for m in merged if m["diameter_m"] >= 0.3]
    assert all(near(whole, m["x"], m["y"], 0.5 * m["diameter_m"]) for m in large)


def test_the_survey_gets_one_merged_table_and_a_bounded_recording(drive):
    from storage.recording import blueprint_views, entity_summary

    cat = Catalog(drive["store"] / "catalog.duckdb")
    rows = cat.rows("SELECT pothole_id, x, y FROM potholes WHERE survey_id = 'long' ORDER BY pothole_id")
    assert [r["pothole_id"] for r in rows] == [m["pothole_id"] for m in drive["merged"]]
    source = cat.rows("SELECT DISTINCT a.stage, a.kind FROM artifacts a WHERE a.artifact_id IN "
                      "(SELECT artifact_id FROM potholes WHERE survey_id = 'long')")
    assert source == [{"stage": "chunk_merge", "kind": "potholes"}]
    summary = entity_summary(drive["recording"])
    roads = [e for e in summary if "/chunks/" in e and e.endswith("/cloud/road")]
    assert len(roads) == 2
    hidden = {e for v in blueprint_views(drive["recording"]) if v["class"] == "3D" for e in v["hidden"]}
    shown = [e for e in summary if "/cloud/" in e and "/note" not in e and "/" + e.lstrip("/") not in hidden]
    assert sorted(shown) == sorted(e for e in summary if "/chunks/" in e and e.endswith("/cloud/elevation"))


def test_split_is_the_same_whatever_the_piece_size(drive, tmp_path):
    small = run_plain(pipelines.POTHOLES_CHUNKED.split.stage(), ChunkParams(**SPLIT, read_points=37_000),
                      {"source": drive["path"]}, tmp_path / "small")
    plan, axis = read_plan(small.outputs["plan"])
    assert json.loads(open(drive["plan"]).read())["chunks"] == plan["chunks"]
    n_core, total = 0, len(read_cloud(drive["path"]))
    for c in plan["chunks"]:
        cloud = read_cloud(small.outputs[c["output"]])
        s = axis.station(cloud.xyz)
        assert c["window"][0] <= s.min() and s.max() < c["window"][1]
        assert {"label", "feature_id"} <= set(cloud.extra) and cloud.meta["input_units"] == "m"
        n_core += int(((s >= c["core"][0]) & (s < c["core"][1])).sum())
    assert n_core == total  # the cores partition the drive; windows overlap


def test_streaming_reader_and_writer_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    cloud = Cloud(rng.uniform(0, 50, (10_000, 3)), rng.integers(0, 255, (10_000, 3)),
                  {"label": rng.integers(0, 9, 10_000).astype(np.uint8)}, {"units": "m"})
    path = write_las(tmp_path / "a.laz", cloud)
    pieces = list(LasChunks(path, points=3_000))
    assert [len(p) for p in pieces] == [3_000, 3_000, 3_000, 1_000]
    out = LasAppender(tmp_path / "b.laz", pieces[0], cloud.xyz.min(axis=0), cloud.xyz.max(axis=0))
    for p in pieces:
        out.append(p)
    out.close()
    back = read_cloud(tmp_path / "b.laz")
    assert np.abs(back.xyz - cloud.xyz).max() < 1e-4 and (back.rgb == cloud.rgb).all()
    assert (back.extra["label"] == cloud.extra["label"]).all() and back.meta["units"] == "m"
    aborted = LasAppender(tmp_path / "c.laz", pieces[0], cloud.xyz.min(axis=0), cloud.xyz.max(axis=0))
    aborted.append(pieces[0])
    aborted.close(ok=False)
    assert not (tmp_path / "c.laz").exists() and not list(tmp_path.glob(".c.laz*"))


def test_chunked_declaration_is_wired():
    p = POTHOLES_CHUNKED
    assert isinstance(p, Chunked) and p.each == POTHOLES.between(after="pointcloud_import")
    written = {s.name: set(s.stage().outputs) for s in p.each}
    for ref in p.per_chunk:
        step, _, name = ref.partition(".")
        assert name in written[step]
    assert set(p.split.stage().outputs) == {"plan"} and set(p.merge.stage().inputs) == {"plan"}


def test_chunked_cli_refuses_a_ply_in_one_line(tmp_path, cli):
    from conftest import plane_cloud

    from storage.pointcloud import write_cloud

    ply = write_cloud(tmp_path / "road.ply", plane_cloud())
    rc, out, err = cli("potholes", ply, "--out", tmp_path / "out", "--chunk-m", "20")
    assert rc != 0 and "only LAS/LAZ can be streamed" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
