"""Matching potholes across surveys reconstructed in different frames, and track bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.potholes import pothole_match
from storage.catalog import index_domain_rows
from storage.stage import StageError, run_plain
from storage.store import Store
from storage.tables import read_rows, table_meta, write_table


def _potholes(xyz, prefix="P", depth=None):
    return [{"pothole_id": f"{prefix}{i:03d}", "x": p[0], "y": p[1], "z": p[2],
             "max_depth_m": 0.03 + 0.01 * i if depth is None else depth[i]} for i, p in enumerate(xyz)]


def _rigid(yaw: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = t
    return T


def _scene(seed=0, n=10):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(0, 60, n), rng.uniform(-3.5, 3.5, n), rng.normal(0, 0.02, n)]


def _run(tmp_path, prev_rows, cur_rows, **params):
    write_table(tmp_path / "prev.parquet", prev_rows)
    write_table(tmp_path / "cur.parquet", cur_rows)
    io = run_plain(pothole_match.STAGE, pothole_match.MatchParams(**params),
                   {"previous": tmp_path / "prev.parquet", "current": tmp_path / "cur.parquet"}, tmp_path / "out")
    return io, read_rows(io.outputs["matches"])


def test_recovers_rigid_frame_change_with_new_and_repaired_potholes(tmp_path):
    world = _scene(n=12)
    rng = np.random.default_rng(5)
    R = Rotation.from_euler("xyz", [8, -5, 137], degrees=True).as_matrix()
    t = np.array([412.0, -97.0, 31.0])
    # survey 2: potholes 0 and 1 repaired, two new ones, every centroid moved a few cm by growth
    keep = np.arange(2, 12)
    new = np.array([[10.0, 2.0, 0.0], [45.0, -1.0, 0.0]])
    cur_world = np.vstack([world[keep] + rng.normal(0, 0.04, (len(keep), 3)), new])
    cur_frame = cur_world @ R.T + t
    prev_rows = _potholes(world, "A")
    cur_rows = _potholes(cur_frame, "B")
    io, rows = _run(tmp_path, prev_rows, cur_rows)
    by_id = {r["pothole_id"]: r for r in rows if r["pothole_id"]}
    for k, i in enumerate(keep):
        assert by_id[f"B{k:03d}"]["previous_pothole_id"] == f"A{i:03d}"
    assert by_id["B010"]["status"] == "new" and by_id["B011"]["status"] == "new"
    assert sorted(r["previous_pothole_id"] for r in rows if r["status"] == "gone") == ["A000", "A001"]
    T = np.array(table_meta(io.outputs["matches"])["current_to_previous"])
    assert np.allclose(T[:3, :3], R.T, atol=0.02)


def test_shared_frame_and_too_few_potholes(tmp_path):
    world = _scene(n=4)
    _, rows = _run(tmp_path, _potholes(world, "A"), _potholes(world + 0.05, "B"), align="none")
    assert all(r["status"] == "matched" for r in rows)
    with pytest.raises(StageError, match="cannot align surveys"):
        _run(tmp_path, _potholes(world[:2], "A"), _potholes(world[:2], "B"))
    _, rows = _run(tmp_path, [], _potholes(world, "B"))
    assert {r["status"] for r in rows} == {"new"}


def test_tracks_carry_over_and_new_ones_start(tmp_path):
    store = Store(tmp_path / "store")
    for sid, date in (("s1", "2026-10-01"), ("s2", "2026-11-01")):
        store.register_survey(sid, {"route_id": "r1", "survey_date": date})
    write_table(tmp_path / "p1.parquet", [{"pothole_id": "A1", "x": 0.0, "y": 0.0, "z": 0.0, "max_depth_m": 0.03,
                                           "area_m2": 0.1, "volume_m3": 0.001}])
    write_table(tmp_path / "p2.parquet", [{"pothole_id": "B1", "x": 0.0, "y": 0.0, "z": 0.0, "max_depth_m": 0.05,
                                           "area_m2": 0.2, "volume_m3": 0.003},
                                          {"pothole_id": "B2", "x": 9.0, "y": 0.0, "z": 0.0, "max_depth_m": 0.02,
                                           "area_m2": 0.05, "volume_m3": 0.0005}])
    with store.catalog.write() as con:
        index_domain_rows(con, "potholes", "s1", "r-1", "a1", tmp_path / "p1.parquet")
        index_domain_rows(con, "potholes", "s2", "r-2", "a2", tmp_path / "p2.parquet")
    tracks = store.catalog.record_pothole_tracks("s1", "s2", "r-3", [
        {"pothole_id": "B1", "previous_pothole_id": "A1", "distance_m": 0.01},
        {"pothole_id": "B2", "previous_pothole_id": None, "distance_m": None}])
    assert tracks == {"B1": "s1:A1", "B2": "s2:B2"}
    growth = store.catalog.rows("SELECT track_id, depth_change_m, area_change_m2, days_between FROM pothole_growth "
                                "WHERE survey_id='s2' ORDER BY track_id")
    assert growth[0]["track_id"] == "s1:A1" and growth[0]["depth_change_m"] == pytest.approx(0.02)
    assert growth[0]["days_between"] == 31 and growth[1]["depth_change_m"] is None


def test_each_survey_is_chained_to_its_routes_reference_frame(tmp_path):
    """Three surveys in three unrelated frames: the recorded transforms put one pothole at one place (x_ref,
    y_ref) in every survey of its track, and the route's first survey is the reference."""
    from stages.geometry.transform import apply, invert

    store = Store(tmp_path / "store")
    for i, sid in enumerate(("s1", "s2", "s3")):
        store.catalog.register_survey(sid, "r", f"2026-0{i + 1}-01", None, None, {}, {})
    world = np.array([[3.0, 1.0, 0.0], [10.0, -1.2, 0.01]])
    to_world = {"s1": np.eye(4), "s2": _rigid(0.4, [5.0, -2.0, 0.1]), "s3": _rigid(-1.1, [-30.0, 7.0, -0.2])}
    for sid, T in to_world.items():
        local = apply(invert(T), world)
        write_table(tmp_path / f"{sid}.parquet", [{"pothole_id": f"{sid}P{k}", "x": x, "y": y, "z": z, "max_depth_m": 0.03}
                                                  for k, (x, y, z) in enumerate(local)])
        with store.catalog.write() as con:
            index_domain_rows(con, "potholes", sid, f"run-{sid}", f"a-{sid}", tmp_path / f"{sid}.parquet")
    for prev, cur in (("s1", "s2"), ("s2", "s3")):
        matches = [{"pothole_id": f"{cur}P{k}", "previous_pothole_id": f"{prev}P{k}", "distance_m": 0.0} for k in (0, 1)]
        store.catalog.record_pothole_tracks(prev, cur, f"m-{cur}", matches,
                                            invert(to_world[prev]) @ to_world[cur], 2)
    rows = store.catalog.rows("SELECT survey_id, track_id, reference_survey_id, x_ref, y_ref, z_ref FROM pothole_history "
                              "ORDER BY track_id, survey_id")
    assert len(rows) == 6 and {r["reference_survey_id"] for r in rows} == {"s1"}
    for r in rows:
        k = int(r["track_id"][-1])
        assert np.allclose([r["x_ref"], r["y_ref"], r["z_ref"]], world[k], atol=1e-9), r
    assert len({r["track_id"] for r in rows}) == 2
