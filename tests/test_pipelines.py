"""The pipeline declarations, the Make targets generated from them, and the one command-line language."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, plane_cloud

from flows import pipelines
from flows.pipelines import PIPELINES
from storage.catalog import Catalog
from storage.errors import StageError
from storage.pointcloud import write_las

needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


@pytest.mark.parametrize("name", list(PIPELINES))
def test_every_step_reads_declared_outputs_of_earlier_steps(name):
    pipeline = PIPELINES[name]
    outputs: dict[str, tuple[str, ...]] = {}
    for step in pipeline.steps:
        stage = step.stage()
        assert stage.name == step.name
        assert set(stage.inputs) <= set(step.inputs), f"{step.name}: required inputs not wired"
        assert set(step.inputs) <= set(stage.inputs) | set(stage.optional_inputs), f"{step.name}: unknown input"
        for ref in step.inputs.values():
            if not ref.startswith("$"):
                earlier, _, output = ref.partition(".")
                assert output in outputs[earlier], f"{step.name} reads {ref}, which no earlier step writes"
        outputs[step.name] = stage.outputs


def test_params_language_checks_stage_key_and_value():
    assert pipelines.parse_params(pipelines.SURVEY, ["dense.depth_width=320", "level.seed=3"]) == {
        "dense": {"depth_width": "320"}, "level": {"seed": "3"}}
    with pytest.raises(StageError, match="STAGE.KEY=VALUE"):
        pipelines.parse_params(pipelines.POTHOLES, ["dense.depth_width=320"])  # not a step of this pipeline
    with pytest.raises(StageError, match="unknown parameter"):
        pipelines.parse_params(pipelines.POTHOLES, ["plane_fit.bogus=1"])
    with pytest.raises(StageError, match="not a valid int"):
        pipelines.parse_params(pipelines.POTHOLES, ["plane_fit.seed=x"])


def test_shorthand_choices_are_the_stages_own():
    from flows.potholes import SHORTHANDS
    from stages.potholes import plane_fit, pointcloud_import, tiles

    parser = __import__("flows.cli", fromlist=["build_parser"]).build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["potholes"]
    choices = {a.dest: set(a.choices) for a in sub._actions if a.dest in SHORTHANDS and a.choices is not None}
    assert choices == {"units": {"auto", *pointcloud_import.UNIT_TO_M}, "method": set(plane_fit.METHODS),
                       "tiling": set(tiles.MODES)}
    assert SHORTHANDS["crs"] == "pointcloud_import.crs"  # free text: EPSG:..., WKT or none


def _make(store, *args):
    return subprocess.run(["make", "-C", str(ROOT), *args, f"STORE={store}", "PY=" + sys.executable],
                          capture_output=True, text=True, timeout=900)


def _keys(store, flow_prefix):
    rows = Catalog(store / "catalog.duckdb").rows(
        "SELECT r.stage, r.cache_key, r.status FROM runs r JOIN flow_runs f USING (flow_run_id) "
        "WHERE f.flow LIKE ? ORDER BY r.started_at", [flow_prefix + "%"])
    return [(r["stage"], r["cache_key"]) for r in rows], [r["status"] for r in rows]


@needs_make
def test_make_reruns_only_stale_stages_and_shares_the_jobs_cache(tmp_path, cli):
    cloud = write_las(tmp_path / "road.laz", plane_cloud(30_000))
    store = tmp_path / "store"
    first = _make(store, "potholes", f"INPUT={cloud}", "SURVEY=mk")
    assert first.returncode == 0, first.stderr
    steps = [s.name for s in pipelines.POTHOLES.steps]
    made, _ = _keys(store, "make-")
    assert [s for s, _ in made] == steps
    again = _make(store, "potholes", f"INPUT={cloud}", "SURVEY=mk")
    assert again.returncode == 0 and "flows.pipelines step" not in again.stdout  # nothing stale: no step invoked
    changed = _make(store, "potholes", f"INPUT={cloud}", "SURVEY=mk", "P=plane_fit.seed=7 dense.depth_width=9")
    assert changed.returncode == 0, changed.stderr
    later, _ = _keys(store, "make-")
    assert [s for s, _ in later[len(made):]] == ["plane_fit", "potholes", "distresses", "heatmap"]

    rc, _, err = cli("potholes", cloud, "--out", tmp_path / "out", "--survey", "mk", "--store", store)
    assert rc == 0, err
    job, statuses = _keys(store, "potholes")
    assert job == made and set(statuses) == {"cached"}  # the job found every step Make ran, key for key


@needs_make
def test_make_without_its_source_says_which(tmp_path):
    proc = _make(tmp_path / "store", "survey", "SURVEY=x")
    assert proc.returncode != 0 and "give DRIVE=PATH" in proc.stderr


@needs_make
@pytest.mark.slow
def test_make_survey_and_roadhealth_survey_share_every_cache_key(tmp_path, cli):
    from stages.synth.drive import DriveParams, write_drive
    from stages.synth.render import RenderParams
    from stages.synth.road import RoadParams, make_road

    drive = tmp_path / "drive"
    render = RenderParams(width=320, height=180, fps=15, duration_s=2.0)
    write_drive(make_road(RoadParams(seed=0)), drive, DriveParams(render=render, write_mcap=False))
    store = tmp_path / "store"
    proc = _make(store, "survey", f"DRIVE={drive}", "SURVEY=d1", "P=dense.depth_width=320")
    assert proc.returncode == 0, proc.stderr[-2000:]
    rc, _, err = cli("survey", drive, "--survey", "d1", "-p", "dense.depth_width=320", "--store", store)
    assert rc == 0, err
    made, _ = _keys(store, "make-")
    job, statuses = _keys(store, "survey")
    assert [s for s, _ in made] == [s.name for s in pipelines.SURVEY.steps]
    assert job == made and set(statuses) == {"cached"}  # level read the camera path in both: same keys


def test_store_before_or_after_the_job_name(tmp_path, cli, cloud_file):
    for args in (("--store", tmp_path / "a", "import", cloud_file, "--survey", "s"),
                 ("import", cloud_file, "--survey", "s", "--store", tmp_path / "b")):
        rc, _, err = cli(*args)
        assert rc == 0, err
    assert (tmp_path / "a" / "catalog.duckdb").exists() and (tmp_path / "b" / "catalog.duckdb").exists()
    for job in ("survey", "nightly", "compare", "sql", "lineage", "open", "gc", "demo", "potholes", "signs run"):
        rc, out, _ = cli(*job.split(), "--help")
        assert rc == 0 and "--store" in out, job


def test_bad_param_is_one_line_before_any_work(tmp_path, cli, cloud_file):
    rc, out, err = cli("potholes", cloud_file, "--out", tmp_path / "o", "-p", "plane_fit.bogus=1")
    assert rc == 1 and err.count("\n") == 1 and "unknown parameter(s) bogus" in err and not out
    rc, _, err = cli("nightly", tmp_path, "-p", "nosuchstage.x=1", "--store", tmp_path / "s")
    assert rc == 1 and "STAGE.KEY=VALUE" in err and "Traceback" not in err


def test_help_lists_params_and_piped_output_ends_quietly():
    proc = subprocess.run([sys.executable, "-m", "flows.cli", "pipelines", "survey"], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    assert "dense: " in proc.stdout and "depth_width=" in proc.stdout and "level: " in proc.stdout
    for cmd in (["signs", "--help"], ["signs", "run", "--help"], ["--help"]):
        p = subprocess.Popen([sys.executable, "-m", "flows.cli", *cmd], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, env={**os.environ, "COLUMNS": "40"})
        p.stdout.readline()
        p.stdout.close()  # as `| head -1` does
        err = p.stderr.read().decode()
        assert p.wait() in (0, -13) and "Traceback" not in err and "BrokenPipe" not in err, err


def test_help_needs_no_stage_libraries():
    code = ("import sys; from flows.cli import build_parser; build_parser().format_help(); "
            "heavy = sorted(m for m in ('torch', 'open3d', 'pycolmap', 'cv2', 'duckdb', 'scipy', 'pyproj', 'ray', 'laspy') if m in sys.modules); "
            "print(heavy)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "[]"
