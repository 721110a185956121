"""Drive folders: one reader of drive.json and gnss.csv, one-line errors for wrong types."""

from __future__ import annotations

import datetime as dt
import json

import pytest

from storage.drive import Drive, read_drive, read_gnss_csv
from storage.stage import StageError


def _folder(tmp_path, meta=None, name="drive"):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "video.mp4").write_bytes(b"")
    if meta is not None:
        (folder / "drive.json").write_text(json.dumps(meta))
    return folder


def test_folder_and_its_files_read_the_same_drive(tmp_path):
    meta = {"survey_id": "s1", "route_id": "r1", "survey_date": "2026-10-13", "camera_height_m": 1.5,
            "camera_pitch_deg": -15, "intrinsics": {"fx": 200.0, "fy": 200.0, "cx": 160, "cy": 90},
            "source": "video.mp4", "stereo_pairs": [[0, 1]], "stereo_baseline_m": 0.3, "mcap": None,
            "scene": {"seed": 1}}
    folder = _folder(tmp_path, meta)
    (folder / "gnss.csv").write_text("t_s,lat,lon,alt\n0,52.0,5.0,\n1.5,52.0001,5.0,10\n")
    d = read_drive(folder)
    assert isinstance(d, Drive) and d.folder == folder and d.meta == meta
    assert (d.survey_id, d.route_id, d.survey_date) == ("s1", "r1", dt.date(2026, 10, 13))
    assert d.camera_height_m == 1.5 and d.camera_pitch_deg == -15.0 and d.intrinsics["fx"] == 200.0
    assert d.source == "video.mp4" and d.cloud is None and d.units == "auto"
    assert d.stereo_pairs == ((0, 1),) and d.stereo_baseline_m == 0.3
    assert d.gnss_csv == folder / "gnss.csv"
    assert read_gnss_csv(d.gnss_csv) == [(0.0, 52.0, 5.0, 0.0), (1.5, 52.0001, 5.0, 10.0)]
    import hashlib

    video = folder / "video.mp4"  # the camera source, with the hash of its bytes: another video is another survey
    assert d.survey_meta() == {"route_id": "r1", "survey_date": "2026-10-13", "camera_height_m": 1.5,
                               "source_path": str(video), "source_sha256": hashlib.sha256(video.read_bytes()).hexdigest()}
    beside = read_drive(folder / "video.mp4")
    assert beside.folder == folder and beside.path == folder / "video.mp4" and beside.meta == meta


def test_cloud_drive_and_missing_drive_json(tmp_path):
    folder = _folder(tmp_path, None, "cloud")
    (folder / "scan.laz").write_bytes(b"LASF")
    (folder / "drive.json").write_text(json.dumps({"survey_id": "c1", "cloud": "scan.laz", "units": "mm"}))
    d = read_drive(folder)
    assert d.cloud == folder / "scan.laz" and d.units == "mm" and d.gnss_csv is None
    assert d.survey_meta() == {"source_path": str(folder / "scan.laz")}
    bare = _folder(tmp_path, None, "bare")
    assert read_drive(bare).meta == {} and read_drive(bare).survey_id is None
    with pytest.raises(StageError, match="no drive.json"):
        read_drive(bare, require_json=True)
    nameless = _folder(tmp_path, {"route_id": "r1"}, "nameless")
    with pytest.raises(StageError, match="needs at least a survey_id"):
        read_drive(nameless, require_json=True)


@pytest.mark.parametrize("meta, message", [
    ({"survey_date": "13/10/2026"}, "survey_date must be a date YYYY-MM-DD"),
    ({"survey_date": "2026-10-13T08:00"}, "survey_date must be a date YYYY-MM-DD"),
    ({"survey_date": 20261013}, "survey_date must be a string"),
    ({"survey_id": 7}, "survey_id must be a string"),
    ({"cloud": ["a.laz"]}, "cloud must be a string"),
    ({"camera_height_m": "1.5"}, "camera_height_m must be a number"),
    ({"camera_pitch_deg": True}, "camera_pitch_deg must be a number"),
    ({"intrinsics": [200, 200, 160, 90]}, "intrinsics must be an object of numbers"),
    ({"stereo_pairs": [0, 1]}, "stereo_pairs must be a list of"),
    ({"survey_date": "2026-02-00"}, "survey_date must be a date YYYY-MM-DD, got '2026-02-00'"),
    ({"cloud": 123}, "cloud must be a string, got 123"),
    ({"survey_id": 20260201}, "survey_id must be a string, got 20260201"),
    ({"survey_id": "../other"}, "survey_id must be letters, digits"),
    ({"units": "furlong"}, "units must be one of auto"),
    ({"cloud": "missing.laz"}, r"cloud must be a point-cloud file in the drive folder \(no such file\)"),
    ({"cloud": "."}, r"cloud must be a point-cloud file in the drive folder \(that is a folder\)"),
])
def test_bad_types_are_one_line_errors(tmp_path, meta, message):
    folder = _folder(tmp_path, meta)
    with pytest.raises(StageError, match=message) as err:
        read_drive(folder)
    assert "\n" not in str(err.value) and str(folder / "drive.json") in str(err.value)


def test_bad_json_and_bad_gnss(tmp_path):
    folder = _folder(tmp_path)
    (folder / "drive.json").write_text("{not json")
    with pytest.raises(StageError, match="not valid JSON"):
        read_drive(folder)
    (folder / "drive.json").write_text("[1, 2]")
    with pytest.raises(StageError, match="must be a JSON object"):
        read_drive(folder)
    (folder / "gnss.csv").write_text("t_s,lat\n0,52.0\n")
    with pytest.raises(StageError, match="needs numeric columns t_s, lat, lon"):
        read_gnss_csv(folder / "gnss.csv")
