"""Map coordinates: the input's CRS is read (LAS WKT VLR, GeoTIFF keys) or given, kept on every output,
and gives each pothole's WGS 84 lat/lon."""

from __future__ import annotations

import laspy
import numpy as np
import pyproj
import pytest
from potholes_fixture import BOWLS, road_patch

from flows import pipelines
from stages.geometry.transform import apply
from stages.potholes import pointcloud_import
from storage.pointcloud import Cloud, read_cloud, write_las
from storage.stage import StageError, run_plain
from storage.tables import read_rows, table_meta

# a road patch moved to UTM 33N magnitudes (x ~ 5.8e5, y ~ 4.55e6 m)
UTM = np.array([580_000.0 - 500.0, 4_550_000.0 - 200.0, 0.0])


def gis_las(path, xyz, crs, version="1.4", point_format=6):
    """A LAS/LAZ as a GIS tool writes it: laspy's own CRS records, no roadhealth meta."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = [1e-3] * 3
    header.offsets = np.floor(xyz.min(axis=0))
    if crs is not None:
        header.add_crs(pyproj.CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.write(path)
    return path


@pytest.fixture(scope="module")
def utm_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("utm")
    xyz, matrix = road_patch(n=120_000)
    source = gis_las(folder / "utm.laz", xyz + UTM, "EPSG:32633")
    results = pipelines.run(pipelines.PlainRunner(folder / "run"), pipelines.POTHOLES, {"input": source}, {})
    truth = apply(matrix, np.array([[b.x, b.y, 0.0] for b in BOWLS])) + UTM
    return results, truth


def test_potholes_of_a_utm_cloud_have_lat_lon_within_1e6_degrees_of_truth(utm_run):
    results, truth = utm_run
    rows = read_rows(results["potholes"].outputs["potholes"])
    assert len(rows) == len(BOWLS)
    lon_true, lat_true = pyproj.Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(
        truth[:, 0], truth[:, 1])
    for r in rows:
        k = int(np.argmin(np.hypot(truth[:, 0] - r["x"], truth[:, 1] - r["y"])))
        assert abs(r["lat"] - lat_true[k]) < 1e-6 and abs(r["lon"] - lon_true[k]) < 1e-6
        assert 41.0 < r["lat"] < 41.2 and 15.9 < r["lon"] < 16.0  # lat/lon, not swapped


def test_distresses_of_a_utm_cloud_have_lat_lon_too(utm_run):
    results, truth = utm_run
    rows = read_rows(results["distresses"].outputs["distresses"])
    assert rows and table_meta(results["distresses"].outputs["distresses"])["crs"] == "EPSG:32633"
    lon, lat = pyproj.Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(
        [r["x"] for r in rows], [r["y"] for r in rows])
    for r, a, b in zip(rows, lat, lon):
        assert abs(r["lat"] - a) < 1e-9 and abs(r["lon"] - b) < 1e-9
    for r in rows:
        if r["kind"] == "pothole":
            assert np.hypot(truth[:, 0] - r["x"], truth[:, 1] - r["y"]).min() < 0.3


def test_the_crs_is_kept_on_every_cloud_and_the_pothole_table(utm_run):
    results, _ = utm_run
    assert results["pointcloud_import"].metrics["crs"] == "EPSG:32633"
    assert results["pointcloud_import"].metrics["crs_source"] == "las_wkt"
    for step in ("pointcloud_import", "clean", "road_isolate", "potholes", "distresses"):
        path = results[step].outputs["cloud"]
        assert read_cloud(path).meta["crs"] == "EPSG:32633"
        assert laspy.read(path).header.parse_crs().to_epsg() == 32633  # a GIS tool sees it too
    assert table_meta(results["potholes"].outputs["potholes"])["crs"] == "EPSG:32633"


def test_geotiff_keys_are_read_and_a_given_crs_wins(tmp_path):
    xyz, _ = road_patch(n=5_000, bowls=(), hole=None)
    las12 = gis_las(tmp_path / "old.las", xyz + UTM, "EPSG:32632", version="1.2", point_format=3)
    meta = read_cloud(las12).meta
    assert meta["crs"] == "EPSG:32632" and meta["crs_source"] == "las_geotiff"
    io = run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(crs="EPSG:32633"), {"source": las12},
                   tmp_path / "given")
    assert read_cloud(io.outputs["cloud"]).meta["crs"] == "EPSG:32633"
    assert io.metrics["crs_source"] == "given"


def test_a_crs_in_feet_converts_the_cloud_and_still_gives_lat_lon(tmp_path):
    from stages.potholes.potholes import add_lonlat

    feet = gis_las(tmp_path / "ny.las", np.c_[np.random.default_rng(0).uniform(0, 30, (4000, 2)) + [980_000, 200_000],
                                              np.zeros(4000)], "EPSG:2263")  # NY Long Island, US feet
    io = run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": feet}, tmp_path / "imp")
    cloud = read_cloud(io.outputs["cloud"])
    assert io.metrics["units_assumed"] == "us-ft" and cloud.meta["crs"] == "EPSG:2263"
    assert laspy.read(io.outputs["cloud"]).header.parse_crs() is None  # metres now: not that CRS's coordinates
    rows = [{"x": 980_000 * 1200 / 3937, "y": 200_000 * 1200 / 3937}]
    add_lonlat(rows, cloud.meta)
    lon, lat = pyproj.Transformer.from_crs("EPSG:2263", "EPSG:4326", always_xy=True).transform(980_000, 200_000)
    assert abs(rows[0]["lat"] - lat) < 1e-9 and abs(rows[0]["lon"] - lon) < 1e-9


def test_bad_or_angular_crs_is_a_one_line_error(tmp_path):
    path = write_las(tmp_path / "c.laz", Cloud(np.random.default_rng(1).uniform(0, 10, (500, 3))))
    for crs, words in (("EPSG:999999", "unknown CRS"), ("EPSG:4326", "degrees")):
        with pytest.raises(StageError, match=words):
            run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(crs=crs), {"source": path}, tmp_path / crs[5:])
