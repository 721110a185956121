"""Faults a nightly service meets: kills at points, a full disk, a reader holding the catalog, bad and
truncated inputs of each format, bad drive.json values. Each ends in one line on stderr, a
non-zero exit and a store that a rerun completes with the result of a clean run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import duckdb
import numpy as np
import pytest
from conftest import ROOT, plane_cloud
from potholes_fixture import road_patch

from stages.potholes import pointcloud_import
from storage.catalog import Catalog
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import StageError, run_plain

ENV = {k: v for k, v in os.environ.items() if k != "ROADHEALTH_STORE"}


def _cli(*args, env=None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flows.cli", *map(str, args)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**ENV, **(env or {})}, **kw)


def _run(*args, env=None) -> tuple[int, str, str]:
    proc = _cli(*args, env=env)
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def _one_error(err: str) -> str:
    """The single `error:` line of a failed command; no trace."""
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


def _rows(store: Path, sql: str) -> list[dict]:
    return Catalog(store / "catalog.duckdb", read_only=True).rows(sql)


def _potholes(store: Path, survey: str) -> list[tuple]:
    return [tuple(round(v, 4) if isinstance(v, float) else v for v in r.values()) for r in _rows(
        store, f"SELECT pothole_id, x, y, max_depth_m, area_m2 FROM potholes WHERE survey_id = '{survey}' "
               "ORDER BY pothole_id")]


def _all_closed(store: Path) -> None:
    assert _rows(store, "SELECT flow_run_id FROM flow_runs WHERE status = 'running'") == []
    assert _rows(store, "SELECT run_id FROM runs WHERE status = 'running'") == []


def _wait_for(predicate, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _n_runs(store: Path) -> int:
    if not (store / "catalog.duckdb").exists():
        return 0
    try:
        return _rows(store, "SELECT count(*) AS n FROM runs")[0]["n"]
    except Exception:  # the catalog is being created
        return 0


@pytest.fixture(scope="module")
def road(tmp_path_factory) -> Path:
    xyz, _ = road_patch(n=40_000, seed=1)
    return write_las(tmp_path_factory.mktemp("road") / "road.laz", Cloud(xyz, meta={"units": "m"}))


@pytest.fixture(scope="module")
def clean(road, tmp_path_factory) -> list[tuple]:
    """The potholes of a run nothing went wrong in."""
    store = tmp_path_factory.mktemp("clean") / "store"
    rc, _, err = _run("potholes", road, "--store", store, "--survey", "road", "--out", store.parent / "out")
    assert rc == 0, err
    found = _potholes(store, "road")
    assert found
    return found


@pytest.mark.parametrize("after_runs", [3])
def test_kill_9_at_a_point_then_the_rerun_closes_the_dead_run_and_matches(tmp_path, road, clean, after_runs):
    store = tmp_path / "store"
    args = ("potholes", road, "--store", store, "--survey", "road", "--out", tmp_path / "out")
    proc = _cli(*args)
    _wait_for(lambda: _n_runs(store) >= after_runs)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert _rows(store, "SELECT status FROM flow_runs") == [{"status": "running"}]
    rc, _, err = _run(*args)
    assert rc == 0, err
    flows = _rows(store, "SELECT status, error FROM flow_runs ORDER BY started_at")
    assert [f["status"] for f in flows] == ["killed", "ok"] and "died" in flows[0]["error"]
    _all_closed(store)
    assert _potholes(store, "road") == clean


def test_sigterm_ends_the_runs_killed_in_one_line_and_the_rerun_matches(tmp_path, road, clean):
    store = tmp_path / "store"
    args = ("potholes", road, "--store", store, "--survey", "road", "--out", tmp_path / "out")
    proc = _cli(*args)
    _wait_for(lambda: _n_runs(store) >= 3)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "terminated by SIGTERM" in _one_error(err)
    flows = _rows(store, "SELECT status, error FROM flow_runs")
    assert len(flows) == 1 and flows[0]["status"] == "killed" and "SIGTERM" in flows[0]["error"]
    assert {r["status"] for r in _rows(store, "SELECT status FROM runs")} <= {"ok", "killed"}
    _all_closed(store)
    assert not list(store.rglob("*.part"))  # no stage folder or recording left half-written
    rc, _, err = _run(*args)
    assert rc == 0, err
    assert _potholes(store, "road") == clean


def test_ctrl_c_without_a_store_exits_130_and_leaves_no_workspace(tmp_path, road):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    # as from a terminal: a background job of a script starts with SIGINT ignored, and Python keeps that
    proc = _cli("potholes", road, "--out", tmp_path / "out", env={"TMPDIR": str(tmp)},
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_for(lambda: list(tmp.glob(f"roadhealth-{proc.pid}-*/02-*")))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in _one_error(err), err
    assert list(tmp.iterdir()) == []


def test_a_run_killed_without_a_store_leaves_no_workspace(tmp_path, road):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {"TMPDIR": str(tmp)}
    proc = _cli("potholes", road, "--out", tmp_path / "out", env=env)
    _wait_for(lambda: list(tmp.glob(f"roadhealth-{proc.pid}-*/02-*")))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(tmp.glob(f"roadhealth-{proc.pid}-*"))
    tiny = write_las(tmp_path / "tiny.laz", plane_cloud(50))
    rc, _, err = _run("potholes", tiny, "--out", tmp_path / "out2", env=env)
    assert rc == 1 and "only 50 usable points" in _one_error(err)
    assert list(tmp.glob("roadhealth-*")) == []  # the dead one swept, its own removed on the error


def _unshare_works() -> bool:
    return shutil.which("unshare") is not None and subprocess.run(
        ["unshare", "-rm", "true"], capture_output=True).returncode == 0


needs_unshare = pytest.mark.skipif(not _unshare_works(), reason="needs unprivileged mount namespaces (unshare -rm)")


@needs_unshare
def test_full_disk_fails_the_run_in_one_line_and_the_store_reruns(tmp_path, road, clean):
    mnt, copy = tmp_path / "mnt", tmp_path / "store"
    mnt.mkdir()
    script = textwrap.dedent(f"""
        mount -t tmpfs -o size=8m tmpfs {mnt}
        {sys.executable} -m flows.cli potholes {road} --store {mnt}/store --survey road --out {tmp_path}/o \
            2> {tmp_path}/stderr
        echo $? > {tmp_path}/rc
        cp -a {mnt}/store {copy}
    """)
    subprocess.run(["unshare", "-rm", "sh", "-c", script], cwd=ROOT, env=ENV, check=True, timeout=600)
    assert (tmp_path / "rc").read_text().strip() == "1"
    assert "No space left on device" in _one_error((tmp_path / "stderr").read_text())
    flows = _rows(copy, "SELECT status, error FROM flow_runs")
    assert len(flows) == 1 and flows[0]["status"] == "failed" and "No space left" in flows[0]["error"]
    _all_closed(copy)
    rc, _, err = _run("potholes", road, "--store", copy, "--survey", "road", "--out", tmp_path / "out")
    assert rc == 0, err
    assert _potholes(copy, "road") == clean


HOLD_READER = textwrap.dedent("""
    import sys, time, duckdb
    con = duckdb.connect(sys.argv[1], read_only=True)
    print(con.execute("SELECT count(*) FROM runs").fetchone()[0], flush=True)
    time.sleep(float(sys.argv[2]))
""")


def _reader(store: Path, seconds: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD_READER, str(store / "catalog.duckdb"), str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()
    return proc


def test_a_reader_holding_the_catalog_delays_writers_and_then_fails_them_cleanly(tmp_path, road, clean):
    store = tmp_path / "store"
    small = write_las(tmp_path / "small.laz", plane_cloud(3000))
    rc, _, err = _run("import", small, "--store", store, "--survey", "small")
    assert rc == 0, err
    reader = _reader(store, 2.0)  # shorter than the writers' wait: the writer just waits
    rc, _, err = _run("import", road, "--store", store, "--survey", "r2")
    reader.wait()
    assert rc == 0, err

    args = ("potholes", road, "--store", store, "--survey", "road", "--out", tmp_path / "out")
    proc = _cli(*args, env={"ROADHEALTH_CATALOG_TIMEOUT_S": "1"})
    _wait_for(lambda: _n_runs(store) >= 4)
    reader = _reader(store, 600.0)  # longer than the writer's wait
    _, err = proc.communicate(timeout=600)
    reader.kill()
    reader.wait()
    assert proc.returncode == 1 and "held open by another process" in _one_error(err)
    rc, _, err = _run(*args)
    assert rc == 0, err
    statuses = [r["status"] for r in _rows(store, "SELECT status FROM flow_runs ORDER BY started_at")]
    assert statuses == ["ok", "ok", "killed", "ok"]
    _all_closed(store)
    assert _potholes(store, "road") == clean

    snap = _run("snapshot", tmp_path / "copy.duckdb", "--store", store)
    assert snap[0] == 0, snap[2]
    held = duckdb.connect(str(tmp_path / "copy.duckdb"), read_only=True)  # held across a write below
    rc, _, err = _run("import", small, "--store", store, "--survey", "small2")
    assert rc == 0, err
    assert held.execute("SELECT count(*) FROM flow_runs").fetchone()[0] == 4
    held.close()


@needs_unshare
def test_a_store_on_a_read_only_disk_answers_queries(tmp_path):
    store = tmp_path / "store"
    rc, _, err = _run("import", write_las(tmp_path / "c.laz", plane_cloud(3000)), "--store", store, "--survey", "c")
    assert rc == 0, err
    (store / "catalog.duckdb.lock").unlink()
    script = (f"mount --bind -o ro {store} {store} && mount -o remount,bind,ro {store} && "
              f"{sys.executable} -m flows.cli sql 'SELECT status FROM flow_runs' --csv --store {store} && "
              f"{sys.executable} -m flows.cli snapshot {tmp_path}/copy.duckdb --store {store}")
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[:2] == ["status", "ok"]
    assert duckdb.connect(str(tmp_path / "copy.duckdb"), read_only=True).execute(
        "SELECT count(*) FROM runs").fetchone()[0] == 1


def _cloud_drive(inbox: Path, name: str, meta: dict, cloud: Path | None) -> None:
    folder = inbox / name
    folder.mkdir(parents=True)
    if cloud is not None:
        shutil.copyfile(cloud, folder / "road.laz")
    (folder / "drive.json").write_text(json.dumps(meta))


INJECT = textwrap.dedent("""
    import sys
    from stages.potholes import pointcloud_import
    from flows.cli import main

    real = pointcloud_import.STAGE.fn

    def buggy(io, params):
        if "/bug/" in str(io.input("source")):
            raise TypeError("unsupported operand type(s) for +: 'int' and 'str'")
        return real(io, params)

    object.__setattr__(pointcloud_import.STAGE, "fn", buggy)
    sys.exit(main(sys.argv[1:]))
""")


def test_nightly_records_each_bad_drive_on_its_flow_run_and_goes_on(tmp_path, road, clean):
    inbox, store = tmp_path / "inbox", tmp_path / "store"
    _cloud_drive(inbox, "baddate", {"survey_id": "d1", "survey_date": "2026-02-00", "cloud": "road.laz"}, road)
    _cloud_drive(inbox, "badcloud", {"survey_id": "d2", "cloud": 123}, road)
    _cloud_drive(inbox, "badid", {"survey_id": 20260201, "cloud": "road.laz"}, road)
    _cloud_drive(inbox, "bug", {"survey_id": "bug", "cloud": "road.laz"}, road)
    _cloud_drive(inbox, "good", {"survey_id": "good", "cloud": "road.laz"}, road)
    proc = subprocess.run([sys.executable, "-c", INJECT, "--store", str(store), "nightly", str(inbox)], cwd=ROOT,
                          env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    failed = dict(line.removeprefix("FAILED ").split(": ", 1) for line in proc.stderr.splitlines()
                  if line.startswith("FAILED "))
    assert set(failed) == {"baddate", "badcloud", "badid", "bug"}
    assert "survey_date must be a date YYYY-MM-DD, got '2026-02-00'" in failed["baddate"]
    assert "cloud must be a string, got 123" in failed["badcloud"]
    assert "survey_id must be a string, got 20260201" in failed["badid"]
    assert failed["bug"].startswith("TypeError: unsupported operand")
    assert "ok     good" in proc.stdout
    flows = _rows(store, "SELECT survey_id, status, error FROM flow_runs WHERE flow = 'nightly'")
    assert sorted((f["survey_id"] or "", f["status"]) for f in flows) == [
        ("", "failed"), ("", "failed"), ("", "failed"), ("bug", "failed"), ("good", "ok")]
    errors = " | ".join(f["error"] or "" for f in flows)
    assert all(key in errors for key in ("survey_date must", "cloud must", "survey_id must", "TypeError"))
    assert _potholes(store, "good") == clean

    for name in ("baddate", "badcloud", "badid"):
        shutil.rmtree(inbox / name)
    rc, out, err = _run("--store", store, "nightly", inbox)
    assert rc == 0, err
    assert "ok     bug" in out and "ok     good" in out
    assert _potholes(store, "bug") == clean
    _all_closed(store)


def _truncated(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """One damaged file of each format, with what the refusal says."""
    cloud = plane_cloud(4000)
    las = write_las(tmp_path / "whole.las", cloud)
    laz = write_las(tmp_path / "whole.laz", cloud)
    ply, pcd = tmp_path / "whole.ply", tmp_path / "whole.pcd"  # written here: open3d stays out of this process
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 4000\nproperty double x\n"
                    b"property double y\nproperty double z\nend_header\n" + cloud.xyz.astype("<f8").tobytes())
    pcd.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 4000\nHEIGHT 1\n"
                   "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4000\nDATA ascii\n"
                   + "".join(f"{x:.4f} {y:.4f} {z:.4f}\n" for x, y, z in cloud.xyz))
    import laspy

    header = laspy.open(las).header
    out = {}
    cut_at = {las: header.offset_to_point_data + 1000 * header.point_format.size}  # on a record boundary
    for src, message in ((las, "truncated: the header promises 4000 points, the file holds 1000"),
                         (laz, "not a readable LAS/LAZ file (truncated?)"),
                         (ply, "truncated: the header promises 4000 points, the file holds"),
                         (pcd, "truncated: the header promises 4000 points, the file holds")):
        data = src.read_bytes()
        cut = tmp_path / f"cut{src.suffix}"
        cut.write_bytes(data[: cut_at.get(src, len(data) * 6 // 10)])
        out[src.suffix] = (cut, message)
    (tmp_path / "empty.laz").write_bytes(b"")
    out["empty"] = (tmp_path / "empty.laz", "file is empty")
    (tmp_path / "junk.las").write_bytes(b"LASF" + bytes(range(256)) * 4)
    out["junk"] = (tmp_path / "junk.las", "not a readable LAS/LAZ file")
    return out


def test_truncated_and_corrupt_inputs_of_every_format_are_refused(tmp_path, capsys):
    from flows.cli import main

    store = tmp_path / "store"
    cases = _truncated(tmp_path)
    for name, (path, message) in cases.items():
        assert main(["--store", str(store), "import", str(path), "--survey", "s"]) == 1, name
        assert message in _one_error(capsys.readouterr().err), name
    flows = _rows(store, "SELECT status, error FROM flow_runs")
    assert len(flows) == len(cases) and all(f["status"] == "failed" for f in flows)
    assert _rows(store, "SELECT count(*) AS n FROM artifacts WHERE NOT external") == [{"n": 0}]
    assert main(["--store", str(store), "import", str(tmp_path / "whole.las"), "--survey", "s"]) == 0
    _all_closed(store)


def test_a_survey_id_taken_by_another_source_is_refused_unless_named(tmp_path, capsys):
    from flows.cli import main

    store = str(tmp_path / "store")
    a, b = tmp_path / "a" / "cloud.laz", tmp_path / "b" / "cloud.laz"
    for i, path in enumerate((a, b)):
        path.parent.mkdir()
        write_las(path, plane_cloud(3000, seed=i))
    assert main(["--store", store, "import", str(a)]) == 0
    assert main(["--store", store, "import", str(a)]) == 0  # the same file again is the same survey
    capsys.readouterr()
    assert main(["--store", store, "import", str(b)]) == 1
    assert "survey 'adhoc' already holds another source" in _one_error(capsys.readouterr().err)
    assert main(["--store", store, "import", str(a), "--survey", "cloud"]) == 0
    capsys.readouterr()
    assert main(["--store", store, "potholes", str(b), "--out", str(tmp_path / "o")]) == 1  # its id: the file name
    assert "survey 'cloud' already holds another source" in _one_error(capsys.readouterr().err)
    assert main(["--store", store, "import", str(b), "--survey", "adhoc"]) == 0
    assert main(["--store", store, "import", str(a), "--replace"]) == 0
    rows = _rows(Path(store), "SELECT source_path FROM surveys WHERE survey_id = 'adhoc'")
    assert rows == [{"source_path": str(a)}]
    refused = _rows(Path(store), "SELECT status, error FROM flow_runs WHERE error LIKE '%already holds%'")
    assert len(refused) == 2 and all(r["status"] == "failed" for r in refused)


def test_empty_sql_and_a_folder_as_a_cloud_are_one_line_errors(tmp_path, capsys):
    from flows.cli import main

    store = tmp_path / "store"
    assert main(["--store", str(store), "import", str(write_las(tmp_path / "c.laz", plane_cloud(3000)))]) == 0
    capsys.readouterr()
    for query in ("", "  ", " ; "):
        assert main(["--store", str(store), "sql", query]) == 1
        assert "empty query" in _one_error(capsys.readouterr().err)
    folder = tmp_path / "big.laz"
    folder.mkdir()
    (folder / "part.bin").write_bytes(b"x" * 1000)
    for args in (["import", str(folder)], ["potholes", str(folder), "--out", str(tmp_path / "o")]):
        assert main(["--store", str(store), *args]) == 1
        assert str(folder) in _one_error(capsys.readouterr().err)
    assert _rows(store, "SELECT count(*) AS n FROM artifacts WHERE path LIKE '%big.laz%'") == [{"n": 0}]


def _import_units(tmp_path, xyz, units="auto"):
    n = len(list(tmp_path.iterdir()))
    src = write_las(tmp_path / f"in{n}.laz", Cloud(xyz))
    io = run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(units=units), {"source": src},
                   tmp_path / f"out{n}")
    metric = read_cloud(io.outputs["cloud"]).xyz
    return io.metrics["units_assumed"], metric[np.lexsort(metric.T[::-1])]  # import keeps a canonical order


def test_a_length_column_comes_into_metres_with_the_coordinates(tmp_path):
    """A dense cloud's `footprint` (meta `length_columns`) written in millimetres is imported in metres, as its
    points are, on the whole-cloud path and the chunked one; other columns are left as they are."""
    xyz = plane_cloud(20_000).xyz * 1000
    foot = np.linspace(20.0, 200.0, len(xyz)).astype(np.float32)
    views = np.full(len(xyz), 3, np.uint8)
    src = write_las(tmp_path / "mm.laz", Cloud(xyz, extra={"footprint": foot, "views_agreeing": views},
                                                meta={"length_columns": ["footprint"]}))
    io = run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(units="mm"), {"source": src}, tmp_path / "o")
    metric = read_cloud(io.outputs["cloud"])
    assert np.allclose(np.sort(metric.extra["footprint"]), np.sort(foot) / 1000, rtol=1e-6)
    assert np.all(metric.extra["views_agreeing"] == 3) and np.ptp(metric.xyz[:, 0]) < 100  # metres, not mm
    from stages.potholes import chunk_split

    io = run_plain(chunk_split.STAGE, chunk_split.ChunkParams(units="mm"), {"source": src},
                   tmp_path / "c")
    pieces = [read_cloud(a) for a in io.outputs.values() if str(a).endswith(".laz")]
    assert pieces and all(np.all(c.extra["footprint"] < 0.21) and np.all(c.extra["footprint"] > 0.019)
                          for c in pieces)


def test_units_m_cm_mm_are_told_apart_and_an_ambiguous_foot_cloud_asks_for_units(tmp_path):
    xyz = plane_cloud(20_000).xyz
    xyz = xyz[np.lexsort(xyz.T[::-1])]
    for unit, factor in (("m", 1.0), ("cm", 100.0), ("mm", 1000.0)):
        found, metric = _import_units(tmp_path, xyz * factor)
        assert found == unit and np.allclose(metric, xyz, atol=1e-3)
    with pytest.raises(StageError, match=r"cannot tell the unit .*as m: .*as ft: .*pass --units") as err:
        _import_units(tmp_path, xyz / 0.3048)
    assert "\n" not in str(err.value)
    found, metric = _import_units(tmp_path, xyz / 0.3048, units="ft")
    assert found == "ft" and np.allclose(metric, xyz, atol=1e-3)


def _frames_drive(folder: Path, seed: int) -> Path:
    """A camera drive of a few small frames (no drive.json: its id is the folder's name)."""
    import cv2

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:04d}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    return folder


def test_another_camera_drive_under_a_taken_survey_id_is_refused(tmp_path, capsys):
    from flows.cli import main

    store = str(tmp_path / "store")
    a, b = _frames_drive(tmp_path / "a" / "drive", 0), _frames_drive(tmp_path / "b" / "drive", 1)
    main(["--store", store, "survey", str(a)])  # too few frames to reconstruct; the survey keeps its source
    capsys.readouterr()
    (row,) = _rows(Path(store), "SELECT source_path, source_sha256 FROM surveys WHERE survey_id = 'drive'")
    assert row["source_path"] == str(a) and len(row["source_sha256"]) == 64
    assert main(["--store", store, "survey", str(b)]) == 1
    assert "survey 'drive' already holds another source" in _one_error(capsys.readouterr().err)
    main(["--store", store, "survey", str(a)])  # the same frames again are the same survey
    assert "already holds" not in capsys.readouterr().err
    main(["--store", store, "survey", str(b), "--replace"])
    assert "already holds" not in capsys.readouterr().err
    assert _rows(Path(store), "SELECT source_path FROM surveys WHERE survey_id = 'drive'") == [{"source_path": str(b)}]
