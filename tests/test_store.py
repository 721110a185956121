"""The platform end to end: runner caching, provenance rows, atomicity, concurrency, recordings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import pytest
from conftest import ROOT, plane_cloud

from stages.potholes import pointcloud_import
from storage.atomic import sha256_file
from storage.catalog import MIGRATIONS, SCHEMA_VERSION, Catalog
from storage.pointcloud import read_cloud, write_las
from storage.recording import entity_summary
from storage.runner import Session
from storage.stage import Stage, StageError, StageIO
from storage.store import Store


@dataclass(frozen=True)
class DecimateParams:
    every: int = 2


def decimate(io: StageIO, params: DecimateParams) -> None:
    cloud = read_cloud(io.input("cloud"))
    write_las(io.output("cloud", "decimated.laz"), cloud.subset(slice(None, None, params.every)))
    io.metric("n_points", len(cloud) // params.every)


DECIMATE = Stage(name="decimate", fn=decimate, params=DecimateParams, inputs=("cloud",), outputs=("cloud",))


def _chain(store, src, import_params=None, every=2):
    with Session.open(store, survey_id="s1", survey_meta={"route_id": "r9", "survey_date": "2026-11-01"}) as s:
        a = s.run(pointcloud_import.STAGE, import_params or pointcloud_import.ImportParams(), {"source": src})
        b = s.run(DECIMATE, DecimateParams(every=every), {"cloud": a.outputs["cloud"]})
    return s, a, b


def test_run_records_provenance_and_rerun_is_cache_hit(tmp_path, cloud_file):
    store = tmp_path / "store"
    s1, a1, b1 = _chain(store, cloud_file)
    assert (a1.status, b1.status) == ("ok", "ok")
    art = a1.outputs["cloud"]
    assert art.artifact_id == sha256_file(art.path)
    assert len(read_cloud(art.path)) == 20_000
    assert "confidence" in read_cloud(art.path).extra

    s2, a2, b2 = _chain(store, cloud_file)
    assert (a2.status, b2.status) == ("cached", "cached")
    assert b2.outputs["cloud"].artifact_id == b1.outputs["cloud"].artifact_id

    cat = Catalog(store / "catalog.duckdb")
    runs = cat.rows("SELECT stage, status, cached_from, params_hash, code_version, library_versions, host "
                    "FROM runs ORDER BY started_at")
    assert [(r["stage"], r["status"]) for r in runs] == [
        ("pointcloud_import", "ok"), ("decimate", "ok"), ("pointcloud_import", "cached"), ("decimate", "cached")]
    assert runs[2]["cached_from"] == a1.run_id
    assert "numpy" in json.loads(runs[0]["library_versions"])
    lineage = cat.rows("SELECT input_artifact_id FROM lineage WHERE artifact_id = ?",
                       [b1.outputs["cloud"].artifact_id])
    assert [r["input_artifact_id"] for r in lineage] == [art.artifact_id]
    survey = cat.rows("SELECT route_id, survey_date FROM surveys WHERE survey_id='s1'")[0]
    assert survey["route_id"] == "r9" and str(survey["survey_date"]) == "2026-11-01"


def test_param_change_reruns_only_that_stage_and_downstream(tmp_path, cloud_file):
    store = tmp_path / "store"
    _chain(store, cloud_file)
    _, a, b = _chain(store, cloud_file, every=4)
    assert (a.status, b.status) == ("cached", "ok")
    assert b.metrics["n_points"] == 5000
    _, a, b = _chain(store, cloud_file, import_params=pointcloud_import.ImportParams(units="m"), every=4)
    assert (a.status, b.status) == ("ok", "ok")  # a different upstream artifact invalidates downstream


def test_failed_stage_leaves_nothing_visible(tmp_path, cloud_file):
    def explode(io, params):
        io.output("cloud", "half.laz").write_bytes(b"LASF partial")
        raise ValueError("disk on fire")

    stage = Stage(name="explode", fn=explode, params=DecimateParams, inputs=("cloud",), outputs=("cloud",))
    store = tmp_path / "store"
    with pytest.raises(StageError, match="explode: disk on fire"):
        with Session.open(store, survey_id="s1") as s:
            s.run(stage, DecimateParams(), {"cloud": cloud_file})
    assert not list((store / "surveys" / "s1").rglob("half.laz"))
    cat = Catalog(store / "catalog.duckdb")
    assert cat.rows("SELECT status FROM runs") == [{"status": "failed"}]
    assert cat.rows("SELECT status FROM flow_runs") == [{"status": "failed"}]
    assert cat.rows("SELECT count(*) AS n FROM artifacts WHERE NOT external") == [{"n": 0}]


def test_an_interrupt_that_native_code_turned_into_its_own_error_ends_the_run_killed(tmp_path, cloud_file):
    def import_interrupted(io, params):
        try:
            raise KeyboardInterrupt  # Ctrl-C while a pybind11 module initialises...
        except KeyboardInterrupt as exc:
            raise ImportError("initialization failed") from exc  # ...which pybind11 reports as this

    stage = Stage(name="importing", fn=import_interrupted, params=DecimateParams, inputs=("cloud",), outputs=("cloud",))
    store = tmp_path / "store"
    with pytest.raises(KeyboardInterrupt):
        with Session.open(store, survey_id="s1") as s:
            s.run(stage, DecimateParams(), {"cloud": cloud_file})
    cat = Catalog(store / "catalog.duckdb")
    assert cat.rows("SELECT status FROM runs") == [{"status": "killed"}]
    assert cat.rows("SELECT status FROM flow_runs") == [{"status": "killed"}]
    with pytest.raises(KeyboardInterrupt):
        with Session.open(None, survey_id="s1") as s:
            s.run(stage, DecimateParams(), {"cloud": cloud_file})


SLOW_STAGE_SCRIPT = textwrap.dedent("""
    import sys, time
    from dataclasses import dataclass
    from storage.runner import Session
    from storage.stage import Stage
    @dataclass(frozen=True)
    class P:
        seconds: float = 0.0
    def slow(io, p):
        out = io.output("blob", "blob.bin")
        out.write_bytes(b"x" * 1000)
        print("started", flush=True)
        time.sleep(p.seconds)
    STAGE = Stage(name="slow", fn=slow, params=P, inputs=(), outputs=("blob",))
    with Session.open(sys.argv[1], survey_id="s1") as s:
        print(s.run(STAGE, P(seconds=float(sys.argv[2])), {}).status, flush=True)
""")


def test_killed_run_leaves_no_partial_artifact_and_rerun_finishes(tmp_path):
    store = tmp_path / "store"
    script = tmp_path / "slow_stage.py"
    script.write_text(SLOW_STAGE_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(script), str(store), "60"], stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline().strip() == "started"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    visible = [p for p in (store / "surveys").rglob("*") if not any(part.startswith(".") for part in p.parts)]
    assert not [p for p in visible if p.name == "blob.bin"]
    done = subprocess.run([sys.executable, str(script), str(store), "0"], capture_output=True, text=True, env=env)
    assert done.stdout.split()[-1] == "ok", done.stderr
    cat = Catalog(store / "catalog.duckdb")
    assert sorted(r["status"] for r in cat.rows("SELECT status FROM runs")) == ["killed", "ok"]


def test_two_writers_at_once_both_land(tmp_path):
    store = tmp_path / "store"
    files = []
    for i in range(2):
        files.append(write_las(tmp_path / f"c{i}.laz", plane_cloud(5000, seed=i)))
    Store(store)  # create the catalog first so both writers migrate nothing
    procs = [subprocess.Popen([sys.executable, "-m", "flows.cli", "--store", str(store), "import", str(f),
                               "--survey", f"s{i}"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for i, f in enumerate(files)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    cat = Catalog(store / "catalog.duckdb")
    assert cat.rows("SELECT count(*) AS n FROM runs WHERE status='ok'") == [{"n": 2}]
    assert cat.rows("SELECT count(*) AS n FROM flow_runs WHERE status='ok'") == [{"n": 2}]


def test_recording_reads_back_with_logged_cloud(tmp_path, cloud_file):
    store = tmp_path / "store"
    s, a, _ = _chain(store, cloud_file)
    assert s.recording_path.exists() and s.recording_path.suffix == ".rrd"
    summary = entity_summary(s.recording_path)
    assert summary["/world/s1/cloud/imported"]["positions"] == 20_000
    assert summary["/world/s1/log"]["text"] >= 2  # one line per stage
    cat = Catalog(store / "catalog.duckdb")
    rec = cat.rows("SELECT recording_path FROM flow_runs")[0]["recording_path"]
    assert (store / rec) == s.recording_path


def test_old_catalog_is_migrated(tmp_path):
    path = tmp_path / "catalog.duckdb"
    con = duckdb.connect(str(path))
    con.execute("CREATE TABLE schema_version (version INTEGER, applied_at TIMESTAMP)")
    for stmt in MIGRATIONS[0]:
        con.execute(stmt)
    con.execute("INSERT INTO schema_version VALUES (1, current_timestamp)")
    con.execute("INSERT INTO surveys (survey_id, route_id) VALUES ('old', 'r1')")
    con.close()
    cat = Catalog(path)
    assert cat.schema_version() == SCHEMA_VERSION
    assert cat.rows("SELECT route_id FROM surveys") == [{"route_id": "r1"}]
    assert cat.rows("SELECT count(*) AS n FROM pothole_growth") == [{"n": 0}]
    assert cat.rows("SELECT resolution_m, depth_spread_m FROM pothole_history") == []  # the newest columns, through the old view


def test_a_depth_change_within_the_grids_spread_is_no_growth(tmp_path):
    """Four tracks from one survey to the next: the same 5 mm deeper with a 1 mm spread (grown), with 8 and
    14 mm spreads (the grid's: same), and 5 mm shallower with a 1 mm spread (shrunk)."""
    cat = Catalog(tmp_path / "catalog.duckdb")
    with cat.write() as con:
        for sid, date in (("a", "2026-09-01"), ("b", "2026-10-01")):
            con.execute("INSERT INTO surveys (survey_id, route_id, survey_date) VALUES (?, 'r1', ?)", [sid, date])
        for k, (before, after, spread) in enumerate(((0.050, 0.055, 0.001), (0.050, 0.055, 0.008),
                                                      (0.050, 0.055, 0.014), (0.050, 0.045, 0.001))):
            for sid, depth in (("a", before), ("b", after)):
                con.execute("INSERT INTO potholes (survey_id, pothole_id, x, y, z, max_depth_m, area_m2, depth_spread_m)"
                            " VALUES (?, ?, ?, 0, 0, ?, 0.1, ?)", [sid, f"P{k}", float(k), depth, spread])
                con.execute("INSERT INTO pothole_tracks (track_id, survey_id, pothole_id) VALUES (?, ?, ?)",
                            [f"T{k}", sid, f"P{k}"])
    cols, rows = cat.pothole_change("a", "b")
    status = {r[cols.index("track_id")]: r[cols.index("status")] for r in rows}
    assert status == {"T0": "grown", "T1": "same", "T2": "same", "T3": "shrunk"}


def test_sql_cli_and_external_readers(tmp_path, cloud_file, cli):
    store = tmp_path / "store"
    _chain(store, cloud_file)
    rc, out, _ = cli("--store", store, "sql", "SELECT stage, status FROM runs ORDER BY started_at", "--csv", check=True)
    assert out.splitlines() == ["stage,status", "pointcloud_import,ok", "decimate,ok"]
    rc, out, _ = cli("--store", store, "sql", "SELECT count(*) AS n FROM artifacts", "--json", check=True)
    assert json.loads(out) == [{"n": 3}]
    rc, out, _ = cli("--store", store, "sql", "SELECT ST_AsText(ST_Point(1.5, 2)) AS g", check=True)
    assert "POINT (1.5 2)" in out
    con = duckdb.connect(str(store / "catalog.duckdb"), read_only=True)
    assert con.execute("SELECT count(*) FROM runs").fetchone()[0] == 2
    con.close()
    rc, out, _ = cli("--store", store, "lineage", _chain(store, cloud_file)[2].outputs["cloud"].artifact_id[:12],
                     check=True)
    assert "stage=decimate" in out and "stage=pointcloud_import" in out and "source file" in out


@pytest.mark.parametrize("case", ["missing", "garbage", "empty_file", "unknown_format", "all_nan", "directory"])
def test_bad_input_gives_one_line_error_and_nothing_stored(tmp_path, cli, case):
    store = tmp_path / "store"
    path = tmp_path / {"unknown_format": "cloud.xyzzy", "directory": "adir", "all_nan": "nan.ply"}.get(case, "cloud.laz")
    if case == "garbage":
        path.write_bytes(b"this is not a point cloud" * 10)
    elif case == "empty_file":
        path.write_bytes(b"")
    elif case == "unknown_format":
        path.write_text("1 2 3\n")
    elif case == "all_nan":
        path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                        "property float z\nend_header\n" + "nan nan nan\n" * 3)
    elif case == "directory":
        path.mkdir()
    rc, out, err = cli("--store", store, "import", path)
    assert rc == 1
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    if (store / "catalog.duckdb").exists():
        cat = Catalog(store / "catalog.duckdb")
        assert cat.rows("SELECT count(*) AS n FROM artifacts WHERE NOT external") == [{"n": 0}]


def test_a_cloud_wider_than_int32_at_a_tenth_of_a_millimetre_is_written_and_read_back(tmp_path):
    """An SfM sparse cloud once held a point 10^6 units out (near-parallel rays): LAS at 0.1 mm overflowed."""
    cloud = plane_cloud(1000)
    cloud.xyz[0] = [3.0e6, -2.0e5, 1.0e6]
    back = read_cloud(write_las(tmp_path / "wide.las", cloud))
    assert np.abs(back.xyz - cloud.xyz).max() < 1e-2
    near = read_cloud(write_las(tmp_path / "near.las", plane_cloud(1000)))
    assert np.abs(near.xyz - plane_cloud(1000).xyz).max() < 1e-7  # an ordinary cloud keeps its fine scale


def test_units_detected_and_converted(tmp_path, cli):
    mm = write_las(tmp_path / "mm.laz", plane_cloud(20_000, scale=1000.0))
    store = tmp_path / "store"
    rc, out, _ = cli("--store", store, "import", mm, check=True)
    assert "units mm from point_spacing" in out
    art = Catalog(store / "catalog.duckdb").rows("SELECT path FROM artifacts WHERE NOT external")[0]["path"]
    cloud = read_cloud(store / art)
    assert cloud.meta["input_units"] == "mm" and np.ptp(cloud.xyz[:, 0]) == pytest.approx(20.0, rel=0.01)
    rc, out, err = cli("--store", store, "import", mm, "--units", "m", check=True)
    assert "looks like millimetres" in err


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_import_open3d_formats(tmp_path, suffix):
    from storage.pointcloud import write_cloud

    src = write_cloud(tmp_path / f"c{suffix}", plane_cloud(3000))
    with Session.open(None, survey_id="x") as s:
        res = s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": src})
    # the ephemeral workspace is gone after close, but the result was checked before
    assert res.metrics["n_points"] == 3000 and res.metrics["units_assumed"] == "m"


def test_stage_module_cli(tmp_path, cloud_file):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "stages.potholes.pointcloud_import", "--source", str(cloud_file), "--out",
                           str(out), "-p", "nan_policy=refuse"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert len(read_cloud(out / "cloud.laz")) == 20_000
    proc = subprocess.run([sys.executable, "-m", "stages.potholes.pointcloud_import", "--source", str(cloud_file), "--out",
                           str(out), "-p", "bogus=1"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1 and "unknown parameter(s) bogus" in proc.stderr


def test_catalog_lock_serialises_writers(tmp_path):
    cat = Catalog(tmp_path / "c.duckdb", timeout_s=0.3)
    with cat.write():
        t0 = time.monotonic()
        other = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
            from storage.catalog import Catalog, CatalogBusy
            try:
                Catalog({str(tmp_path / 'c.duckdb')!r}, timeout_s=0.3)
            except CatalogBusy:
                print("busy")
        """)], cwd=ROOT, capture_output=True, text=True)
    assert other.stdout.strip() == "busy" and time.monotonic() - t0 >= 0.3
    assert Path(tmp_path / "c.duckdb").exists()


def test_recorder_subsamples_huge_clouds_and_says_so(tmp_path):
    from storage.recording import RerunRecorder

    rec = RerunRecorder(tmp_path / "r.rrd", "rid", "world/s", max_points=1000)
    rec.points("cloud/big", np.random.default_rng(0).random((5500, 3)), colors=np.zeros((5500, 3), np.uint8))
    rec.points("/signs/000001/points", np.zeros((10, 3)))
    rec.close()
    summary = entity_summary(tmp_path / "r.rrd")
    assert summary["/world/s/cloud/big"]["positions"] == 917  # every 6th of 5500
    assert summary["/world/s/cloud/big"]["colors"] == 917
    assert summary["/world/s/cloud/big/note"]["text"] == 1
    assert summary["/signs/000001/points"]["positions"] == 10
