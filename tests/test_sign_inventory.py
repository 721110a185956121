"""The sign inventory: per-frame boxes of one physical sign fused with the camera poses into one sign
(gaps, a mislabelled shape, gross stereo outliers), georeferenced with a CRS."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stages.signs.sign_inventory import SignInventoryParams, fuse, read_poses
from stages.synth.signs import SignSceneParams, stereo_calib
from storage.stage import StageError
from storage.tables import read_rows

CALIB = stereo_calib(SignSceneParams())  # KITTI's full-size left/right cameras


def _drive(tmp_path, signs: dict, n: int = 14, turn: float = 0.02, seed: int = 1, enu: bool = False):
    """Boxes a stereo camera would report driving 2 m a frame past `signs` (world centres): bearings within
    0.5 px, disparities within 0.3 px, except a two-frame gap, one frame calling the circle a diamond and two
    views whose stereo depth is background's; and the poses file."""
    rng = np.random.default_rng(seed)
    fx, fb, cx, cy = CALIB.fx, CALIB.fx * CALIB.baseline, CALIB.cx, CALIB.cy
    to_world = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]) if enu else np.eye(3)  # camera axes -> world
    origin = np.array([456000.0, 5430000.0, 110.0]) if enu else np.zeros(3)
    lines, rows = [], []
    for f in range(n):
        yaw = turn * f  # the car turns slowly while driving 2 m a frame
        R = to_world @ np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        t = origin + to_world @ np.array([0.0, 0.0, 2.0 * f])
        lines.append(f"{f * 0.1:.1f} " + " ".join(f"{v:.9f}" for v in np.hstack([R, t[:, None]]).ravel()))
        for cls, w in signs.items():
            cam = R.T @ (w - t)
            if cam[2] < 6 or (cls == "rectangle" and f in (4, 5)):  # passed, or hidden for two frames
                continue
            u = fx * cam[0] / cam[2] + rng.normal(0, 0.5)
            v = fx * cam[1] / cam[2] + rng.normal(0, 0.5)
            d = fb / cam[2] + rng.normal(0, 0.3)
            if (cls, f) in (("circle", 3), ("triangle", 6)):
                d *= 0.45  # the wall behind the plate
            z = fb / d
            side = 0.7 * fx / cam[2]
            rows.append({"frame": f"{f:06d}", "sign_id": cls[0], "cls": "diamond" if (cls, f) == ("circle", 7) else cls,
                         "x": u * z / fx, "y": v * z / fx, "z": z, "w": 0.7, "h": 0.7, "t": 0.03, "yaw": -yaw,
                         "u1": cx + u - side / 2, "v1": cy + v - side / 2, "u2": cx + u + side / 2,
                         "v2": cy + v + side / 2, "score": 0.9})
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    return rows, read_poses(tmp_path / "poses.txt")


def test_inventory_is_one_entry_per_sign_within_a_fraction_of_range(tmp_path):
    signs = {"circle": np.array([3.0, -1.5, 40.0]), "rectangle": np.array([-4.0, -2.0, 30.0]),
             "triangle": np.array([3.6, -1.5, 40.5])}  # beside the circle, further on
    rows, poses = _drive(tmp_path, signs)
    out, views = fuse(rows, poses, lambda frame: CALIB, SignInventoryParams())
    assert sorted(s["cls"] for s in out) == ["circle", "rectangle", "triangle"]
    n_boxes = {cls: sum(r["sign_id"] == cls[0] for r in rows) for cls in signs}
    for s in out:
        truth = signs[s["cls"]]
        err = np.linalg.norm([s["x"] - truth[0], s["y"] - truth[1], s["z"] - truth[2]])
        assert s["n_views"] == n_boxes[s["cls"]]  # every view, across the gap and the mislabelled frame
        assert err < 0.01 * s["range_min_m"]  # the outliers do not pull it
        assert s["position_std_pct_range"] < 2.0 and err < 3 * s["position_std_m"]  # honest uncertainty
        assert s["lat"] is None and abs(s["facing_deg"] - 180) < 2  # plates face the oncoming car
    assert len(views) == len(rows) and {v["sign_id"] for v in views} == {s["sign_id"] for s in out}
    # the views' own stereo positions scatter far more than the fused position's error
    assert max(s["view_spread_m"] for s in out) > 5 * max(s["position_std_m"] for s in out)


def test_fragments_merge_and_other_signs_stay_apart(tmp_path):
    rows, poses = _drive(tmp_path, {"circle": np.array([3.0, -1.5, 40.0])}, n=14)
    late = [r for r in rows if int(r["frame"]) < 3 or int(r["frame"]) > 10]  # lost for 8 frames
    out, _ = fuse(late, poses, lambda frame: CALIB, SignInventoryParams(max_gap_frames=2))
    assert len(out) == 1 and out[0]["n_views"] == len(late)
    # the same boxes shifted 1.5 m sideways in the world: a second sign, not more views of the first
    other = [{**r, "frame": r["frame"], "x": r["x"] + 1.5, "sign_id": "o"} for r in late]
    out, _ = fuse(late + other, poses, lambda frame: CALIB, SignInventoryParams())
    assert len(out) == 2 and all(s["n_views"] == len(late) for s in out)


def test_inventory_in_a_projected_crs_has_lat_lon(tmp_path):
    import pyproj

    centre = np.array([456003.0, 5430040.0, 111.5])  # UTM 32N, near Karlsruhe; east, north, up
    rows, poses = _drive(tmp_path, {"circle": centre}, turn=0.0, enu=True)
    (s,), _ = fuse(rows, poses, lambda frame: CALIB, SignInventoryParams(crs="EPSG:32632"))
    assert np.allclose([s["x"], s["y"], s["z"]], centre, atol=0.3)
    lon, lat = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True).transform(*centre[:2])
    assert abs(s["lat"] - lat) < 3e-6 and abs(s["lon"] - lon) < 5e-6 and 49.0 < lat < 49.1  # within 0.3 m
    assert abs(s["facing_deg"] - 180) < 2  # facing south, towards the car driving north


def test_bad_poses_are_one_line(tmp_path):
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(StageError, match="KITTI poses"):
        read_poses(tmp_path / "bad.txt")
    rows, poses = _drive(tmp_path, {"circle": np.array([3.0, -1.5, 40.0])})
    with pytest.raises(StageError, match="no pose"):
        fuse(rows, poses[:3], lambda frame: CALIB, SignInventoryParams())


def test_repeat_survey_finds_the_kept_moved_missing_and_new_signs(tmp_path):
    """Two drives down one generated road: the circle moved 2 m, the octagon taken down, a diamond put up.
    The second survey's inventory is compared with the first's as soon as it is indexed; the README's sign
    queries answer on that store."""
    import re
    import shlex

    import torch

    from flows.cli import main
    from stages.synth.signs import RouteSign, make_sign_route
    from storage.catalog import Catalog

    torch.set_num_threads(1)
    small = SignSceneParams(n_frames=5, seed=1, width=621, height=188, fx=360.77, supersample=1)
    before = [RouteSign("circle", -4.0, 30.0), RouteSign("rectangle", 4.5, 36.0, width_m=0.9),
              RouteSign("octagon", 5.0, 25.0)]
    after = [RouteSign("circle", -6.0, 30.0), before[1], RouteSign("diamond", -4.0, 34.0)]
    store, a, b = tmp_path / "store", "r1-signs-2026-03-01", "r1-signs-2026-09-01"  # the README's route and survey
    for survey, signs in ((a, before), (b, after)):
        make_sign_route(small, signs, tmp_path / survey, step_m=3.0)
        assert main(["signs", str(tmp_path / survey), "--out", str(tmp_path / f"out_{survey}"), "--detections",
                     str(tmp_path / survey / "signs_truth.parquet"), "--poses", str(tmp_path / survey / "poses.txt"),
                     "--store", str(store), "--survey", survey, "--route", "r1", "--date", survey[-10:]]) == 0
    cat = Catalog(store / "catalog.duckdb", read_only=True)
    signs = cat.rows("SELECT survey_id, sign_id, cls, x, z, n_views FROM signs ORDER BY survey_id, x")
    assert [(s["survey_id"], s["cls"]) for s in signs] == [
        (a, "circle"), (a, "rectangle"), (a, "octagon"), (b, "circle"), (b, "diamond"), (b, "rectangle")]
    for s in signs:  # each inventory entry is within 2 % of range of its generated sign
        world = read_rows(tmp_path / s["survey_id"] / "signs_world.parquet")
        truth = min(world, key=lambda w: np.hypot(w["x"] - s["x"], w["z"] - s["z"]))
        assert np.hypot(truth["x"] - s["x"], truth["z"] - s["z"]) < 0.02 * truth["z"]
    changes = cat.rows("SELECT status, x, track_id, distance_m, previous_survey_id FROM sign_tracks t "
                       "LEFT JOIN signs g USING (survey_id, sign_id) WHERE t.survey_id = ? ORDER BY status", [b])
    assert [c["status"] for c in changes] == ["kept", "missing", "moved", "new"]
    kept, missing, moved, new = changes
    assert abs(kept["x"] - 4.5) < 0.5 and all(c["previous_survey_id"] == a for c in changes)
    assert 1.7 < moved["distance_m"] < 2.3 and moved["track_id"].startswith(a)  # the circle's track goes on
    assert missing["x"] is None and new["track_id"].startswith(b)
    history = cat.rows("SELECT survey_id, status FROM sign_history WHERE track_id = ? ORDER BY survey_date",
                       [moved["track_id"]])
    assert [(h["survey_id"], h["status"]) for h in history] == [(a, "new"), (b, "moved")]
    assert cat.rows("SELECT count(*) AS n FROM sign_views WHERE survey_id = ?", [b])[0]["n"] == sum(
        s["n_views"] for s in signs if s["survey_id"] == b)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    queries = [shlex.split(line)[2] for line in re.findall(r"^roadhealth sql \"SELECT.*\"$", readme, re.M)
               if "sign" in line]
    assert len(queries) == 3
    latest, changed, boxes = (cat.rows(q) for q in queries)
    assert {r["survey_id"] for r in latest} == {b} and len(latest) == 3
    assert sorted(r["status"] for r in changed) == ["missing", "moved", "new"]
    assert len(boxes) == next(s["n_views"] for s in signs if (s["survey_id"], s["sign_id"]) == (b, "sign0000"))
