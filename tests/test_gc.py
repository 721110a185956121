"""Garbage collection on a real store: superseded outputs go, results and their lineage stay."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import pytest
from conftest import plane_cloud
from test_store import DECIMATE, DecimateParams

from stages.potholes import pointcloud_import
from storage.catalog import Catalog
from storage.gc import GcPolicy, collect
from storage.pointcloud import read_cloud, write_las
from storage.runner import Session
from storage.stage import Stage, StageIO
from storage.store import Store, StoreBusy
from storage.tables import write_table


@dataclass(frozen=True)
class CountParams:
    pass


def count_points(io: StageIO, params: CountParams) -> None:
    """A stand-in result stage: one 'pothole' whose size is the decimated cloud's point count."""
    n = len(read_cloud(io.input("cloud")))
    write_table(io.output("potholes", "potholes.parquet", kind="potholes"),
                {"pothole_id": ["P1"], "n_points": [n], "max_depth_m": [0.05]})


RESULT = Stage(name="count", fn=count_points, params=CountParams, inputs=("cloud",), outputs=("potholes",))


def _survey(store, src, survey="s1", every=2, date=None):
    meta = {"route_id": "r1", "survey_date": str(date or dt.date.today())}
    with Session.open(store, survey_id=survey, survey_meta=meta, flow="potholes") as s:
        a = s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": src})
        b = s.run(DECIMATE, DecimateParams(every=every), {"cloud": a.outputs["cloud"]})
        c = s.run(RESULT, CountParams(), {"cloud": b.outputs["cloud"]})
    return s, [a, b, c]


def _folder(result):
    return next(iter(result.outputs.values())).path.parent


def test_gc_drops_superseded_runs_and_keeps_results_lineage_and_cache(tmp_path, cloud_file):
    store = tmp_path / "store"
    old_session, old = _survey(store, cloud_file, every=2)
    new_session, new = _survey(store, cloud_file, every=4)
    leftover = store / "surveys" / "s1" / "decimate" / ".0123456789abcdef.x.part"
    leftover.mkdir()

    dry = collect(Store(store), dry_run=True)
    assert set(dry.folders) == {_folder(old[1]), _folder(old[2])} and leftover in dry.leftovers
    assert dry.bytes > 0 and _folder(old[1]).exists()

    done = collect(Store(store))
    assert not _folder(old[1]).exists() and not _folder(old[2]).exists() and not leftover.exists()
    assert _folder(old[0]).exists()  # the import is shared by the current result
    assert all(_folder(r).exists() for r in new)
    assert not old_session.recording_path.exists() and new_session.recording_path.exists()
    assert done.recordings == [(old_session.flow_run_id, old_session.recording_path)]

    cat = Catalog(store / "catalog.duckdb")
    collected = {r["artifact_id"] for r in cat.rows("SELECT artifact_id FROM artifacts WHERE collected_at IS NOT NULL")}
    assert collected == {old[1].outputs["cloud"].artifact_id, old[2].outputs["potholes"].artifact_id}
    assert cat.rows("SELECT n_points FROM potholes") == [{"n_points": 5000}]
    assert cat.rows("SELECT count(*) AS n FROM lineage WHERE artifact_id = ?",
                    [old[1].outputs["cloud"].artifact_id]) == [{"n": 1}]  # history rows stay

    assert collect(Store(store)).folders == []  # nothing more to do
    _, again = _survey(store, cloud_file, every=4)
    assert [r.status for r in again] == ["cached"] * 3
    _, back = _survey(store, cloud_file, every=2)
    assert [r.status for r in back] == ["cached", "ok", "ok"]  # collected outputs are recomputed
    assert read_cloud(back[1].outputs["cloud"].path) is not None
    assert not cat.rows("SELECT 1 FROM artifacts WHERE artifact_id = ? AND collected_at IS NOT NULL",
                        [back[1].outputs["cloud"].artifact_id])


def test_gc_keeps_only_results_of_old_surveys_when_asked(tmp_path, cloud_file):
    store = tmp_path / "store"
    _, old = _survey(store, cloud_file, survey="s_old", date=dt.date.today() - dt.timedelta(days=400))
    _, recent = _survey(store, write_las(tmp_path / "other.laz", plane_cloud(n=12_000, seed=1)), survey="s_new")
    _, shared = _survey(store, cloud_file, survey="s_new2")  # reuses the old survey's artifacts from the cache
    assert all(r.cached for r in shared)
    collect(Store(store), GcPolicy(intermediates_days=90))
    assert all(_folder(r).exists() for r in recent + old)  # still used by s_new2
    _, shared = _survey(store, write_las(tmp_path / "third.laz", plane_cloud(n=16_000, seed=2)), survey="s_new2")
    collect(Store(store), GcPolicy(intermediates_days=90))
    assert not _folder(old[0]).exists() and not _folder(old[1]).exists() and _folder(old[2]).exists()
    assert all(_folder(r).exists() for r in recent + shared)
    cat = Catalog(store / "catalog.duckdb")
    assert {r["survey_id"] for r in cat.rows("SELECT survey_id FROM potholes")} == {"s_old", "s_new", "s_new2"}


def test_gc_refuses_while_a_flow_runs(tmp_path, cloud_file, cli):
    store = tmp_path / "store"
    _survey(store, cloud_file)
    with Session.open(store, survey_id="s1", flow="potholes"):
        with pytest.raises(StoreBusy):
            collect(Store(store))
        rc, _, err = cli("--store", store, "gc")
        assert rc == 1 and err.strip().startswith("error: store") and len(err.strip().splitlines()) == 1
    rc, out, _ = cli("--store", store, "gc", "--dry-run")
    assert rc == 0 and out.startswith("gc: would free")
