"""Recordings read back from real .rrd files: faithful at map coordinates, one layout per job, bounded."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from stages.potholes import pointcloud_import
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.recording import blueprint_views, entity_summary, logged_values, survey_origins, values_at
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
    assert [v["origin"] for v in blueprint_views(path) if v["class"] == "3D"] == ["/world/p1"]  # one world
    # the layout is at the file's head: a viewer reading it draws the layout's views, not its own guess, while
    # the clouds arrive (rerun's own reader, printing the file's messages in order)
    printed = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "print", str(path)],
                             capture_output=True, text=True, check=True).stdout
    assert 0 < printed.index("Blueprint,") < printed.index(" - /world/p1/")

    from flows.cli import main

    capsys.readouterr()
    assert main(["open", "p1", "--pothole", potholes[0]["pothole_id"], "--no-viewer", "--store",
                 str(tmp_path / "store")]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-2] == str(path) and printed[-1].endswith(".rbl")
    (focus,) = blueprint_views(printed[-1])
    assert focus["class"] == "3D" and focus["origin"] == "/world/p1"


def test_a_surveys_sfm_cloud_does_not_hide_its_road():
    """SfM's sparse cloud is under `sfm/cloud/`, not a chunk's `chunks/<k>/cloud/`: the final road stays shown."""
    from storage.recording import default_hidden

    logged = {f"world/s/cloud/{c}": "Points3D" for c in ("imported", "clean", "road", "elevation")}
    logged["world/s/sfm/cloud/sparse"] = "Points3D"
    hidden = default_hidden(logged, "world/s")
    assert "world/s/cloud/elevation" not in hidden and "world/s/sfm" in hidden
    assert {"world/s/cloud/imported", "world/s/cloud/clean", "world/s/cloud/road"} <= set(hidden)


def test_sign_job_recording_has_one_camera_with_its_boxes_on_the_frame_timeline(tmp_path):
    from flows.cli import main
    from stages.synth.signs import SignSceneParams, make_sign_scenes

    scenes = tmp_path / "scenes"
    make_sign_scenes(SignSceneParams(n_frames=3, seed=3, max_range_m=25.0, width=621, height=188, fx=360.77,
                                     supersample=1), scenes)
    (scenes / "label_2" / "000001.txt").write_text("")  # a frame without signs: nothing of frame 0 stays on it
    store = tmp_path / "store"
    assert main(["signs", str(scenes), "--out", str(tmp_path / "out"), "--store", str(store),
                 "--detections", str(scenes / "label_2"), "--survey", "k1"]) == 0
    path = next((store / "recordings" / "k1").glob("*.rrd"))
    summary = entity_summary(path)
    assert summary["/signs/camera"]["translation"] == 3  # one camera entity, a pose per frame
    assert summary["/signs/camera/image"]["image_from_camera"] == 3 and summary["/signs/camera/image"]["blob"] == 3
    assert summary["/signs/camera/image/depth"]["buffer"] == 3
    for marks in ("detections", "tight", "refined"):
        assert summary[f"/signs/camera/image/{marks}"]["centers"] >= 2, marks
    assert summary["/signs/boxes3d"]["centers"] >= 2 and summary["/signs/points"]["positions"] > 100
    for entity, component in (("/signs/camera/image/detections", "Boxes2D:centers"),
                              ("/signs/camera/image/tight", "Boxes2D:centers"),
                              ("/signs/camera/image/mask", "LineStrips2D:strips"),
                              ("/signs/camera/image/refined", "Boxes2D:centers"),
                              ("/signs/boxes3d", "Boxes3D:centers"), ("/signs/points", "Points3D:positions")):
        shown = values_at(path, entity, component, [0, 1, 2])
        assert shown[0] and not shown[1] and shown[2], (entity, {f: len(v) for f, v in shown.items()})
    masks = np.load(next((store / "surveys" / "k1").rglob("masks.npz")))
    polys = [masks[f"poly_{i}"] for i in range(len(masks["frame"])) if masks["frame"][i] == "000000"]
    drawn = values_at(path, "/signs/camera/image/mask", "LineStrips2D:strips", [0])[0]
    assert len(drawn) == len(polys) >= 1  # each sign's mask outline, closed, on the image it was cut from
    scale = logged_values(path, "/signs/camera/image", "Pinhole:resolution")[0][0] / 621  # the image's downsampling
    for strip, poly in zip(drawn, polys):
        assert np.allclose(np.array(strip)[:-1], scale * poly, atol=1e-3) and strip[0] == strip[-1]
    assert not any(part.isdigit() for e in summary for part in e.split("/"))  # nothing per frame in the paths
    views = {v["name"]: v for v in blueprint_views(path)}
    assert views["signs/camera"]["class"] == "2D" and views["signs/camera depth"]["class"] == "2D"
    assert views["3D signs"]["origin"] == "/signs" and len(views) <= 6
    assert [v["name"] for v in views.values() if v["class"] == "3D"] == ["3D signs"]  # one world
    assert len(summary) <= 20  # bounded: one entity per kind of mark, none per frame or sign
    assert summary["/signs/table"]["text"] == 2 and views["signs"]["class"] == "TextDocument"  # per frame with signs


def test_marks_of_a_frame_are_cleared_on_frames_without_them(tmp_path):
    """A sign seen on frames 0 and 2 only: on frame 1 (and after 2) the viewer shows no box, 2D or 3D, nor
    its mask outline; the camera itself stays; the stage timeline still shows the stage's last frame."""
    from storage.recording import RerunRecorder, values_at

    rec = RerunRecorder(tmp_path / "r.rrd", "rid", "world/k")
    rec.set_stage(0, "depth")
    K = np.array([[100.0, 0, 64], [0, 100, 32], [0, 0, 1]])
    for frame in range(4):
        rec.set_frame(frame)
        rec.camera("/signs/camera", K, (np.eye(3), np.zeros(3)), image=np.zeros((64, 128, 3), np.uint8))
    rec.set_stage(1, "signs")
    for frame in (0, 2):
        rec.set_frame(frame)
        rec.boxes2d("/signs/camera/image/refined", [[10, 10, 20, 30]], labels=["stop"])
        rec.lines2d("/signs/camera/image/mask", [[[10, 10], [20, 10], [15, 30], [10, 10]]])
        rec.boxes3d("/signs/boxes3d", [[0.0, 0.0, 10.0 + frame]], [[0.3, 0.3, 0.05]])
    rec.close()
    path = tmp_path / "r.rrd"
    frames = [0, 1, 2, 3]
    for entity, component in (("/signs/camera/image/refined", "Boxes2D:centers"),
                              ("/signs/camera/image/mask", "LineStrips2D:strips"),
                              ("/signs/boxes3d", "Boxes3D:centers")):
        shown = values_at(path, entity, component, frames)
        assert [len(shown[f]) for f in frames] == [1, 0, 1, 0], (entity, shown)
    assert values_at(path, "/signs/camera/image/refined", "Boxes2D:centers", [2])[2] == [[15.0, 20.0]]
    assert values_at(path, "/signs/boxes3d", "Boxes3D:centers", [1, 2], timeline="stage")[1] == [[0.0, 0.0, 12.0]]
    assert all(values_at(path, "/signs/camera", "Transform3D:translation", frames)[f] for f in frames)
