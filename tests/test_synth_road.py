"""The synthetic road generator checks its own truth: geometry, sampling statistics, frames, repeats."""

import math

import numpy as np
import pytest

from stages.geometry.transform import apply
from stages.potholes.severity import astm_equivalent_count, severity_astm, severity_fhwa
from stages.synth import synth_cloud
from stages.synth.cloud import LABEL_IDS, CloudParams, sample_cloud
from stages.synth.repeat import RepeatParams, evolve, repeat_cloud_params
from stages.synth.road import PotholeTruth, RoadParams, make_road
from storage.pointcloud import read_cloud, write_las
from storage.stage import StageError, run_plain
from storage.tables import read_rows, table_meta

SMALL = RoadParams(length_m=30.0, seed=3)


@pytest.fixture(scope="module")
def scene():
    return make_road(SMALL)


@pytest.fixture(scope="module")
def cloud(scene):
    return sample_cloud(scene, CloudParams(n_points=150_000, seed=1))


def test_determinism_by_seed(scene, cloud):
    again = make_road(SMALL)
    assert again.truth_table() == scene.truth_table()
    assert again.potholes == scene.potholes and again.objects == scene.objects
    c2 = sample_cloud(again, CloudParams(n_points=150_000, seed=1))
    np.testing.assert_array_equal(c2.xyz, cloud.xyz)
    np.testing.assert_array_equal(c2.rgb, cloud.rgb)
    other = make_road(RoadParams(length_m=30.0, seed=4))
    assert other.truth_table() != scene.truth_table()


def test_feature_mix_matches_the_road_params(scene):
    rows = scene.truth_table()
    pot = [r for r in rows if r["is_pothole"]]
    assert len(pot) == SMALL.n_potholes
    assert all(0.013 <= r["max_depth_m"] <= 0.15 + 1e-9 for r in pot)
    assert all(0.1 - 1e-9 <= r["diameter_m"] <= 2.0 + 1e-9 for r in pot)
    assert sum(r["max_depth_m"] < 0.025 for r in pot) >= SMALL.n_low_severity
    dips = [r for r in rows if r["kind"] == "dip"]
    assert dips and all(r["max_depth_m"] < 0.013 and not r["is_pothole"] for r in dips)
    assert any(r["kind"] == "patch" and not r["is_pothole"] for r in rows)
    assert sum(r["water_filled"] for r in rows) == SMALL.n_water
    assert any(r["steep_walls"] for r in pot) and any(not r["steep_walls"] for r in pot)
    # one pothole close to the edge, its rim 0.1-0.3 m from the curb
    edge_gap = min(scene.half_width - np.max(np.abs(scene.to_road(*scene.feature(r["pothole_id"]).rim_polygon().T)[1]))
                   for r in pot)
    assert 0.05 <= edge_gap <= 0.35
    # the rim is not an ellipse: its radius has harmonics above the second
    assert any(any(k > 2 and a > 0.01 for k, a, _ in scene.feature(r["pothole_id"]).harmonics) for r in pot)
    # features do not overlap each other
    for i, a in enumerate(scene.potholes):
        for b in scene.potholes[i + 1:]:
            assert math.hypot(a.x - b.x, a.y - b.y) > a.bound_radius + b.bound_radius


def test_analytic_truth_matches_fine_numerical_integration(scene):
    """Volume, area and max depth from the closed form vs a 1/400-of-the-footprint grid of height() differences."""
    for row in scene.truth_table():
        f = scene.feature(row["pothole_id"])
        rb = f.bound_radius
        h = 2 * rb / 400
        g = -rb + h * (np.arange(400) + 0.5)
        X, Y = np.meshgrid(f.x + g, f.y + g)
        X, Y = X.ravel(), Y.ravel()
        depth = scene.undamaged_height(X, Y) - scene.height(X, Y)
        vol = float(depth.sum() * h * h)
        assert vol == pytest.approx(row["volume_m3"], rel=2e-3, abs=2e-7), row
        if f.kind != "patch" or f.raise_m > 0:
            wet = np.abs(depth) > 0
            assert float(wet.sum() * h * h) == pytest.approx(row["area_m2"], rel=0.02), row
            assert float(np.abs(depth).max()) == pytest.approx(abs(row["max_depth_m"]), rel=2e-3), row
        if f.is_bowl:
            assert row["mean_depth_m"] == pytest.approx(row["volume_m3"] / row["area_m2"])
            assert row["diameter_m"] == pytest.approx(math.sqrt(4 * row["area_m2"] / math.pi))
            cx = float((X * depth).sum() / depth.sum())
            assert abs(cx - row["deepest_x"]) < rb  # sanity: the deepest point is inside the footprint
            inside = depth > 0
            assert float(X[inside].mean()) == pytest.approx(row["x"], abs=2 * h)
            assert float(Y[inside].mean()) == pytest.approx(row["y"], abs=2 * h)


def test_heightfield_integral_matches_truth_volume(scene):
    hf = scene.heightfield(0.02)
    cell = float(hf["res_m"]) ** 2
    for row in scene.truth_table():
        if row["kind"] != "pothole" or row["area_m2"] < 0.3:
            continue
        on = hf["feature_id"] == row["pothole_id"]
        assert float(hf["depth"][on].sum() * cell) == pytest.approx(row["volume_m3"], rel=0.03)
        assert float(on.sum() * cell) == pytest.approx(row["area_m2"], rel=0.04)
    # the raster is the ground itself
    iy, ix = np.nonzero(np.isfinite(hf["z"]))
    k = np.arange(0, len(ix), 997)
    z = scene.height(hf["x"][ix[k]], hf["y"][iy[k]])
    np.testing.assert_allclose(hf["z"][iy[k], ix[k]], z, atol=1e-5)


def test_road_is_not_one_plane_and_has_a_crown(scene):
    hf = scene.heightfield(0.05)
    m = hf["road_mask"] & (hf["feature_id"] < 0)
    iy, ix = np.nonzero(m)
    x, y, z = hf["x"][ix], hf["y"][iy], hf["z"][iy, ix].astype(np.float64)
    A = np.column_stack([x, y, np.ones_like(x)])
    resid = z - A @ np.linalg.lstsq(A, z, rcond=None)[0]
    assert np.sqrt(np.mean(resid**2)) > 0.01  # one global plane leaves centimetres
    s = np.full(50, 15.0)
    t = np.linspace(-3.0, 3.0, 50)
    prof = scene._road_profile(s, t)
    left = np.polyfit(t[t > 0.8], prof[t > 0.8], 1)[0]
    right = np.polyfit(t[t < -0.8], prof[t < -0.8], 1)[0]
    assert left < -0.012 and right > 0.012  # falls both ways from the crown, ~2 % (+- warp)
    heading = scene.heading(np.array([0.0, 30.0]))
    assert heading[0] == 0.0 and abs(heading[1]) > 0.02  # the road bends
    xyz_curb = scene.height(*scene.to_world(np.array([10.0]), np.array([scene.half_width + 0.1])))
    xyz_road = scene.height(*scene.to_world(np.array([10.0]), np.array([scene.half_width - 0.1])))
    assert xyz_curb[0] - xyz_road[0] > 0.1  # the curb stands above the road


def test_road_coordinates_round_trip(scene):
    rng = np.random.default_rng(0)
    s, t = rng.uniform(-5, 35, 10_000), rng.uniform(-8, 8, 10_000)
    x, y = scene.to_world(s, t)
    s2, t2 = scene.to_road(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-7)
    np.testing.assert_allclose(t2, t, atol=1e-7)
    cx, cy, th = scene.centerline(np.array([0.0]))
    assert (cx[0], cy[0], th[0]) == (0.0, 0.0, 0.0)
    assert scene.road_mask(x, y).tolist() == (np.abs(t) <= scene.half_width).tolist()


def test_noise_sigma_and_outlier_fraction(scene, cloud):
    lab = cloud.extra["label"]
    road = lab == LABEL_IDS["road"]
    resid = cloud.xyz[road, 2] - scene.height(cloud.xyz[road, 0], cloud.xyz[road, 1])
    assert float(np.std(resid)) == pytest.approx(0.003, rel=0.05)
    assert abs(float(np.mean(resid))) < 3e-4
    assert float(np.mean(lab == LABEL_IDS["outlier"])) == pytest.approx(0.01, rel=0.1)
    assert len(cloud) == pytest.approx(150_000, rel=0.02)
    for name in ("curb", "verge", "pothole", "dip", "patch", "water", "car", "pole", "vegetation"):
        assert np.any(lab == LABEL_IDS[name]), name


def test_noise_can_grow_with_distance_from_the_drive(scene):
    c = sample_cloud(scene, CloudParams(n_points=60_000, seed=5, noise_growth_per_m=0.2, outlier_fraction=0.0))
    road = c.extra["label"] == LABEL_IDS["road"]
    xyz = c.xyz[road]
    _, t = scene.to_road(xyz[:, 0], xyz[:, 1])
    d = np.abs(t - c.meta["camera_path_xy"][0][1])
    resid = xyz[:, 2] - scene.height(xyz[:, 0], xyz[:, 1])
    near, far = resid[d < 0.5], resid[(d > 4.5) & (d < 5.5)]
    assert float(np.std(near)) == pytest.approx(0.003 * 1.05, rel=0.1)
    assert float(np.std(far)) == pytest.approx(0.003 * 2.0, rel=0.1)


def test_density_falls_with_distance_from_the_drive(scene, cloud):
    lab = cloud.extra["label"]
    ground = np.isin(lab, [LABEL_IDS[n] for n in ("road", "verge", "curb")])
    _, t = scene.to_road(cloud.xyz[ground, 0], cloud.xyz[ground, 1])
    t_cam = cloud.meta["camera_path_xy"][0][1]
    near = np.sum(np.abs(t - t_cam) < 1.0)
    far = np.sum((np.abs(t - t_cam) > 6.0) & (np.abs(t - t_cam) < 7.0))
    assert near > 5 * far / 2  # two 1 m bands at 6-7 m vs one 2 m band near the path
    assert cloud.meta["units"] == "m" and cloud.meta["frame"] == "world"
    assert len(cloud.meta["camera_path_xy"]) >= 5


def test_occlusion_and_water(scene, cloud):
    lab = cloud.extra["label"]
    cars = [o for o in scene.objects if o.kind == "car"]
    body = cars[0]
    xyz = cloud.xyz
    under = body.contains(np.column_stack([xyz[:, 0], xyz[:, 1], np.full(len(xyz), body.z + 0.05)]), pad=-0.03)
    ground_lab = [LABEL_IDS[n] for n in ("road", "curb", "verge", "pothole", "dip", "patch")]
    assert not np.any(under & np.isin(lab, ground_lab))  # no road points under a parked car
    wet = next(f for f in scene.potholes if f.water_filled)
    water = (lab == LABEL_IDS["water"]) & (cloud.extra["feature_id"] == wet.pothole_id)
    assert water.sum() > 10
    assert float(np.std(xyz[water, 2] - wet.water_z)) == pytest.approx(0.003, rel=0.2)  # flat + noise
    holes = sample_cloud(scene, CloudParams(n_points=30_000, seed=1, water="hole"))
    assert not np.any(holes.extra["label"] == LABEL_IDS["water"])


def test_frame_transform_round_trips_through_laz(tmp_path, scene):
    base = CloudParams(n_points=20_000, seed=2)
    world = sample_cloud(scene, base)
    for frame, scale, units in (("sfm", 1.0, "m"), ("local", 1.0, "mm"), ("sfm", 0.37, "m")):
        c = sample_cloud(scene, CloudParams(n_points=20_000, seed=2, frame=frame, scale=scale, units=units))
        back = read_cloud(write_las(tmp_path / f"{frame}{units}{scale}.laz", c))
        T = np.array(back.meta["truth_world_from_cloud"])
        lsb = 1e-4 / scale * (1e-3 if units == "mm" else 1.0)
        np.testing.assert_allclose(apply(T, back.xyz), world.xyz, atol=max(lsb, 1e-7) * 20)
        assert not np.allclose(back.xyz, world.xyz)
        np.testing.assert_array_equal(back.extra["label"], world.extra["label"])
        assert back.meta["units"] == (units if scale == 1.0 else "unknown")
        assert back.meta["z_up"] == (frame != "sfm")
        path = apply(T, np.array(back.meta["camera_path_xyz"]))
        np.testing.assert_allclose(path[:, :2], np.array(world.meta["camera_path_xy"]), atol=1e-5)


def test_lidar_variant_scans_rings(scene):
    c = sample_cloud(scene, CloudParams(sensor="lidar", lidar_rings=8, lidar_azimuth_step_deg=1.0, lidar_spacing_m=3.0,
                                        s_end_m=12.0, seed=0))
    ring = c.extra["ring"]
    assert set(np.unique(ring)) >= set(range(4))
    lab = c.extra["label"]
    road = lab == LABEL_IDS["road"]
    resid = c.xyz[road, 2] - scene.height(c.xyz[road, 0], c.xyz[road, 1])
    assert np.median(np.abs(resid)) < 0.003  # range noise 3 mm along mostly downward rays
    assert np.any(lab == LABEL_IDS["car"]) or np.any(lab == LABEL_IDS["pole"]) or np.any(lab == LABEL_IDS["vegetation"])


def test_repeat_survey_growth_factors_hold(scene):
    later, links = evolve(scene, RepeatParams(n_new=2, n_repaired=1))
    before = {r["pothole_id"]: r for r in scene.truth_table()}
    after = {r["pothole_id"]: r for r in later.truth_table()}
    statuses = [link["status"] for link in links]
    assert statuses.count("repaired") == 1 and statuses.count("new") == 2
    assert statuses.count("grown") == SMALL.n_potholes - 1
    for link in links:
        new = after[link["new_id"]]
        if link["status"] == "grown":
            old = before[link["old_id"]]
            assert 1.0 <= link["width_factor"] <= 1.3 and 1.0 <= link["depth_factor"] <= 1.6
            assert new["max_depth_m"] / old["max_depth_m"] == pytest.approx(link["depth_factor"], rel=1e-9)
            assert new["area_m2"] / old["area_m2"] == pytest.approx(link["area_factor"], rel=1e-9)
            assert new["volume_m3"] / old["volume_m3"] == pytest.approx(link["volume_factor"], rel=1e-9)
            assert math.hypot(new["x"] - old["x"], new["y"] - old["y"]) < 0.5 * new["diameter_m"]
            assert new["water_filled"] == old["water_filled"]
        elif link["status"] == "repaired":
            old = before[link["old_id"]]
            assert new["kind"] == "patch"
            assert scene.feature(old["pothole_id"]).footprint(np.array([old["x"]]), np.array([old["y"]]))[0]
            assert later.feature(new["pothole_id"]).footprint(np.array([old["x"]]), np.array([old["y"]]))[0]
        else:
            assert link["old_id"] is None and new["is_pothole"]
    # renumbered along the road, no overlaps, and deterministic
    s = [later.to_road(np.array([f.x]), np.array([f.y]))[0][0] for f in later.potholes]
    assert s == sorted(s)
    for i, a in enumerate(later.potholes):
        for b in later.potholes[i + 1:]:
            assert math.hypot(a.x - b.x, a.y - b.y) > a.bound_radius + b.bound_radius
    assert evolve(scene, RepeatParams(n_new=2, n_repaired=1))[1] == links
    short = evolve(scene, RepeatParams(weeks=2.0, n_new=2, n_repaired=1))[1]
    grown = [(a, b) for a, b in zip(links, short) if a["status"] == "grown"]
    assert grown and all(b["depth_factor"] < a["depth_factor"] or a["depth_factor"] == 1.0 for a, b in grown)
    cp = repeat_cloud_params(scene, CloudParams(), RepeatParams())
    assert cp.s_start_m > 0 and cp.n_points < CloudParams().n_points and cp.frame == "local"


def test_stage_writes_cloud_and_truth(tmp_path):
    params = synth_cloud.SynthCloudParams(length_m=20.0, n_points=40_000, n_potholes=4, heightfield_res_m=0.05)
    io = run_plain(synth_cloud.STAGE, params, {}, tmp_path / "a")
    c = read_cloud(io.outputs["cloud"])
    rows = read_rows(io.outputs["truth_potholes"])
    assert sum(r["is_pothole"] for r in rows) == 4
    assert {"x_cloud", "severity_fhwa", "severity_astm", "covered", "volume_m3"} <= set(rows[0])
    assert c.meta["units"] == "m" and "camera_path_xy" in c.meta
    assert table_meta(io.outputs["truth_potholes"])["units"] == "m"
    hf = np.load(io.outputs["truth_heightfield"])
    assert hf["z"].shape == (len(hf["y"]), len(hf["x"]))
    assert read_rows(io.outputs["truth_links"]) == []
    rep = run_plain(synth_cloud.STAGE, synth_cloud.STAGE.make_params({**{k: getattr(params, k) for k in (
        "length_m", "n_points", "n_potholes", "heightfield_res_m")}, "weeks_later": "4", "frame": "sfm"}), {}, tmp_path / "b")
    links = read_rows(rep.outputs["truth_links"])
    assert {r["status"] for r in links} == {"grown", "repaired", "new"}
    rows_b = read_rows(rep.outputs["truth_potholes"])
    c_b = read_cloud(rep.outputs["cloud"])
    T = np.array(c_b.meta["truth_world_from_cloud"])
    for r in rows_b:
        np.testing.assert_allclose(apply(T, np.array([[r["x_cloud"], r["y_cloud"], r["z_cloud"]]]))[0],
                                   [r["x"], r["y"], r["z"]], atol=1e-6)
    with pytest.raises(StageError):
        run_plain(synth_cloud.STAGE, synth_cloud.SynthCloudParams(n_potholes=-1), {}, tmp_path / "bad")
    with pytest.raises(StageError):
        synth_cloud.STAGE.make_params({"frame": 3, "bogus": 1})


def test_cli_synth_road_and_repeat(tmp_path, capsys):
    from flows.cli import main

    common = ["--length", "15", "--points", "20000", "--heightfield-res", "0.1"]
    assert main(["synth", "road", "--out", str(tmp_path / "r"), *common]) == 0
    assert (tmp_path / "r" / "cloud.laz").exists() and (tmp_path / "r" / "truth_potholes.parquet").exists()
    assert (tmp_path / "r" / "truth_heightfield.npz").exists() and "points" in capsys.readouterr().out
    assert main(["synth", "repeat", "--out", str(tmp_path / "p"), *common, "--weeks", "3"]) == 0
    assert (tmp_path / "p" / "survey_a" / "cloud.laz").exists()
    assert (tmp_path / "p" / "survey_b" / "truth_links.parquet").exists()
    capsys.readouterr()
    assert main(["synth", "road", "--out", str(tmp_path / "x"), "--noise", "-1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "noise" in err and len(err.strip().splitlines()) == 1


def test_severity_tables():
    assert [severity_fhwa(d) for d in (0.01, 0.0249, 0.025, 0.05, 0.0501)] == ["low", "low", "moderate", "moderate", "high"]
    table = {(0.02, 0.15): "low", (0.02, 0.3): "low", (0.02, 0.6): "medium",
             (0.04, 0.15): "low", (0.04, 0.3): "medium", (0.04, 0.6): "high",
             (0.08, 0.15): "medium", (0.08, 0.3): "medium", (0.08, 0.6): "high",
             (0.02, 0.9): "medium", (0.03, 0.9): "high", (0.01, 0.5): "none", (0.03, 0.05): "none"}
    for (d, dia), want in table.items():
        assert severity_astm(d, dia) == want, (d, dia)
    assert astm_equivalent_count(1.5, 1.2) == pytest.approx(3.0) and astm_equivalent_count(0.1, 0.3) == 1.0
    with pytest.raises(ValueError):
        severity_fhwa(float("nan"))


def test_bad_params_are_one_line_errors(scene):
    with pytest.raises(ValueError, match="curvature"):
        make_road(RoadParams(curvature_per_m=0.05))
    with pytest.raises(ValueError, match="sensor"):
        sample_cloud(scene, CloudParams(sensor="radar"))
    with pytest.raises(ValueError, match="outside the scene"):
        sample_cloud(scene, CloudParams(s_start_m=-50.0))
    assert isinstance(scene.potholes[0], PotholeTruth)
