"""Pothole stages end to end on a generated road patch with exact truth, plus bad-input behaviour."""

import json
import math

import numpy as np
import pytest
from potholes_fixture import BOWLS, DIP, HOLE, Bowl, road_patch

from flows import pipelines
from flows.pipelines import POTHOLES
from stages.geometry.transform import apply
from stages.potholes import clean, heatmap, level, road_isolate, tiles
from stages.potholes.potholes import PotholeParams
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import StageError, run_plain
from storage.tables import read_rows, read_table, table_meta, write_table


def run_chain(tmp_path, xyz, method="msac", tiling="static", extra=None, rgb=None, **pothole_overrides):
    """The declared potholes pipeline, step by step without a store."""
    src = write_las(tmp_path / "in.laz", Cloud(xyz, rgb=rgb, extra=extra or {}, meta={"input_units": "m"}))
    params = {"tiles": {"mode": tiling}, "plane_fit": {"method": method}, "potholes": pothole_overrides}
    res = pipelines.run(pipelines.PlainRunner(tmp_path), POTHOLES, {}, params,
                        done={"pointcloud_import": pipelines.given(cloud=src)},
                        steps=POTHOLES.between(after="pointcloud_import", until="potholes"))
    out = {"clean": res["clean"].outputs["cloud"], "transform": res["level"].outputs["transform"],
           "road": res["road_isolate"].outputs["cloud"], "tiles": res["tiles"].outputs["tiles"],
           "planes": res["plane_fit"].outputs["planes"]}
    return {**out, **{f"p_{k}": v for k, v in res["potholes"].outputs.items()}, "metrics": res["potholes"].metrics}


def to_level(rows, matrix):
    inv = np.linalg.inv(matrix)
    return [inv[:3, :3] @ [r["x"], r["y"], r["z"]] + inv[:3, 3] for r in rows]


@pytest.fixture(scope="module")
def patch():
    return road_patch(n=200_000)


@pytest.fixture(scope="module")
def static_run(tmp_path_factory, patch):
    xyz, _ = patch
    return run_chain(tmp_path_factory.mktemp("static"), xyz)


def test_finds_every_pothole_and_measures_it(static_run, patch):
    _, matrix = patch
    rows = read_rows(static_run["p_potholes"])
    found = to_level(rows, matrix)
    assert len(rows) == len(BOWLS)  # no dip, no hole, no box edge, no tile border reported
    for b in BOWLS:
        d = [math.hypot(p[0] - b.x, p[1] - b.y) for p in found]
        k = int(np.argmin(d))
        r = rows[k]
        assert d[k] < 0.2 * b.radius
        assert abs(r["max_depth_m"] - b.depth) < 0.2 * b.depth + 0.003
        assert abs(r["area_m2"] - b.area) < 0.3 * b.area
        assert abs(r["volume_m3"] - b.volume) < 0.3 * b.volume
        assert r["severity_fhwa"] in ("moderate", "high") and 0 < r["confidence"] <= 1
        assert r["outline_wkt"].startswith("POLYGON ((") and r["n_points"] > 20
    assert table_meta(static_run["p_potholes"])["units_assumed"] == "m"


@pytest.mark.parametrize("phases", [4, 1])
def test_the_grid_moved_half_a_cell_changes_no_call_and_no_depth(tmp_path, static_run, phases):
    """Each pothole is measured on the grid moved by half a cell along, across and both, and reported as the
    median: moving the levelled frame by half a cell gives the same four grids, so the same table. With one
    grid (phases=1) the same move shifts the depths, the noise two surveys of one road would read as growth."""
    from stages.potholes import potholes as pm

    level = json.loads(static_run["transform"].read_text())
    cell = static_run["metrics"]["cell_m"]
    params = pm.PotholeParams(cell_m=cell, grid_phases=phases, min_phases=min(phases, 3))
    tables = []
    for k, shift in enumerate((0.0, 0.5)):
        m = np.array(level["input_to_level"])
        m[0, 3] += shift * cell
        folder = tmp_path / str(k)
        folder.mkdir()
        (folder / "transform.json").write_text(json.dumps({**level, "input_to_level": m.tolist()}))
        inputs = {"cloud": static_run["road"], "transform": folder / "transform.json", "tiles": static_run["tiles"],
                  "planes": static_run["planes"]}
        tables.append(read_rows(run_plain(pm.STAGE, params, inputs, folder).outputs["potholes"]))
    depths = [sorted(round(r["max_depth_m"], 6) for r in t) for t in tables]
    assert len(depths[0]) >= len(BOWLS)
    if phases == 4:
        assert depths[0] == depths[1]
        assert all(0 <= r["depth_spread_m"] < 0.004 for r in tables[0])  # the bowls: under 4 mm across phases
        assert any(r["depth_spread_m"] > 0 for r in tables[0])
    else:
        assert depths[0] != depths[1]


def test_no_data_hole_and_dip_are_not_potholes(static_run, patch):
    _, matrix = patch
    found = to_level(read_rows(static_run["p_potholes"]), matrix)
    for x, y, r in (HOLE, (DIP.x, DIP.y, DIP.radius)):
        assert all(math.hypot(p[0] - x, p[1] - y) > r for p in found)


def test_pothole_cloud_has_depths_in_input_frame(static_run, patch):
    xyz, _ = patch
    pc = read_cloud(static_run["p_cloud"])
    assert len(pc) > 0 and pc.extra["depth_m"].max() > 0.03
    assert np.all(pc.xyz.min(axis=0) >= xyz.min(axis=0) - 1e-6) and np.all(pc.xyz.max(axis=0) <= xyz.max(axis=0) + 1e-6)


def test_road_isolation_drops_clutter_keeps_potholes(static_run, patch):
    _, matrix = patch
    road = read_cloud(static_run["road"])
    inv = np.linalg.inv(matrix)
    lev = road.xyz @ inv[:3, :3].T + inv[:3, 3]
    box = (lev[:, 0] > 1.1) & (lev[:, 0] < 1.9) & (lev[:, 1] > -1.9) & (lev[:, 1] < -1.3)
    assert not box.any()
    assert (np.abs(lev[:, 1]) > 2.6).mean() < 0.01  # curbs and verges gone
    deep = BOWLS[1]
    assert (np.hypot(lev[:, 0] - deep.x, lev[:, 1] - deep.y) < 0.1 * deep.radius).sum() > 5


def test_sliding_windows_merge_duplicates(tmp_path, patch):
    xyz, _ = patch
    out = run_chain(tmp_path, xyz, tiling="sliding")
    rows = read_rows(out["p_potholes"])
    assert len(rows) == len(BOWLS)
    assert len(read_rows(out["tiles"])) > 3


def test_report_method_runs_two_planes_per_tile(tmp_path, patch):
    xyz, _ = patch
    out = run_chain(tmp_path, xyz, method="report")
    planes = read_rows(out["planes"])
    assert {p["plane"] for p in planes} == {0, 1}
    assert all(p["trials"] > 0 for p in planes)


def test_heatmap_png(tmp_path, static_run):
    io = run_plain(heatmap.STAGE, heatmap.HeatmapParams(), {"grid": static_run["p_grid"], "potholes": static_run["p_potholes"]},
                   tmp_path)
    png = io.outputs["heatmap"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_level_recovers_tilt_of_30_degrees(tmp_path):
    xyz, matrix = road_patch(n=30_000, tilt_deg=30.0, bowls=(), hole=None)
    src = write_las(tmp_path / "in.laz", Cloud(xyz))
    io = run_plain(level.STAGE, level.LevelParams(), {"cloud": src}, tmp_path / "lv")
    assert abs(io.metrics["tilt_deg"] - 30.0) < 1.0
    assert any("tilted" in w for w in io.warnings)


def test_level_takes_the_road_axis_from_the_cameras_input(tmp_path):
    xyz, _ = road_patch(n=20_000, tilt_deg=0.0, bowls=(), hole=None)  # the road runs at 20 deg in the cloud frame
    src = write_las(tmp_path / "in.laz", Cloud(xyz))
    assert run_plain(level.STAGE, level.LevelParams(), {"cloud": src}, tmp_path / "lv0").metrics["heading_deg"] == \
        pytest.approx(20.0, abs=1.0)
    a = math.radians(35.0)  # a camera path that heads elsewhere: its first-to-last direction wins
    rows = [{"keyframe": k, "cx": 500.0 + k * math.cos(a), "cy": 200.0 + k * math.sin(a), "cz": 31.5} for k in range(10)]
    for name, path in (("fwd", rows), ("back", rows[::-1])):
        cams = write_table(tmp_path / f"cameras_{name}.parquet", path)
        io = run_plain(level.STAGE, level.LevelParams(), {"cloud": src, "cameras": cams}, tmp_path / f"lv_{name}")
        info = json.loads(io.outputs["transform"].read_text())
        assert info["axis_source"] == "trajectory"
        assert io.metrics["heading_deg"] == pytest.approx(35.0 if name == "fwd" else -145.0, abs=1.0)


def test_clean_keeps_the_far_road_a_camera_sampled_sparsely_and_drops_the_specks(tmp_path):
    """A camera's road: a pixel's footprint grows with range, so the samples thin out 15x from 1 to 15 m;
    specks float off it, near and far. Outlier removal must go by each point's own neighbourhood."""
    rng = np.random.default_rng(3)
    rows = []
    for x in np.arange(1.0, 15.0, 0.01):  # a sample spacing of 4 mm x range, 2 mm of depth noise
        step = 0.004 * x
        if rng.uniform() < 0.01 / step:
            y = np.arange(-2.0, 2.0, step) + rng.uniform(0, step)
            rows.append(np.column_stack([np.full_like(y, x), y, rng.normal(0, 0.002, len(y))]))
    road = np.vstack(rows)
    sx = rng.uniform(1, 15, 60)  # each 4-10 of the road's sample spacings there above or below it
    specks = np.column_stack([sx, rng.uniform(-2, 2, 60), rng.choice([-1, 1], 60) * rng.uniform(4, 10, 60) * 0.004 * sx])
    path = write_las(tmp_path / "road.laz", Cloud(np.vstack([road, specks])))
    far = road[:, 0] > 10

    def kept(method):
        run = run_plain(clean.STAGE, clean.CleanParams(method=method), {"cloud": path}, tmp_path / method)
        xyz = read_cloud(run.outputs["cloud"]).xyz
        return int((np.abs(xyz[:, 2]) > 0.01).sum()), (xyz[:, 0] > 10).sum() / far.sum()

    specks_left, far_share = kept("local")
    assert specks_left == 0 and far_share > 0.97, (specks_left, far_share)
    # the whole cloud's threshold (open3d's SOR) drops the far road as if it were specks
    assert kept("sor")[1] < 0.5


def test_bad_inputs_are_one_line_errors(tmp_path):
    tiny = write_las(tmp_path / "tiny.laz", Cloud(np.random.default_rng(0).uniform(size=(20, 3))))
    with pytest.raises(StageError, match="only 20"):
        run_plain(clean.STAGE, clean.CleanParams(), {"cloud": tiny}, tmp_path / "c")
    noroad = write_las(tmp_path / "noroad.laz", Cloud(np.random.default_rng(0).uniform(0, 5, size=(5000, 3))))
    with pytest.raises(StageError, match="no dominant road plane|no road"):
        t = run_plain(level.STAGE, level.LevelParams(), {"cloud": noroad}, tmp_path / "l").outputs["transform"]
        run_plain(road_isolate.STAGE, road_isolate.RoadIsolateParams(), {"cloud": noroad, "transform": t}, tmp_path / "r")
    with pytest.raises(StageError, match="unknown mode"):
        tiles.make_tiles(np.arange(10.0), tiles.TilesParams(mode="diagonal"))


def test_cli_on_a_millimetre_ply_writes_every_output_in_metres(tmp_path, capsys):
    from flows.cli import main
    from storage.pointcloud import write_cloud

    xyz, matrix = road_patch(n=120_000, seed=3)
    src = write_cloud(tmp_path / "road_mm.ply", Cloud(xyz * 1000.0))
    out = tmp_path / "out"
    assert main(["potholes", str(src), "--out", str(out), "--tiling", "sliding"]) == 0
    for name in ("potholes.parquet", "potholes.laz", "road.laz", "plane_fits.parquet", "heatmap.png"):
        assert (out / name).stat().st_size > 0
    assert "units assumed: mm" in capsys.readouterr().out
    rows = read_rows(out / "potholes.parquet")
    found = to_level(rows, matrix)  # metres, in the input's axes
    assert all(min(math.hypot(p[0] - b.x, p[1] - b.y) for p in found) < 0.2 * b.radius for b in BOWLS)
    assert table_meta(out / "potholes.parquet")["units_assumed"] == "mm"


SMALL_BOWLS = (Bowl(3.0, 0.8, 0.09, 0.045), Bowl(7.5, -1.0, 0.4, 0.06), Bowl(11.0, 0.3, 0.1, 0.035))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_sparse_cloud_finds_small_potholes_and_no_blunder_is_one(tmp_path, seed):
    # ~450 points/m2 (a 10 M-point kilometre): cells of about 9 cm, so an 18 cm pothole is two cells across,
    # and an outlier left alone in its cell would smooth into a one-cell hole
    xyz, matrix = road_patch(n=40_000, seed=seed, bowls=SMALL_BOWLS, hole=None)
    out = run_chain(tmp_path, xyz)
    rows = read_rows(out["p_potholes"])
    found = to_level(rows, matrix)
    assert len(rows) == len(SMALL_BOWLS), [(round(p[0], 2), round(p[1], 2)) for p in found]
    for b in SMALL_BOWLS:
        k = int(np.argmin([math.hypot(p[0] - b.x, p[1] - b.y) for p in found]))
        assert math.hypot(found[k][0] - b.x, found[k][1] - b.y) < b.radius  # within a cell
        assert abs(rows[k]["max_depth_m"] - b.depth) < 0.5 * b.depth  # two cells across: floor and walls averaged


def test_flat_road_gives_an_empty_typed_table(tmp_path):
    xyz, _ = road_patch(n=40_000, bowls=(), hole=None, seed=5)
    out = run_chain(tmp_path, xyz)
    rows = read_rows(out["p_potholes"])
    assert rows == [] and "max_depth_m" in read_table(out["p_potholes"]).schema.names


def test_a_road_cut_by_a_gap_in_the_cloud_is_kept_on_both_sides(tmp_path):
    xyz, matrix = road_patch(n=200_000)
    x_level = (xyz - matrix[:3, 3]) @ matrix[:3, :3][:, 0]  # along the road
    run = run_chain(tmp_path, xyz[(x_level < 5.0) | (x_level > 5.6)])  # no points across the road for 0.6 m
    found = to_level(read_rows(run["p_potholes"]), matrix)
    for b in BOWLS:  # on both sides of the gap
        assert min(math.hypot(p[0] - b.x, p[1] - b.y) for p in found) < 0.2 * b.radius
    road = apply(np.linalg.inv(matrix), read_cloud(run["road"]).xyz)
    assert np.abs(road[:, 1]).max() < 2.6  # the verges beside the road are separate sheets too, and stay out


def test_the_far_road_seen_in_patches_is_road_and_the_verge_behind_the_curb_is_not(tmp_path):
    """Beyond 1.2 m of the axis the camera saw the road in 0.4 m patches 0.2 m apart (the real walk clip's far
    road): each patch is its own sheet, and the road they belong to has no curb between them and it."""
    xyz, matrix = road_patch(n=300_000, outliers=0.0)
    lev = (xyz - matrix[:3, 3]) @ matrix[:3, :3]
    patch = np.hypot((lev[:, 0] + 0.3) % 0.6 - 0.3, (lev[:, 1] + 0.3) % 0.6 - 0.3) < 0.2
    far = (np.abs(lev[:, 1]) > 1.2) & (np.abs(lev[:, 1]) < 2.3)
    seen = ~far | patch
    run = run_chain(tmp_path, xyz[seen])
    road = (read_cloud(run["road"]).xyz - matrix[:3, 3]) @ matrix[:3, :3]
    in_patches = (far & patch).sum()
    kept = ((np.abs(road[:, 1]) > 1.2) & (np.abs(road[:, 1]) < 2.3)).sum()
    assert kept > 0.9 * in_patches, (kept, in_patches)
    assert (np.abs(road[:, 1]) > 2.6).mean() < 0.01  # the verges behind the curbs stay out


def test_a_step_in_the_surface_is_not_a_pothole(tmp_path):
    """Beyond 12 m the road lies 0.3 m lower (two passes of a hand-held camera that SfM left apart, as on the
    real walk): the smooth surface, pulled up by the kerbs beside the drop, puts two 'potholes' of 110-135 mm
    over 4.7-4.9 m2 along them. One's rim is level with its floor on the far side: a step, rejected.
    (The other's far rim is 3% of its depth above its floor in one sector only, and it stays: the guard
    tolerates a sector in eight, for potholes at the edge of what the camera saw.) The bowls stay."""
    xyz, matrix = road_patch(n=200_000, length=18.0, bowls=BOWLS[:2], hole=None)
    level_xyz = (xyz - matrix[:3, 3]) @ matrix[:3, :3]
    level_xyz[:, 2] -= 0.3 * np.clip((level_xyz[:, 0] - 12.0) / 0.5, 0, 1)
    stepped = level_xyz @ matrix[:3, :3].T + matrix[:3, 3]
    found = {}
    for guard in (0.0, PotholeParams().rim_min_sectors):
        run = run_chain(tmp_path / str(guard), stepped, rim_min_sectors=guard)
        rows = read_rows(run["p_potholes"])
        found[guard] = [(p, r["max_depth_m"]) for r, p in zip(rows, to_level(rows, matrix))]
        for b in BOWLS[:2]:
            assert min(math.hypot(p[0] - b.x, p[1] - b.y) for p, _ in found[guard]) < 0.2 * b.radius
    ghosts = sorted(d for p, d in found[0.0] if p[0] > 12)
    assert len(ghosts) == 2 and ghosts[0] > 0.1, found[0.0]
    kept = [d for p, d in found[guard] if p[0] > 12]
    assert len(kept) == 1 and kept[0] in ghosts, found[guard]
    assert len([r for r in run["metrics"]["rejected"] if r["why"] == "step" and r["max_depth_m"] > 0.1]) == 1


@pytest.fixture(scope="module")
def unseen_floors(tmp_path_factory):
    """The far 60% of two bowls' interiors has no points, as behind a deep pothole's near wall."""
    xyz, matrix = road_patch(n=200_000)
    level_xy = ((xyz - matrix[:3, 3]) @ matrix[:3, :3])[:, :2]

    def shadow(b):
        return (np.hypot(level_xy[:, 0] - b.x, level_xy[:, 1] - b.y) < 0.9 * b.radius) & (level_xy[:, 0] > b.x - 0.2 * b.radius)

    run = run_chain(tmp_path_factory.mktemp("unseen"), xyz[~(shadow(BOWLS[1]) | shadow(BOWLS[2]))])
    rows = read_rows(run["p_potholes"])

    def near(b):
        return [r for r, p in zip(rows, to_level(rows, matrix)) if math.hypot(p[0] - b.x, p[1] - b.y) < 0.3]

    return run, matrix, near


def test_a_deep_pothole_with_an_unseen_floor_is_found(unseen_floors):
    _, _, near = unseen_floors
    deep = BOWLS[1]  # 60 mm deep
    (hit,) = near(deep)
    assert hit["coverage"] < 0.85 and abs(hit["max_depth_m"] - deep.depth) < 0.2 * deep.depth


def test_a_shallow_pothole_with_the_same_gap_is_rejected(unseen_floors):
    """Still on the edge of the coverage guard: with cell edges at multiples of the cell it is rejected at the
    auto cell (0.042 m) and at 0.038-0.046 m but 0.044, where its seen crescent covers 0.855 of it (guard 0.85).
    With the edges at the cloud's corner it failed at 0.042 (0.857)."""
    run, matrix, near = unseen_floors
    shallow = BOWLS[2]  # 30 mm deep
    assert not near(shallow)
    at = apply(matrix, np.array([[shallow.x, shallow.y, 0.0]]))[0]  # rejects are given in the input frame
    assert any(r["why"].startswith("no_data") and math.hypot(r["x"] - at[0], r["y"] - at[1]) < 0.3
               for r in run["metrics"]["rejected"])


def test_a_depression_confirmed_by_one_view_only_is_rejected(tmp_path):
    """Dense clouds carry per-point `views_agreeing`; the 30 mm bowl's points are marked as seen twice only."""
    xyz, matrix = road_patch(n=200_000)
    level_xy = ((xyz - matrix[:3, 3]) @ matrix[:3, :3])[:, :2]
    weak = BOWLS[2]
    views = np.where(np.hypot(level_xy[:, 0] - weak.x, level_xy[:, 1] - weak.y) < 2 * weak.radius, 1, 3).astype(np.uint8)
    run = run_chain(tmp_path, xyz, extra={"views_agreeing": views})
    found = to_level(read_rows(run["p_potholes"]), matrix)
    near = lambda b: [p for p in found if math.hypot(p[0] - b.x, p[1] - b.y) < 0.2 * b.radius]  # noqa: E731
    assert near(BOWLS[0]) and near(BOWLS[1]) and not near(weak)
    assert any("one_view" in r["why"] for r in run["metrics"]["rejected"])


@pytest.mark.parametrize("far", [False, True])
def test_a_pothole_narrower_than_the_footprint_it_was_seen_with_is_below_the_resolution(tmp_path, far):
    """Dense clouds carry each point's `footprint` (the road its matching window spanned); the 0.3 m bowl seen
    only through a 0.4 m footprint (from afar) cannot be told from the window's correlated noise."""
    xyz, matrix = road_patch(n=200_000)
    level_xy = ((xyz - matrix[:3, 3]) @ matrix[:3, :3])[:, :2]
    small = BOWLS[2]
    seen_far = np.hypot(level_xy[:, 0] - small.x, level_xy[:, 1] - small.y) < 2 * small.radius
    foot = np.where(seen_far & far, 0.4, 0.05).astype(np.float32)
    run = run_chain(tmp_path, xyz, extra={"footprint": foot})
    rows = read_rows(run["p_potholes"])
    assert rows and all(r["resolution_m"] == pytest.approx(0.05) for r in rows)  # how finely each was measured
    found = to_level(rows, matrix)
    near = lambda b: [p for p in found if math.hypot(p[0] - b.x, p[1] - b.y) < 0.2 * b.radius]  # noqa: E731
    assert near(BOWLS[0]) and near(BOWLS[1])
    assert bool(near(small)) is not far
    assert any(r["why"] == "unresolved" for r in run["metrics"]["rejected"]) is far  # the bowl, and nothing else


def _water_in_a_bowl(fill: float = 0.7, noise: float = 0.003):
    """The patch with the 60 mm bowl filled to `fill` of its depth with level water: (xyz, matrix, levelled xyz,
    points under the water, water z, lowest rim z)."""
    xyz, matrix = road_patch(n=200_000, noise=noise)
    lv = (xyz - matrix[:3, 3]) @ matrix[:3, :3]
    b = BOWLS[1]
    a = np.linspace(0, 2 * np.pi, 360)
    z_rim = float(np.min(0.01 * (b.x + b.radius * np.cos(a)) - 0.02 * np.abs(b.y + b.radius * np.sin(a))))
    z_floor = 0.01 * b.x - 0.02 * abs(b.y) - b.depth
    z_water = z_floor + fill * (z_rim - z_floor)
    wet = (np.hypot(lv[:, 0] - b.x, lv[:, 1] - b.y) < b.radius) & (lv[:, 2] < z_water + noise)  # + noise
    return xyz, matrix, lv, wet, z_water, z_rim


def _one_water_pothole(run, matrix, z_rim, z_water):
    b = BOWLS[1]
    rows = read_rows(run["p_potholes"])
    found = to_level(rows, matrix)
    near = [r for r, p in zip(rows, found) if math.hypot(p[0] - b.x, p[1] - b.y) < 0.5 * b.radius]
    assert len(near) == 1 and near[0]["water_filled"]
    assert 0.3 * (z_rim - z_water) < near[0]["max_depth_m"] <= b.depth  # the waterline: a lower bound
    assert abs(near[0]["area_m2"] - b.area) < 0.3 * b.area  # the outline goes round the water, not inside the wall
    others = [r for r, p in zip(rows, found) if math.hypot(p[0] - b.x, p[1] - b.y) >= 0.5 * b.radius]
    assert len(others) == len(BOWLS) - 1 and not any(r["water_filled"] for r in others)


def test_a_water_filled_pothole_is_reported_with_its_waterline_as_a_lower_bound(tmp_path):
    """Water mirroring the sky leaves no points on its surface: the 60 mm bowl, filled to 70% of its depth with
    level water, is a hole in the cloud bounded by the bowl's wall above the waterline."""
    xyz, matrix, _, wet, z_water, z_rim = _water_in_a_bowl()
    run = run_chain(tmp_path, xyz[~wet])
    _one_water_pothole(run, matrix, z_rim, z_water)


def test_water_whose_mirror_gave_depths_is_found_by_the_sky_in_it(tmp_path):
    """Where the dense matcher did find depths on the water, they are the mirror's: the sky's colour, below the
    water by as much as the rim stands above it. Still a water-filled pothole, its depth never the mirror's."""
    xyz, matrix, lv, wet, z_water, z_rim = _water_in_a_bowl()
    rng = np.random.default_rng(3)
    rgb = np.clip(rng.normal(92, 12, (len(xyz), 1)) * [1.0, 1.0, 1.02], 0, 255)  # grey asphalt
    mirror = lv[wet].copy()
    mirror[:, 2] = z_water - rng.uniform(0, 1, wet.sum()) * (z_rim - z_water)  # 0 .. the rim's height, below
    xyz = xyz.copy()
    xyz[wet] = mirror @ matrix[:3, :3].T + matrix[:3, 3]
    rgb[wet] = rng.normal([150, 180, 225], 10, (wet.sum(), 3))  # the sky, mirrored
    run = run_chain(tmp_path, xyz, rgb=np.clip(rgb, 0, 255).astype(np.uint8))
    _one_water_pothole(run, matrix, z_rim, z_water)


def test_turbid_water_is_found_by_its_waterline_all_round_a_small_hole(tmp_path):
    """Muddy water has texture: the matcher finds its surface, level at the waterline, and only the mirror in its
    middle is a hole in the data, a seventh of the pothole (the real walk's brown pools, in a cloud as noisy as
    that walk's: 8 mm). Water all the same, its waterline all round the hole. A hole as big behind the near wall
    of a dry pothole with a flat floor has a level shore too, but on one side only: the wall's top is on the
    other; it is a pothole, not water."""
    noise, b = 0.008, BOWLS[1]
    xyz, matrix, lv, _, z_water, z_rim = _water_in_a_bowl(noise=noise)
    r = np.hypot(lv[:, 0] - b.x, lv[:, 1] - b.y)
    wet = (r < b.radius) & (0.01 * lv[:, 0] - 0.02 * np.abs(lv[:, 1]) - b.depth_at(lv[:, 0], lv[:, 1]) < z_water)
    rng = np.random.default_rng(7)
    turbid = lv.copy()
    turbid[wet, 2] = z_water + rng.normal(0, noise, wet.sum())
    mirror = wet & (r < 0.15)
    dry = lv.copy()  # a flat floor b.depth down, a vertical wall
    inside = r < b.radius
    dry[inside, 2] = 0.01 * lv[inside, 0] - 0.02 * np.abs(lv[inside, 1]) - b.depth + rng.normal(0, noise, inside.sum())
    behind_wall = inside & (lv[:, 0] < b.x - 0.5 * b.radius)
    for name, levelled, water in (("turbid", turbid[~mirror], True), ("dry", dry[~behind_wall], False)):
        (tmp_path / name).mkdir()
        run = run_chain(tmp_path / name, levelled @ matrix[:3, :3].T + matrix[:3, 3])
        rows = read_rows(run["p_potholes"])
        at = [r for r, p in zip(rows, to_level(rows, matrix)) if math.hypot(p[0] - b.x, p[1] - b.y) < 0.5 * b.radius]
        assert len(at) == 1 and at[0]["water_filled"] == water, (name, at)
        if water:
            assert 0.3 * (z_rim - z_water) < at[0]["max_depth_m"] <= b.depth
        assert not any(r["water_filled"] for r in rows if r is not at[0])


def test_water_mirroring_an_overcast_sky_is_found_beside_its_hole(tmp_path):
    """Under a grey sky the mirror is no bluer than the road, only brighter, and its flat middle gives the matcher
    nothing: the bright mirror beside that hole in the data is water. A bright line across a dry bowl, with no
    hole beside it, is paint, not sky."""
    xyz, matrix, lv, wet, z_water, z_rim = _water_in_a_bowl()
    b, dry = BOWLS[1], BOWLS[0]
    rng = np.random.default_rng(5)
    rgb = np.clip(rng.normal(92, 12, (len(xyz), 1)) * [1.0, 1.0, 1.02], 0, 255)  # grey asphalt
    middle = wet & (np.hypot(lv[:, 0] - b.x, lv[:, 1] - b.y) < 0.5 * b.radius)  # the flat grey sky: no depths
    mirror = wet & ~middle
    xyz = xyz.copy()
    lv_mirror = lv[mirror].copy()
    lv_mirror[:, 2] = z_water - rng.uniform(0, 1, mirror.sum()) * (z_rim - z_water)
    xyz[mirror] = lv_mirror @ matrix[:3, :3].T + matrix[:3, 3]
    rgb[mirror] = rng.normal([196, 198, 201], 8, (mirror.sum(), 3))  # the overcast sky near the horizon, mirrored
    paint = (np.abs(lv[:, 1] - dry.y) < 0.06) & (np.abs(lv[:, 0] - dry.x) < 1.5 * dry.radius)
    rgb[paint] = rng.normal([205, 205, 203], 8, (paint.sum(), 3))
    run = run_chain(tmp_path, xyz[~middle], rgb=np.clip(rgb[~middle], 0, 255).astype(np.uint8))
    _one_water_pothole(run, matrix, z_rim, z_water)


def _las_at(path, xyz, scale):
    """A LAS file with the coordinates stored at `scale` metres resolution."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = np.full(3, scale), np.floor(xyz.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.write(path)
    return path


def test_potholes_do_not_depend_on_coordinate_rounding_or_point_order(tmp_path):
    """The same generated road stored at 0.01 mm, at 0.1 mm and in another point order gives the same potholes."""
    from stages.synth.cloud import CloudParams, sample_cloud
    from stages.synth.road import RoadParams, make_road

    xyz = sample_cloud(make_road(RoadParams(seed=0, length_m=20.0)), CloudParams(n_points=250_000, seed=0)).xyz
    shuffled = xyz[np.random.default_rng(7).permutation(len(xyz))]
    found = {}
    for name, points, scale in (("fine", xyz, 1e-5), ("coarse", xyz, 1e-4), ("shuffled", shuffled, 1e-5)):
        src = _las_at(tmp_path / f"{name}.las", points, scale)
        res = pipelines.run(pipelines.PlainRunner(tmp_path / name), POTHOLES, {"input": src},
                            {"pointcloud_import": {"units": "m"}})
        found[name] = sorted(read_rows(res["distresses"].outputs["potholes"]), key=lambda r: r["x"])
    assert len(found["fine"]) >= 3
    for name in ("coarse", "shuffled"):
        assert len(found[name]) == len(found["fine"]), name
        for a, b in zip(found["fine"], found[name]):
            assert abs(a["max_depth_m"] - b["max_depth_m"]) <= 0.001, (name, a, b)
            assert math.hypot(a["x"] - b["x"], a["y"] - b["y"]) <= 0.005, (name, a, b)
