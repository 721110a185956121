"""Recordings read back from real .rrd files: faithful at map coordinates, one layout per job, bounded."""

from __future__ import annotations

import numpy as np

from stages.potholes import pointcloud_import
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.recording import logged_values
from storage.runner import Session


def _origin(path, entity: str) -> np.ndarray:
    values = [logged_values(path, entity, f"origin_{axis}") for axis in "xyz"]
    assert all(len(v) == 1 for v in values), values
    return np.array([v[0] for v in values], dtype=np.float64)


def test_utm_cloud_reads_back_within_a_millimetre(tmp_path):
    rng = np.random.default_rng(3)
    n = 30_000
    xyz = np.c_[rng.uniform(0, 60, n) + 580_123.4567, rng.uniform(0, 7, n) + 4_550_321.9876, rng.normal(212.3, 0.01, n)]
    src = write_las(tmp_path / "utm.laz", Cloud(xyz=xyz, rgb=rng.integers(0, 255, (n, 3))))
    with Session.open(tmp_path / "store", survey_id="utm") as s:
        art = s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(units="m"), {"source": src}).outputs["cloud"]
    laz = read_cloud(art.path).xyz
    assert np.abs(laz[:, 1]).min() > 4.5e6  # map coordinates, where float32 steps are 0.5 m
    origin = _origin(s.recording_path, "/world/utm")
    logged = np.array(logged_values(s.recording_path, "/world/utm/cloud/imported", "Points3D:positions"))
    assert logged.shape == laz.shape and logged.dtype == np.float64  # float32 in the file, widened by arrow
    err = np.abs(logged + origin - laz).max()
    assert err < 1e-3, f"{err * 1000:.3f} mm"
    translation = logged_values(s.recording_path, "/world/utm", "Transform3D:translation")
    assert np.array_equal(np.array(translation[-1]), origin)  # the viewer's transform holds the origin exactly
    distinct = len(np.unique(laz[:, 1]))
    assert len(np.unique(logged[:, 1])) >= 0.99 * distinct > 100 * len(np.unique(laz[:, 1].astype(np.float32)))
