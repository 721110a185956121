"""A short rendered drive through ingest -> SfM -> dense -> scale, checked against its exact truth."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from bench.survey import align_to_truth, road_height_errors
from stages.survey import dense, ingest, scale, sfm
from stages.synth.drive import DriveParams, write_drive
from stages.synth.render import RenderParams
from stages.synth.road import RoadParams, make_road
from storage.pointcloud import read_cloud
from storage.stage import StageError, run_plain
from storage.tables import read_rows, table_meta, write_table

SCENE = RoadParams(seed=0)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    render = RenderParams(width=320, height=180, fps=15, duration_s=2.0)
    write_drive(make_road(SCENE), root / "drive", DriveParams(render=render, write_mcap=False))
    return root


@pytest.fixture(scope="module")
def reconstruction(drive):
    out = {"ingest": run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": drive / "drive"}, drive / "ingest")}
    frames = out["ingest"].outputs["frames"]
    out["sfm"] = run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": frames}, drive / "sfm")
    return out


def test_drive_folder(drive):
    meta = json.loads((drive / "drive" / "drive.json").read_text())
    assert meta["camera_height_m"] == 1.5 and meta["intrinsics"]["width"] == 320
    poses = read_rows(drive / "drive" / "poses.parquet")
    assert len(poses) == 30
    scene = make_road(SCENE)
    c = np.array([[p["cx"], p["cy"], p["cz"]] for p in poses])
    # the camera rides 1.5 m above the road, 5 m/s
    assert np.allclose(c[:, 2] - scene.height(c[:, 0], c[:, 1]), 1.5)
    assert np.allclose(np.linalg.norm(np.diff(c[:, :2], axis=0), axis=1), 5 / 15, rtol=0.02)


def test_sfm_registers_keyframes(reconstruction):
    io = reconstruction["sfm"]
    assert io.metrics["registered_fraction"] >= 0.95, io.metrics
    assert io.metrics["n_models"] == 1 and io.metrics["sparse_points"] > 150
    assert io.metrics["pose_init"] == "gnss"  # the drive has GNSS (0.3 m noise) and the mounting pitch
    cams = read_rows(io.outputs["cameras"])
    assert all(c["camera_model"] == "PINHOLE" and abs(c["fx"] - 228.5) < 0.1 for c in cams)  # known intrinsics held
    # the mounting pitch to the road as SfM sees it: the render's -15 degrees (the car pitching with the grade)
    assert io.metrics["camera_pitch_to_road_deg"] == pytest.approx(-15.0, abs=0.5), io.metrics


def test_sfm_is_reproducible(drive, reconstruction, tmp_path):
    frames = reconstruction["ingest"].outputs["frames"]
    again = run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": frames}, tmp_path / "sfm")

    def poses(io):
        return np.array([[c[k] for k in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")]
                         for c in read_rows(io.outputs["cameras"])])

    assert np.array_equal(poses(again), poses(reconstruction["sfm"]))


def path_error(sfm_io, frames_path, drive_dir) -> float:
    """RMS of model 0's camera centres from the true ones after a similarity fitted to the centres, as a fraction
    of the path length (centres only: the SfM frame's unit is arbitrary, so no lever arm off the path is)."""
    from stages.geometry.transform import umeyama

    cams = [r for r in read_rows(sfm_io.outputs["cameras"]) if r["model"] == 0]
    truth = {r["frame"]: r for r in read_rows(drive_dir / "poses.parquet")}
    frame_of = {f["keyframe"]: f["frame_index"] for f in read_rows(frames_path)}
    est = np.array([[c["cx"], c["cy"], c["cz"]] for c in cams])
    true = np.array([[truth[frame_of[c["keyframe"]]][k] for k in ("cx", "cy", "cz")] for c in cams])
    s, R, t = umeyama(est, true, with_scale=True)
    path = np.linalg.norm(np.diff(true, axis=0), axis=1).sum()
    return float(np.sqrt(np.mean(np.sum((s * est @ R.T + t - true) ** 2, axis=1))) / path)


def test_sfm_follows_the_true_path(drive, reconstruction):
    assert path_error(reconstruction["sfm"], reconstruction["ingest"].outputs["frames"], drive / "drive") < 0.01  # 0.0015


def test_known_intrinsics_without_gnss_map_globally(drive, tmp_path):
    """A forward drive with its intrinsics but no GNSS (a dash cam given --focal-px) goes to global SfM: COLMAP's
    incremental mapper falls into the road plane's two-fold ambiguity there (on this drive 8 of its 13 keyframes,
    the path 11% off)."""
    bare = tmp_path / "drive"
    shutil.copytree(drive / "drive", bare)
    (bare / "gnss.csv").unlink()
    frames = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": bare}, tmp_path / "ingest").outputs["frames"]
    io = run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": frames}, tmp_path / "sfm")
    assert io.metrics["pose_init"] == "global" and io.metrics["n_models"] == 1, io.metrics
    assert io.metrics["registered_fraction"] >= 0.95, io.metrics
    assert path_error(io, frames, bare) < 0.01  # 0.0036 here
    # a bare focal length (--focal-px): the focal held, the lens's k1 still estimated
    io = run_plain(sfm.STAGE, sfm.SfmParams(focal_px=228.5), {"frames": frames}, tmp_path / "sfm_focal")
    cams = read_rows(io.outputs["cameras"])
    assert io.metrics["pose_init"] == "global" and all(c["camera_model"] == "SIMPLE_RADIAL" for c in cams)
    assert io.metrics["focal_px"] == 228.5 and abs(io.metrics["k1"]) < 0.05, io.metrics  # the render has no distortion
    assert path_error(io, frames, bare) < 0.01  # 0.0036


def test_an_estimated_lens_comes_with_its_uncertainty(reconstruction, tmp_path):
    """Without intrinsics (and the pitch not used) the mapper estimates the focal length and k1; bundle
    adjustment's covariance gives their 1-sigma. This 2 s forward drive splits the mapper (its largest piece
    3 keyframes, focal 279 +- 20 px for 228.5: 2.5 sigma), so the pieces are kept (stitch_below 0) to look at that
    lens; with global_from_mapper, global SfM maps the whole drive again from it, in one model."""
    frames = reconstruction["ingest"].outputs["frames"]
    params = sfm.SfmParams(use_known_intrinsics=False, focal_from_pitch=False, stitch_below=0.0)
    io = run_plain(sfm.STAGE, params, {"frames": frames}, tmp_path / "sfm")
    m = io.metrics
    assert m["mapping"] == "mapper" and 0 < m["focal_px_std"] < 0.2 * m["focal_px"], m
    assert 0 < m["k1_std"] < np.inf, m  # 8 here: three keyframes hardly pin k1, and its sigma says so
    assert abs(m["focal_px"] - 228.5) < 4 * m["focal_px_std"], m  # the drive's true focal, within 4 sigma
    assert any("--focal-px" in w and f"estimated at {m['focal_px']:.0f} px" in w for w in io.warnings), io.warnings
    again = run_plain(sfm.STAGE, replace(params, global_from_mapper=True), {"frames": frames}, tmp_path / "sfm_global")
    assert again.metrics["mapping"] == "mapper+global" and again.metrics["n_models"] == 1, again.metrics
    assert again.metrics["registered_fraction"] >= 0.95, again.metrics
    assert again.metrics["focal_px"] == pytest.approx(m["focal_px"]) and again.metrics["focal_px_std"] == m["focal_px_std"]


def test_a_drive_the_mapper_cannot_hold_is_mapped_whole_at_an_assumed_focal(drive, reconstruction, tmp_path):
    """No intrinsics, and an incremental mapper that builds nothing (every pair below its match floor, as a
    split forward drive's pieces are too small): global SfM at COLMAP's prior focal, with a warning naming the
    flag that gives the true one."""
    frames = reconstruction["ingest"].outputs["frames"]
    io = run_plain(sfm.STAGE, sfm.SfmParams(use_known_intrinsics=False, focal_from_pitch=False,
                                            mapper_options={"min_num_matches": 100000}), {"frames": frames}, tmp_path / "sfm")
    assert io.metrics["mapping"] == "global_assumed_focal" and io.metrics["n_models"] == 1, io.metrics
    assert io.metrics["registered_fraction"] >= 0.95 and io.metrics["focal_px"] == pytest.approx(1.2 * 320)
    assert any("--focal-px" in w for w in io.warnings)
    assert path_error(io, frames, drive / "drive") < 0.01  # 0.0017 at a focal 68% too long


@pytest.mark.parametrize("with_gnss", [True, False])
def test_a_known_pitch_gives_the_focal(drive, tmp_path, with_gnss):
    """No intrinsics but the mounting pitch (drive.json's -15 degrees): the road's horizon lies f * tan(pitch)
    above the centre, where SfM sees it at any focal, so the pitch gives the focal length; then SfM as if the
    focal were known (GNSS-initialised where the drive has GNSS, else global)."""
    bare = tmp_path / "drive"
    shutil.copytree(drive / "drive", bare)
    if not with_gnss:
        (bare / "gnss.csv").unlink()
    frames = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": bare}, tmp_path / "ingest").outputs["frames"]
    io = run_plain(sfm.STAGE, sfm.SfmParams(use_known_intrinsics=False), {"frames": frames}, tmp_path / "sfm")
    m = io.metrics
    assert m["pose_init"] == "pitch_focal" and m["n_models"] == 1, m
    assert m["mapping"] == ("gnss_pitch_focal" if with_gnss else "global_pitch_focal"), m
    assert m["focal_px"] == pytest.approx(228.5, rel=0.05), m  # the mapper's own estimate: 279 (22% long)
    assert m["camera_pitch_to_road_deg"] == pytest.approx(-15.0, abs=0.5), m  # consistent at the focal it gave
    assert any("--focal-px" in w and "camera pitch of -15" in w for w in io.warnings), io.warnings
    assert path_error(io, frames, bare) < 0.01  # 0.0015-0.0042


@pytest.fixture(scope="module")
def metric(drive, reconstruction):
    frames = reconstruction["ingest"].outputs["frames"]
    cams, sparse = reconstruction["sfm"].outputs["cameras"], reconstruction["sfm"].outputs["sparse"]
    params = dense.DenseParams(ref_stride=2, n_planes=24, fine_planes=7, threads=1)
    d = run_plain(dense.STAGE, params, {"frames": frames, "cameras": cams, "sparse": sparse}, drive / "dense")
    m = run_plain(scale.STAGE, scale.ScaleParams(), {"cloud": d.outputs["cloud"], "cameras": cams, "frames": frames},
                  drive / "scale")
    return d, m


def test_dense_cloud_and_metric_frame(metric):
    d, m = metric
    assert d.metrics["dense_points"] > 2000 and d.metrics["consistent_fraction"] > 0.15, d.metrics
    cloud = read_cloud(d.outputs["cloud"])
    assert "confidence" in cloud.extra and cloud.rgb is not None
    assert m.metrics["scale_method"] == "camera_height"
    metric_cloud = read_cloud(m.outputs["cloud"])
    assert metric_cloud.meta["units"] == "m"
    # in the levelled metric frame every camera rides ~1.5 m above the reconstructed road below it
    from scipy.spatial import cKDTree

    tree = cKDTree(metric_cloud.xyz[:, :2])
    heights = []
    for c in read_rows(m.outputs["cameras"]):
        idx = tree.query_ball_point([c["cx"], c["cy"]], 1.0)
        if len(idx) > 50:
            heights.append(c["cz"] - np.median(metric_cloud.xyz[idx, 2]))
    assert len(heights) >= 3 and abs(np.median(heights) - 1.5) < 0.05, heights


def test_each_dense_point_knows_the_road_its_matching_window_spans(metric):
    """`footprint`: the window's extent on the road at the finest view of the point, a length scaled to metres
    with the cloud; never finer than the window at the nearest camera's range, and coarser with range."""
    d, m = metric
    sfm_cloud, metric_cloud = read_cloud(d.outputs["cloud"]), read_cloud(m.outputs["cloud"])
    assert metric_cloud.meta["length_columns"] == ["footprint"]
    s = m.metrics["scale"]
    assert np.allclose(metric_cloud.extra["footprint"], s * sfm_cloud.extra["footprint"], rtol=1e-5)
    cams = read_rows(m.outputs["cameras"])
    centres = np.array([[c["cx"], c["cy"], c["cz"]] for c in cams])
    nearest = np.min(np.linalg.norm(metric_cloud.xyz[:, None] - centres[None], axis=2), axis=1)
    across = dense.DenseParams().window * nearest / cams[0]["fx"]  # 320 px wide: the depth maps' own focal
    foot = metric_cloud.extra["footprint"]
    assert np.all(foot >= 0.999 * across)
    assert 1.2 < np.median(foot / across) < 3.0  # stretched along the view by the grazing angle (the road at 2-6 m)
    # coarser farther out (the nearest camera is not always the one that saw a point; medians 0.15 and 0.25 m)
    near, far = np.median(foot[nearest < 3.0]), np.median(foot[nearest >= 4.0])
    assert far > 1.3 * near, (near, far)


def test_metric_road_matches_truth(drive, reconstruction, metric):
    _, m = metric
    frames = read_rows(reconstruction["ingest"].outputs["frames"])
    metric_cams = [r for r in read_rows(m.outputs["cameras"]) if r["model"] == 0]
    truth = {r["frame"]: r for r in read_rows(drive / "drive" / "poses.parquet")}
    s, _, _ = align_to_truth(metric_cams, truth, frames, with_scale=True)
    _, R, t = align_to_truth(metric_cams, truth, frames, with_scale=False)
    err = road_height_errors(make_road(SCENE), read_cloud(m.outputs["cloud"]).xyz @ R.T + t)
    assert abs(s - 1) < 0.05 and np.median(np.abs(err)) < 0.05


def test_scale_without_height_or_gnss_is_an_error(tmp_path, reconstruction, metric):
    d, _ = metric
    cams = reconstruction["sfm"].outputs["cameras"]
    with pytest.raises(StageError, match="metric scale cannot be set"):
        run_plain(scale.STAGE, scale.ScaleParams(method="gnss"), {"cloud": d.outputs["cloud"], "cameras": cams},
                  tmp_path / "out")


def test_sfm_needs_two_keyframes(tmp_path, reconstruction):
    rows = read_rows(reconstruction["ingest"].outputs["frames"])[:1]
    one = write_table(tmp_path / "frames.parquet", rows,
                      meta=table_meta(reconstruction["ingest"].outputs["frames"]))
    with pytest.raises(StageError, match="at least 2 keyframes"):
        run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": one}, tmp_path / "out")


def _plane_scene(n_road: int, n_car: int):
    """A camera (identity pose, y down) 1.5 m over a road, and a parked car's roof 1.0 m below it."""
    rng = np.random.default_rng(0)
    K = np.array([[228.5, 0, 160], [0, 228.5, 90], [0, 0, 1.0]])
    view = dense.View(0, K, np.eye(3), np.zeros(3), np.zeros((180, 320), np.float32), np.zeros((180, 320, 3), np.uint8))
    road = np.column_stack([rng.uniform(-2, 2, n_road), np.full(n_road, 1.5), rng.uniform(5, 15, n_road)])
    car = np.column_stack([rng.uniform(1, 2, n_car), np.full(n_car, 1.0), rng.uniform(5, 8, n_car)])
    return view, np.vstack([road, car]) + rng.normal(0, 0.003, (n_road + n_car, 3)), np.array([0.0, -1.0, 0.0])


def test_road_plane_guarded_by_the_drives_camera_height():
    view, pts, up = _plane_scene(n_road=40, n_car=200)
    _, alone = dense.local_road_plane(view, pts, up)
    assert abs(alone - 1.0) < 0.03  # more sparse points on the car than on the road: the car wins
    normal, guarded = dense.local_road_plane(view, pts, up, expected=1.48)
    assert guarded == 1.48 and np.allclose(normal, up)  # off the drive's height: the prior plane at that height
    view, pts, up = _plane_scene(n_road=200, n_car=40)
    _, found = dense.local_road_plane(view, pts, up, expected=1.45)
    assert abs(found - 1.5) < 0.01  # a road band near the expected height is measured, not replaced


def test_road_beyond_every_keyframes_range_is_swept_by_the_views_nearest_to_it():
    """Three level cameras 1 height apart over a flat road (y down): road that some camera sees within max_range
    is swept only within max_range; the road ahead of the last one, which no camera sees nearer, out to far_range."""
    K = np.array([[228.5, 0, 160], [0, 228.5, 90], [0, 0, 1.0]])
    views = [dense.View(k, K, np.eye(3), np.array([0.0, 0.0, -z]), np.zeros((180, 320), np.float32),
                        np.zeros((180, 320, 3), np.uint8)) for k, z in enumerate((0.0, 1.0, 2.0))]
    p = dense.DenseParams(max_range=4.0, far_range=12.0)  # the test's own far range
    rows = np.arange(91, 180)
    ground = 228.5 / (rows + 0.5 - 90)  # depth of the road seen by each row of the centre column
    first, last = (dense._road_mask(v, np.array([0.0, 1.0, 0.0]), 1.0, 1.0, views, p)[rows, 160]
                   for v in (views[0], views[2]))
    assert last[ground < 10.5].all() and not last[ground > 12.1].any()  # ahead of the last: out to far_range
    assert not first[(ground > 4.1) & (ground < 5.5)].any()  # ... there the last camera sees it within max_range
    assert first[(ground > 7.0) & (ground < 10.5)].all()  # beyond, within max_range of the best view: checked
    assert first[ground < 3.9].all()


def test_stills_far_apart_are_each_a_reference_and_swept_farther():
    """A video's keyframes (a third of a camera height apart) alternate as references within max_range; stills
    0.9 camera heights apart (the real 15-still sequence) are each a reference, the road kept out to
    sparse_max_range: between them each stretch of road is seen from afar only."""
    p = dense.DenseParams()
    video = np.c_[np.arange(20) * 0.5, np.zeros(20), np.zeros(20)]
    stills = np.c_[np.arange(15) * 1.35, np.zeros(15), np.zeros(15)]
    assert dense.sweep_plan(video, 1.5, p) == (p.ref_stride, p)
    stride, sparse = dense.sweep_plan(stills, 1.5, p)
    assert stride == 1 and sparse.max_range == p.sparse_max_range > p.max_range


def test_road_up_follows_the_sparse_road_under_a_rolled_hand_held_camera():
    """A walker's camera rolled 30 degrees over a tilted road: the image-up prior is 11 to 21 degrees off,
    the sparse road under each camera puts its up within a degree of the road's normal."""
    from scipy.spatial.transform import Rotation

    from stages.geometry.road_up import road_up_vectors

    rng = np.random.default_rng(1)
    normal = Rotation.from_euler("y", 5, degrees=True).apply([0.0, 0.0, 1.0])  # a 5 degree cross slope
    e1 = np.cross(normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    xy = rng.uniform([-3, -1], [3, 12], (3000, 2))
    road = xy[:, :1] * e1 + xy[:, 1:] * e2 + rng.normal(0, 0.003, (3000, 1)) * normal
    kerb = np.column_stack([rng.uniform(3, 3.2, 300), rng.uniform(-1, 12, 300), rng.uniform(0, 1, 300)])
    centres = np.array([1.2 * normal + s * e2 for s in np.linspace(0, 8, 9)])
    look = Rotation.from_euler("x", -120, degrees=True)  # camera z ahead and down, y down the road's image
    rotations = [(Rotation.from_euler("z", 30 * (-1) ** i, degrees=True) * look).as_matrix().T for i in range(9)]

    def off_deg(ups):
        return np.degrees(np.arccos(np.clip(np.abs(ups @ normal), -1, 1)))

    assert off_deg(road_up_vectors(rotations, centres)).min() > 10  # the no-roll prior: 11 and 21 degrees off
    fitted = road_up_vectors(rotations, centres, np.vstack([road, kerb]))
    assert off_deg(fitted).max() < 1.0 and (fitted @ normal > 0).all()


def test_survey_recording_has_one_camera_entity_in_the_metric_frame(drive, reconstruction, tmp_path):
    """sfm, dense and scale logging into one real .rrd: one camera entity with a pinhole and an image per
    keyframe on the frame timeline, the SfM frame tied to the metric one, entities not per frame."""
    from storage.recording import RerunRecorder, blueprint_views, entity_summary, logged_values

    frames = reconstruction["ingest"].outputs["frames"]
    rec = RerunRecorder(tmp_path / "survey.rrd", "rid", "world/sv")
    rec.set_stage(1, "sfm")
    s = run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": frames}, tmp_path / "sfm", rec=rec)
    cams, sparse = s.outputs["cameras"], s.outputs["sparse"]
    rec.set_stage(2, "dense")
    d = run_plain(dense.STAGE, dense.DenseParams(ref_stride=2, n_planes=24, fine_planes=7, threads=1),
                  {"frames": frames, "cameras": cams, "sparse": sparse}, tmp_path / "dense", rec=rec)
    rec.set_stage(3, "scale")
    io = run_plain(scale.STAGE, scale.ScaleParams(), {"cloud": d.outputs["cloud"], "cameras": cams, "frames": frames},
                   tmp_path / "scale", rec=rec)
    rec.close()
    path = tmp_path / "survey.rrd"
    summary = entity_summary(path)
    cams = read_rows(io.outputs["cameras"])
    assert summary["/world/sv/camera"]["translation"] == len(cams) >= 10
    assert summary["/world/sv/camera/image"]["image_from_camera"] == len(cams)
    assert summary["/world/sv/camera/image"]["blob"] == len(cams)  # the keyframe, downsampled
    assert summary["/world/sv/sfm/camera/image/depth"]["buffer"] == d.metrics["reference_views"]
    centres = np.array(logged_values(path, "/world/sv/camera", "Transform3D:translation"))
    assert np.allclose(centres, [[c["cx"], c["cy"], c["cz"]] for c in cams], atol=1e-4)  # the metric poses
    K = np.array(logged_values(path, "/world/sv/camera/image", "Pinhole:image_from_camera")[0]).reshape(3, 3).T
    w = logged_values(path, "/world/sv/camera/image", "Pinhole:resolution")[0][0]
    f = w / cams[0]["width"]  # the pinhole is in the logged image's pixels
    assert np.isclose(K[0, 0], cams[0]["fx"] * f) and np.isclose(K[0, 2], cams[0]["ppx"] * f)
    assert "/world" not in summary and summary["/world/sv"]["xyz"] == 1  # z up, as the world
    assert len(summary) <= 16 and not any(any(part.isdigit() for part in e.split("/")) for e in summary)
    # the SfM frame's transform maps its camera path onto the metric one
    T = np.array(table_meta(io.outputs["cameras"])["sfm_to_metric"])
    mat = np.array(logged_values(path, "/world/sv/sfm", "Transform3D:mat3x3")[0]).reshape(3, 3).T
    assert np.allclose(mat, T[:3, :3], atol=1e-4)
    views = {v["name"]: v for v in blueprint_views(path)}
    assert views["camera"]["origin"] == "/world/sv/camera/image" and "sfm/camera depth" in views
    assert "/world/sv/sfm" in views["3D world/sv"]["hidden"]  # the metric cloud and cameras are the default


@pytest.fixture(scope="module")
def trap_drive(tmp_path_factory):
    """Real-footage traps in one rendered drive: a skyline at infinity (strong corners that never move while
    the camera drives straight on), letterbox bars and a watermark burnt into the lower bar."""
    root = tmp_path_factory.mktemp("trap")
    render = RenderParams(width=320, height=180, fps=15, duration_s=2.0, backdrop=True, letterbox_px=24,
                          watermark="(c) RoadCam 2026")
    write_drive(make_road(SCENE), root / "drive", DriveParams(render=render, write_mcap=False))
    return root


def test_forward_motion_under_a_static_horizon_makes_keyframes(trap_drive):
    drive = trap_drive / "drive"
    io = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": drive}, trap_drive / "ingest")
    meta = table_meta(io.outputs["frames"])
    assert meta["crop"] == [0, 26, 320, 176] and (meta["width"], meta["height"]) == (320, 176)  # bars and their edge
    assert io.metrics["frames_kept"] >= 8, io.metrics  # a keyframe every ~1 m or less (10 m driven)
    # the strongest corners alone (the rule before) sit on the skyline and do not move: hardly a keyframe
    with pytest.raises(StageError, match="moved .* m by GNSS but the images gave 1 keyframe"):
        run_plain(ingest.STAGE, ingest.IngestParams(parallax_factor=0, gnss_spacing_m=0, mask_overlays=False,
                                                  min_keyframes=0),
                  {"drive": drive}, trap_drive / "old")
    # GNSS alone keeps a camera that travels from being 'still'
    io = run_plain(ingest.STAGE, ingest.IngestParams(parallax_factor=0, mask_overlays=False), {"drive": drive},
                   trap_drive / "gnss")
    assert io.metrics["frames_kept"] >= 4, io.metrics


def test_sfm_on_the_cropped_trap_drive(trap_drive):
    frames = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": trap_drive / "drive"},
                       trap_drive / "ingest2").outputs["frames"]
    io = run_plain(sfm.STAGE, sfm.SfmParams(), {"frames": frames}, trap_drive / "sfm")
    assert io.metrics["registered_fraction"] >= 0.95 and io.metrics["n_models"] == 1, io.metrics
    cams = read_rows(io.outputs["cameras"])
    # drive.json gives the letterboxed frame's intrinsics; the crop moved the principal point with the picture
    assert all(abs(c["ppy"] - (90 + 24 - 26)) < 1e-6 and abs(c["fx"] - 228.5) < 0.1 for c in cams)
    assert path_error(io, frames, trap_drive / "drive") < 0.01  # 0.0009


def test_metric_frame_is_put_on_the_map_by_gnss(drive, reconstruction, metric):
    """The drive's GNSS fixes (0.3 m noise) place the metric frame: each camera's lat/lon from the fitted
    georeference lands within decimetres of where the generator put it."""
    from stages.geometry.geo import to_lonlat
    from stages.survey.sfm import camera_matrices
    from stages.synth.drive import DriveParams
    from storage.mcap_io import gnss_to_local

    _, m = metric
    meta = read_cloud(m.outputs["cloud"]).meta
    assert meta["georef"]["crs"] == "EPSG:32631" and meta["georef"]["n"] >= 5, meta.get("georef")
    # the GNSS fit's scale against the metric frame: 13 fixes of 0.3 m noise over 10 m pin it to about 3% (1 sigma),
    # and the metric frame is itself a few percent off on this 2 s drive (2.5% here, test_metric_road_matches_truth)
    assert abs(meta["georef"]["scale"] - 1) < 0.08
    assert table_meta(m.outputs["cameras"])["georef"] == meta["georef"]
    frame_of = {f["keyframe"]: f["frame_index"] for f in read_rows(reconstruction["ingest"].outputs["frames"])}
    truth = {r["frame"]: r for r in read_rows(drive / "drive" / "poses.parquet")}
    cams = [r for r in read_rows(m.outputs["cameras"]) if r["model"] == 0]
    lon, lat = to_lonlat(meta, [c["cx"] for c in cams], [c["cy"] for c in cams])
    east, north = gnss_to_local(lat, lon, DriveParams().origin_lat, DriveParams().origin_lon)
    true_xy = []
    for c in cams:
        _, R, t = camera_matrices(truth[frame_of[c["keyframe"]]])
        true_xy.append((-R.T @ t)[:2])
    errs = np.hypot(east - np.array(true_xy)[:, 0], north - np.array(true_xy)[:, 1])
    assert len(errs) >= 5 and np.median(errs) < 0.3, errs


def test_each_pothole_is_drawn_on_the_keyframes_that_saw_it(drive, reconstruction, metric, tmp_path):
    """The truth potholes moved into the metric frame and projected with the SfM cameras land where the true
    cameras see them in the keyframes; the recording draws them on the camera image at those frames only and
    opens beside the world on the evidence mosaic."""
    import cv2

    from stages.survey import pothole_views
    from stages.survey.sfm import camera_matrices
    from storage.recording import RerunRecorder, blueprint_tabs, logged_values, values_at

    _, m = metric
    frames_path = reconstruction["ingest"].outputs["frames"]
    frames = read_rows(frames_path)
    cams = [r for r in read_rows(m.outputs["cameras"]) if r["model"] == 0]
    truth = {r["frame"]: r for r in read_rows(drive / "drive" / "poses.parquet")}
    _, R, t = align_to_truth(cams, truth, frames, with_scale=False)  # metric -> the scene's world
    circle = np.c_[np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)), np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))]
    potholes, centres = [], {}
    for p in read_rows(drive / "drive" / "truth_potholes.parquet") + [  # every feature: the drive is 10 m
            {"pothole_id": "behind", "x": -60.0, "y": 0.0, "z": 0.0, "diameter_m": 0.5, "max_depth_m": 0.05,
             "severity_astm": "medium"}]:
        ring = np.c_[p["x"] + p["diameter_m"] / 2 * circle[:, 0], p["y"] + p["diameter_m"] / 2 * circle[:, 1],
                     np.full(len(circle), p["z"])]
        ring_m = (ring - t) @ R  # into the metric frame
        centres[str(p["pothole_id"])] = np.array([p["x"], p["y"], p["z"]])
        potholes.append({"pothole_id": str(p["pothole_id"]), **dict(zip("xyz", ring_m.mean(axis=0))),
                         "outline_wkt": "POLYGON((" + ", ".join(f"{x} {y}" for x, y in ring_m[:, :2]) + "))",
                         "max_depth_m": abs(p["max_depth_m"]), "severity_astm": p["severity_astm"], "water_filled": False})
    write_table(tmp_path / "potholes.parquet", potholes)
    rec = RerunRecorder(tmp_path / "survey.rrd", "rid", "world/sv")
    rec.set_stage(1, "scale")
    d, _ = metric
    run_plain(scale.STAGE, scale.ScaleParams(), {"cloud": d.outputs["cloud"], "cameras": reconstruction["sfm"].outputs["cameras"],
                                                  "frames": frames_path}, tmp_path / "scale", rec=rec)
    rec.set_stage(2, "pothole_views")
    io = run_plain(pothole_views.STAGE, pothole_views.PotholeViewsParams(),
                   {"potholes": tmp_path / "potholes.parquet", "cameras": m.outputs["cameras"], "frames": frames_path},
                   tmp_path / "views", rec=rec)
    rec.close()
    views = read_rows(io.outputs["views"])
    assert "behind" in io.metrics["potholes_unseen"] and io.metrics["potholes_seen"] >= 2, io.metrics
    h, w = cv2.imread(str(frames_path.parent / frames[0]["image"])).shape[:2]
    for v in views:  # where the true camera of that frame sees the pothole's centre
        K, Rt, tt = camera_matrices(truth[v["frame_index"]])
        K[:2] *= w / truth[v["frame_index"]]["width"]
        uv = K @ (Rt @ centres[v["pothole_id"]] + tt)
        box = np.array([v["u2"] - v["u1"], v["v2"] - v["v1"]])
        off = np.abs(uv[:2] / uv[2] - [(v["u1"] + v["u2"]) / 2, (v["v1"] + v["v2"]) / 2])
        assert (off < 0.1 * box + 2).all(), (v, off, box)  # within 2.5 px here; a keyframe off moves it 5+
    evidence = cv2.imread(str(io.outputs["evidence"]))
    assert evidence.shape[0] >= 180 and sum(v["evidence"] for v in views) == io.metrics["potholes_seen"]
    path = tmp_path / "survey.rrd"
    marked = sorted({v["frame_index"] for v in views})
    unmarked = [f["frame_index"] for f in frames if f["frame_index"] not in marked]
    shown = values_at(path, "/world/sv/camera/image/potholes", "LineStrips2D:strips", [marked[0], *unmarked[:3]])
    assert shown[marked[0]] and not any(shown[f] for f in unmarked[:3]), shown  # drawn at its frames only
    assert any("mm" in label for label in logged_values(path, "/world/sv/camera/image/potholes", "LineStrips2D:labels"))
    assert ["evidence", "camera"] in blueprint_tabs(path)  # the evidence tab opens, the live camera beside it


def test_a_camera_that_sinks_through_its_own_road_is_off_the_drive():
    """The real walk's SfM lost its track near the end: the camera sank towards the road it saw, then under it.
    A camera's height over the road in the lower part of its picture tells: one at a quarter of the height, one
    under the road looking up at it, one at nearly twice the height: out; the others, 1.2 m over a road with
    1 cm of noise and a kerb beside it, in."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    road = np.column_stack([rng.uniform(-4, 4, 80000), rng.uniform(0, 40, 80000), rng.normal(0, 0.01, 80000)])
    kerb = np.column_stack([rng.uniform(4, 4.2, 2000), rng.uniform(0, 40, 2000), rng.uniform(0, 0.15, 2000)])

    def looking_ahead(pitch_deg):  # x_cam = R (x - c): ahead is +y, pitched up (+) or down (-)
        a = np.radians(pitch_deg)
        return np.array([[1, 0, 0], [0, np.sin(a), -np.cos(a)], [0, np.cos(a), np.sin(a)]])

    def camera(k, h, pitch, model=0):
        R = looking_ahead(pitch)
        t = -R @ np.array([0.2 * k, 2.0 * k, h])
        qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
        return {"model": model, "keyframe": k, "qx": qx, "qy": qy, "qz": qz, "qw": qw, "tx": t[0], "ty": t[1],
                "tz": t[2], "fx": 300.0, "fy": 300.0, "ppx": 320.0, "ppy": 180.0, "width": 640, "height": 360}

    poses = {k: (1.2, -30) for k in range(12)} | {5: (0.3, -30), 7: (-1.0, 30), 9: (2.2, -30)}
    rows = [camera(k, h, pitch) for k, (h, pitch) in poses.items()]
    xyz = np.vstack([road, kerb])
    assert sfm.road_height(rows[0], xyz)[0] == pytest.approx(1.2, abs=0.05)
    assert sfm.road_height(rows[7], xyz)[0] == pytest.approx(-1.0, abs=0.05)
    assert sfm.off_the_road(rows, xyz, 0.4) == [5, 7, 9]
    assert sfm.off_the_road(rows, xyz, 4.0) == [7]  # under the road is off however lenient
    # each model judges its own cameras: keyframe 7 under the road in a second, small model leaves model 0's
    # keyframe 7 where it is
    good = [camera(k, 1.2, -30) for k in range(12)]
    second = [camera(k, 1.2, -30, model=1) for k in range(3)] + [camera(7, -1.0, 30, model=1)]
    kept, off = sfm.over_the_road([xyz, xyz], good + second, 0.4)
    assert off == [] and [(r["model"], r["keyframe"]) for r in kept] == [(0, k) for k in range(12)] + [(1, 0), (1, 1),
                                                                                                       (1, 2)]


def test_a_track_the_mapper_lost_is_mapped_again_by_global_sfm(tmp_path):
    """Without intrinsics the incremental mapper estimates the lens; where it puts keyframes off the road (the
    real walk: 25 of 144 over the pools at its end), global SfM maps the drive again from that lens, and the
    keyframes the mapper lost are taken from it into the mapper's model (moved by the similarity of the keyframes
    both hold), or, where that adds none, global SfM's model is used when it holds more keyframes on the road;
    nothing is tried where the mapper kept stitch_below of them on the road. A height tolerance of 1% judges this
    rendered drive's keyframes as strictly as a lost track would be."""
    render = RenderParams(width=640, height=360, fps=15, duration_s=2.0)
    write_drive(make_road(SCENE), tmp_path / "drive", DriveParams(render=render, write_mcap=False))
    frames = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": tmp_path / "drive"},
                       tmp_path / "ingest").outputs["frames"]
    params = sfm.SfmParams(use_known_intrinsics=False, focal_from_pitch=False, max_height_change=0.01)
    io = run_plain(sfm.STAGE, params, {"frames": frames}, tmp_path / "sfm")
    m = io.metrics
    # the mapper's model had keyframes off the road, so global SfM was tried
    mapper, whole = m["on_road_keyframes_mapper"], m["on_road_keyframes_global"]
    joined = m.get("on_road_keyframes_stitched", 0)
    used = ("mapper+stitched", joined) if joined > mapper else ("mapper+global", whole) if whole > mapper else ("mapper", mapper)
    assert (m["mapping"], m["registered"]) == used, m
    assert (used[0] != "mapper") == any("lost the track" in w and "global SfM" in w for w in io.warnings), io.warnings
    stitched = sorted((c for c in read_rows(io.outputs["cameras"]) if c["model"] == 0), key=lambda c: c["keyframe"])
    assert len(stitched) == m["registered"]
    # off, or the mapper's model holding at least stitch_below of the keyframes on the road: as it is, nothing tried
    for name, change in (("off", {"remap_lost_track": False}), ("enough", {"stitch_below": mapper / m["keyframes"]})):
        io = run_plain(sfm.STAGE, replace(params, **change), {"frames": frames}, tmp_path / f"sfm_{name}")
        assert "on_road_keyframes_global" not in io.metrics and io.metrics["mapping"] == "mapper", io.metrics
        assert io.metrics["registered"] == mapper, io.metrics
    # here the stitch adds keyframes; each continues the mapper's track at its pace (in the mapper's frame)
    assert used[0] == "mapper+stitched", m
    own = {c["keyframe"] for c in read_rows(io.outputs["cameras"]) if c["model"] == 0}
    k = np.array([c["keyframe"] for c in stitched])
    centres = np.array([[c["cx"], c["cy"], c["cz"]] for c in stitched])
    pace = np.linalg.norm(np.diff(centres, axis=0), axis=1) / np.diff(k)
    added = [i for i, c in enumerate(stitched) if c["keyframe"] not in own]
    assert added and own < set(k.tolist())
    for i in added:
        j = i - 1 if i > 0 and k[i - 1] in own else i + 1
        assert 0.5 < np.linalg.norm(centres[i] - centres[j]) / abs(k[i] - k[j]) / np.median(pace) < 1.5, (k[i], pace)


def test_a_level_camera_without_intrinsics_takes_its_focal_from_its_height_and_gnss(tmp_path):
    """A dash cam pitched 3 degrees down gives no focal length by its pitch, and a forward drive does not pin it
    (the mapper's estimate is far off); its height over the road and the GNSS path do: SfM at a wrong focal
    stretches the scene across the view, so the camera stands too high or too low over the road."""
    render = RenderParams(width=640, height=360, fps=15, duration_s=6.0, pitch_deg=-3.0)
    write_drive(make_road(SCENE), tmp_path / "drive", DriveParams(render=render, write_mcap=False))
    frames = run_plain(ingest.STAGE, ingest.IngestParams(), {"drive": tmp_path / "drive"},
                       tmp_path / "ingest").outputs["frames"]
    true_focal = read_rows(tmp_path / "drive" / "poses.parquet")[0]["fx"]
    bare = sfm.SfmParams(use_known_intrinsics=False)  # drive.json's camera height (1.5 m), pitch and GNSS
    io = run_plain(sfm.STAGE, bare, {"frames": frames}, tmp_path / "sfm")
    m = io.metrics
    assert m["mapping"] == "gnss_height_focal" and m["registered"] == m["keyframes"], m
    assert abs(m["focal_from_height_px"] / true_focal - 1) < 0.03, (m["focal_from_height_px"], true_focal)
    assert any("from the camera height of 1.5 m" in w for w in io.warnings), io.warnings
    # the height sets it: a camera said to stand twice as high gets half the focal (the stretch that lifts it so)
    high = run_plain(sfm.STAGE, replace(bare, camera_height_m=3.0), {"frames": frames}, tmp_path / "sfm_high")
    assert abs(2 * high.metrics["focal_from_height_px"] / m["focal_from_height_px"] - 1) < 0.05, high.metrics
    # off, the mapper estimates the lens from the images alone
    off = run_plain(sfm.STAGE, replace(bare, focal_from_height=False), {"frames": frames}, tmp_path / "sfm_off")
    assert off.metrics["mapping"] == "mapper", off.metrics
    assert abs(off.metrics["focal_px"] / true_focal - 1) > 0.2, off.metrics
