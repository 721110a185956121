"""Recordings read back from real .rrd files: faithful at map coordinates, one layout per job, bounded."""

from __future__ import annotations

import numpy as np

from stages.potholes import pointcloud_import
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.recording import blueprint_views, entity_summary, logged_values, survey_origins
from storage.runner import Session


def _origin(path, entity: str) -> np.ndarray:
    values = [logged_values(path, entity, f"origin_{axis}") for axis in "xyz"]
    assert all(len(v) == 1 for v in values), values
    assert np.array_equal(survey_origins(path)[entity], [v[0] for v in values])
    return np.array([v[0] for v in values], dtype=np.float64)


def test_utm_cloud_reads_back_within_a_millimetre(tmp_path):
    rng = np.random.default_rng(3)
    n = 30_000
    xyz = np.c_[rng.uniform(0, 60, n) + 580_123.4567, rng.uniform(0, 7, n) + 4_550_321.9876, rng.normal(212.3, 0.01, n)]
    src = write_las(tmp_path / "utm.laz", Cloud(xyz=xyz, rgb=rng.integers(0, 255, (n, 3))))
    with Session.open(tmp_path / "store", survey_id="utm") as s:
        art = s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(units="m"), {"source": src}).outputs["cloud"]
    laz = read_cloud(art.path).xyz
    assert np.abs(laz[:, 1]).min() > 4.5e6  # map coordinates, where float32 steps are 0.5 m
    origin = _origin(s.recording_path, "/world/utm")
    logged = np.array(logged_values(s.recording_path, "/world/utm/cloud/imported", "Points3D:positions"))
    assert logged.shape == laz.shape and logged.dtype == np.float64  # float32 in the file, widened by arrow
    err = np.abs(logged + origin - laz).max()
    assert err < 1e-3, f"{err * 1000:.3f} mm"
    translation = logged_values(s.recording_path, "/world/utm", "Transform3D:translation")
    assert np.array_equal(np.array(translation[-1]), origin)  # the viewer's transform holds the origin exactly
    distinct = len(np.unique(laz[:, 1]))
    assert len(np.unique(logged[:, 1])) >= 0.99 * distinct > 100 * len(np.unique(laz[:, 1].astype(np.float32)))


UTM = np.array([580_000.0, 4_550_000.0, 200.0])


def test_pothole_job_recording_opens_on_the_road_and_outlines(tmp_path, capsys):
    from potholes_fixture import BOWLS, road_patch

    from flows import pipelines
    from flows.pipelines import POTHOLES
    from storage.catalog import Catalog

    xyz, matrix = road_patch(n=80_000)
    level_xy = ((xyz - matrix[:3, 3]) @ matrix[:3, :3])[:, :2]
    weak = BOWLS[2]  # seen by one view only: rejected, with its reason
    views = np.where(np.hypot(*(level_xy - [weak.x, weak.y]).T) < 2 * weak.radius, 1, 3).astype(np.uint8)
    src = write_las(tmp_path / "utm.laz", Cloud(xyz + UTM, extra={"views_agreeing": views}, meta={"input_units": "m"}))
    with Session.open(tmp_path / "store", survey_id="p1") as s:
        pipelines.run(s, POTHOLES, {"input": src}, {"pointcloud_import": {"units": "m"}})
    path = s.recording_path
    summary = entity_summary(path)
    potholes = Catalog(tmp_path / "store" / "catalog.duckdb").rows(
        "SELECT pothole_id, x, y, max_depth_m FROM potholes WHERE survey_id = 'p1'")
    assert len(potholes) >= 2
    origin = _origin(path, "/world/p1")
    for p in potholes:
        entity = f"/world/p1/potholes/{p['pothole_id']}"
        assert summary[entity]["strips"] == 1 and summary[entity]["labels"] == 1, summary.get(entity)
        assert f"{1000 * p['max_depth_m']:.0f} mm" in logged_values(path, entity, "LineStrips3D:labels")[0]
        assert logged_values(path, entity, "max_depth_m") == [p["max_depth_m"]]
        ring = np.array(logged_values(path, entity, "LineStrips3D:strips")[0]) + origin
        assert np.hypot(*(ring[:, :2].mean(axis=0) - [p["x"], p["y"]])) < 0.3  # the outline is around it
    assert any("one_view" in label for label in logged_values(path, "/world/p1/potholes/rejected",
                                                                  "LineStrips3D:labels"))
    views = {v["class"]: v for v in blueprint_views(path)}
    assert {"3D", "2D", "TextDocument"} <= set(views)
    hidden = set(views["3D"]["hidden"])
    assert {"/world/p1/cloud/imported", "/world/p1/cloud/clean", "/world/p1/cloud/road",
            "/world/p1/potholes/rejected"} <= hidden
    assert "/world/p1/cloud/elevation" not in hidden  # the final road, coloured by elevation to its surface
    assert summary["/world/p1/cloud/elevation"]["colors"] == summary["/world/p1/cloud/road"]["positions"]
    plane = next(e for e in summary if e.endswith("/plane"))
    assert summary[plane]["albedo_factor"] == 1  # coloured by its residual, not white
    assert len(blueprint_views(path)) <= 6

    from flows.cli import main

    capsys.readouterr()
    assert main(["open", "p1", "--pothole", potholes[0]["pothole_id"], "--no-viewer", "--store",
                 str(tmp_path / "store")]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-2] == str(path) and printed[-1].endswith(".rbl")
    (focus,) = blueprint_views(printed[-1])
    assert focus["class"] == "3D" and focus["origin"] == "/world/p1"


def test_sign_job_recording_has_one_camera_with_its_boxes_on_the_frame_timeline(tmp_path):
    from flows.cli import main
    from stages.synth.signs import SignSceneParams, make_sign_scenes

    scenes = tmp_path / "scenes"
    make_sign_scenes(SignSceneParams(n_frames=3, seed=3, max_range_m=25.0, width=621, height=188, fx=360.77,
                                     supersample=1), scenes)
    store = tmp_path / "store"
    assert main(["signs", str(scenes), "--out", str(tmp_path / "out"), "--store", str(store),
                 "--detections", str(scenes / "label_2"), "--survey", "k1"]) == 0
    path = next((store / "recordings" / "k1").glob("*.rrd"))
    summary = entity_summary(path)
    assert summary["/signs/camera"]["translation"] == 3  # one camera entity, a pose per frame
    assert summary["/signs/camera/image"]["image_from_camera"] == 3 and summary["/signs/camera/image"]["blob"] == 3
    assert summary["/signs/camera/image/depth"]["buffer"] == 3
    for marks in ("detections", "tight", "refined"):
        assert summary[f"/signs/camera/image/{marks}"]["centers"] >= 3, marks
    assert summary["/signs/boxes3d"]["centers"] >= 3 and summary["/signs/points"]["positions"] > 100
    assert not any(part.isdigit() for e in summary for part in e.split("/"))  # nothing per frame in the paths
    views = {v["name"]: v for v in blueprint_views(path)}
    assert views["signs/camera"]["class"] == "2D" and views["signs/camera depth"]["class"] == "2D"
    assert views["3D signs"]["origin"] == "/signs" and len(views) <= 6
    assert summary["/signs/table"]["text"] == 3 and views["signs"]["class"] == "TextDocument"  # a table per frame
