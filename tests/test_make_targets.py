"""The Makefile's per-stage file targets: Make reruns only what is stale, the runner records it."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from conftest import ROOT, plane_cloud

from storage.catalog import Catalog
from storage.pointcloud import write_las

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def _make(store, cloud, *extra):
    return subprocess.run(["make", "-C", str(ROOT), "potholes", f"INPUT={cloud}", "SURVEY=mk", f"STORE={store}",
                           "PY=" + __import__("sys").executable, *extra], capture_output=True, text=True, timeout=600)


def test_make_reruns_only_stale_stages(tmp_path):
    cloud = write_las(tmp_path / "road.laz", plane_cloud(30_000))
    store = tmp_path / "store"
    first = _make(store, cloud)
    assert first.returncode == 0, first.stderr
    cat = Catalog(store / "catalog.duckdb")
    stages = [r["stage"] for r in cat.rows("SELECT stage FROM runs ORDER BY started_at")]
    assert stages == ["pointcloud_import", "clean", "level", "road_isolate", "tiles", "plane_fit", "potholes",
                      "heatmap"]
    again = _make(store, cloud)
    assert again.returncode == 0 and "-m stages." not in again.stdout  # nothing stale: no stage invoked
    changed = _make(store, cloud, "PARAMS_plane_fit=-p seed=7")
    assert changed.returncode == 0, changed.stderr
    later = [r["stage"] for r in cat.rows("SELECT stage FROM runs ORDER BY started_at")][len(stages):]
    assert later == ["plane_fit", "potholes", "heatmap"]
