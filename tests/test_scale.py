"""The stereo-baseline scale: a synthetic two-pair rig in an arbitrary SfM similarity frame."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.geometry.msac import fit_plane
from stages.survey import scale
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import StageError, run_plain
from storage.tables import read_rows, write_table

BASELINE_M = 0.12
SFM_PER_M = 37.0  # the unknown SfM scale the stage has to recover
WORLD_TO_SFM = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
SFM_OFFSET = np.array([3.0, -1.0, 7.0])


def to_sfm(x_m: np.ndarray) -> np.ndarray:
    return SFM_PER_M * x_m @ WORLD_TO_SFM.T + SFM_OFFSET


def camera_row(keyframe: int, centre_m: np.ndarray, R_cw_world: np.ndarray) -> dict:
    """A cameras.parquet row for a camera at centre_m (metres, world frame), in the SfM frame."""
    R = R_cw_world @ WORLD_TO_SFM.T
    c = to_sfm(centre_m)
    t = -R @ c
    qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
    return {"model": 0, "keyframe": keyframe, "image": f"kf_{keyframe:05d}.jpg", "qw": qw, "qx": qx, "qy": qy,
            "qz": qz, "tx": t[0], "ty": t[1], "tz": t[2], "cx": c[0], "cy": c[1], "cz": c[2],
            "camera_model": "PINHOLE", "width": 640, "height": 320, "fx": 430.0, "fy": 430.0, "ppx": 320.0,
            "ppy": 160.0, "k1": 0.0, "n_points": 100}


@pytest.fixture
def rig(tmp_path):
    """Two captures of a stereo rig 0.6 m above a road, looking 50 degrees down (frames L0 R0 L1 R1)."""
    a = np.radians(50)
    z = np.array([0.0, np.cos(a), -np.sin(a)])  # looking along +y, 50 degrees down
    right = np.array([1.0, 0.0, 0.0])  # rig baseline along the camera x axis
    look = np.vstack([right, np.cross(z, right), z])  # rows: camera x, y (image down), z in the world
    centres = []
    for shot in range(2):
        left = np.array([0.0, 0.02 * shot, 0.6])
        centres += [left, left + BASELINE_M * right]
    cams = [camera_row(k, c, look) for k, c in enumerate(centres)]
    rng = np.random.default_rng(0)
    road = np.c_[rng.uniform(-0.6, 0.6, 20_000), rng.uniform(0.2, 1.2, 20_000), rng.normal(0, 0.001, 20_000)]
    cloud = Cloud(xyz=to_sfm(road), rgb=rng.integers(0, 255, (len(road), 3)),
                  meta={"units": "sfm", "scene_unit": SFM_PER_M * 0.8})
    frames = [{"keyframe": k, "frame_index": k, "t_s": float(k), "image": c["image"]} for k, c in enumerate(cams)]
    paths = {"cloud": write_las(tmp_path / "dense.laz", cloud), "cameras": write_table(tmp_path / "cameras.parquet", cams)}
    drive = {"stereo_baseline_m": BASELINE_M, "stereo_pairs": [[0, 1], [2, 3]]}
    paths["frames"] = write_table(tmp_path / "frames.parquet", frames, meta={"drive": drive})
    return paths


def test_stereo_baseline_sets_metric_scale(tmp_path, rig):
    io = run_plain(scale.STAGE, scale.ScaleParams(), rig, tmp_path / "out")
    assert io.metrics["scale_method"] == "stereo_baseline"  # auto: no camera height, a calibrated rig
    assert io.metrics["stereo_pairs_used"] == 2
    assert io.metrics["scale"] == pytest.approx(1 / SFM_PER_M, rel=1e-6)
    cams = read_rows(io.outputs["cameras"])
    c = np.array([[r["cx"], r["cy"], r["cz"]] for r in cams])
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(BASELINE_M, rel=1e-6)
    assert np.linalg.norm(c[2] - c[0]) == pytest.approx(0.02, rel=1e-6)
    # levelled: the road is z = 0 with +z towards the cameras, which ride 0.6 m above it
    xyz = read_cloud(io.outputs["cloud"]).xyz
    fit = fit_plane(xyz, max_distance=0.003, seed=0)
    assert abs(fit.normal[2]) > 0.9999
    assert np.median(xyz[:, 2]) == pytest.approx(0.0, abs=0.002)
    assert c[:, 2] == pytest.approx(0.6, abs=0.002)


def test_stereo_baseline_from_params_and_missing_pair(tmp_path, rig):
    p = scale.ScaleParams(method="stereo_baseline", baseline_m=2 * BASELINE_M, stereo_pairs=((0, 1),))
    io = run_plain(scale.STAGE, p, rig, tmp_path / "a")
    assert io.metrics["scale"] == pytest.approx(2 / SFM_PER_M, rel=1e-6)
    assert io.metrics["scale_rel_uncertainty"] is None  # one pair: no spread to estimate it from
    with pytest.raises(StageError, match="stereo pair"):
        run_plain(scale.STAGE, scale.ScaleParams(method="stereo_baseline", stereo_pairs=((0, 9),)), rig, tmp_path / "b")


def drifting_drive(tmp_path, amplitude: float = 0.01, wavelength_m: float = 30.0):
    """A 60 m drive over a flat road, reconstructed with a local scale 1 + amplitude sin(2 pi x / wavelength):
    the track is stretched and squeezed along its length and the road under it sits 1.5 m x that factor below."""
    a = np.radians(15)
    look = np.array([[0.0, -1.0, 0.0], [-np.sin(a), 0.0, -np.cos(a)], [np.cos(a), 0.0, -np.sin(a)]])
    f = lambda x: 1 + amplitude * np.sin(2 * np.pi * x / wavelength_m)  # noqa: E731
    grid = np.linspace(-5, 70, 7501)
    along = np.interp  # the drifted along-track position: the integral of f
    X = np.concatenate([[0.0], np.cumsum(f(grid[1:]) * np.diff(grid))]) - 5.0
    xs = np.arange(0.0, 60.0, 0.5)
    cams = [camera_row(k, np.array([along(x, grid, X), 0.0, 1.5]), look) for k, x in enumerate(xs)]
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-1, 65, 150_000), rng.uniform(-3.5, 3.5, 150_000)
    road = np.c_[along(x, grid, X), f(x) * y, 1.5 - 1.5 * f(x) + rng.normal(0, 0.001, len(x))]
    cloud = Cloud(xyz=to_sfm(road), meta={"units": "sfm", "scene_unit": SFM_PER_M * 1.5})
    return {"cloud": write_las(tmp_path / "dense.laz", cloud), "cameras": write_table(tmp_path / "cameras.parquet", cams)}


def test_scale_drift_along_the_track_is_corrected_by_the_camera_height(tmp_path):
    drive = drifting_drive(tmp_path)
    rms = {}
    for sigma in (0.0, 2.0):
        p = scale.ScaleParams(method="camera_height", camera_height_m=1.5, drift_sigma=sigma)
        io = run_plain(scale.STAGE, p, drive, tmp_path / f"s{sigma}")
        xyz = read_cloud(io.outputs["cloud"]).xyz
        z = xyz[(xyz[:, 0] > 0) & (xyz[:, 0] < 59), 2]  # under the track (beyond its ends no camera sees the drift)
        rms[sigma] = float(np.std(z))
        heights = [c["cz"] for c in read_rows(io.outputs["cameras"])]
        if sigma:
            assert io.metrics["drift_range_pct"] == pytest.approx(2.0, abs=0.5)  # the planted +-1%
            assert np.ptp(heights) < 0.006  # the road is 1.5 m below every camera again
    assert rms[0.0] > 0.008  # one global scale leaves the planted drift: +-15 mm of road height
    assert rms[2.0] < 0.3 * rms[0.0]


def test_camera_height_from_the_frames_tables_drive_metadata(tmp_path):
    """Without camera_height_m in the params, the height comes from drive.json as ingest copied it."""
    drive = drifting_drive(tmp_path)
    frames = [{"keyframe": k, "frame_index": k, "t_s": float(k), "image": f"kf_{k:05d}.jpg"} for k in range(120)]
    with_frames = {**drive, "frames": write_table(tmp_path / "frames.parquet", frames,
                                                  meta={"drive": {"camera_height_m": 1.5}})}
    p = scale.ScaleParams(method="camera_height")
    from_meta = run_plain(scale.STAGE, p, with_frames, tmp_path / "meta").metrics
    given = run_plain(scale.STAGE, scale.ScaleParams(method="camera_height", camera_height_m=1.5), drive,
                      tmp_path / "given").metrics
    assert from_meta["scale"] == given["scale"]
    with pytest.raises(StageError, match="camera height unknown: pass --camera-height M"):
        run_plain(scale.STAGE, p, drive, tmp_path / "none")


def test_bare_video_flags_are_shorthands_into_params():
    from flows import pipelines
    from flows.cli import build_parser
    from flows.survey import shorthand_params

    args = build_parser().parse_args(["survey", "clip.mp4", "--camera-height", "1.2", "--camera-pitch", "-12",
                                      "--focal-px", "480", "-p", "dense.depth_width=320"])
    given = shorthand_params(args) + args.param
    assert given[:4] == ["scale.camera_height_m=1.2", "sfm.camera_height_m=1.2", "sfm.camera_pitch_deg=-12.0",
                         "sfm.focal_px=480.0"]
    params = pipelines.parse_params(pipelines.SURVEY, given)
    from stages.survey import sfm

    sfm_params = sfm.STAGE.make_params(params["sfm"])
    assert scale.STAGE.make_params(params["scale"]).camera_height_m == 1.2
    assert (sfm_params.focal_px, sfm_params.camera_pitch_deg, sfm_params.camera_height_m) == (480.0, -12.0, 1.2)
