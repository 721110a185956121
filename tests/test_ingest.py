"""Ingest: keyframes from video, frame folders and MCAP; one clear error for each kind of bad input."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from stages.survey.ingest import STAGE, IngestParams
from stages.synth.render import write_video
from storage.mcap_io import GnssFix, read_mcap_gnss, read_mcap_images, write_drive_mcap
from storage.stage import StageError, run_plain
from storage.tables import read_rows, table_meta

W, H = 160, 96


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (H // 4, 3 * W // 4), dtype=np.uint8), (3 * W, H),
                      interpolation=cv2.INTER_CUBIC)
    return np.dstack([base] * 3)


def _moving(n: int, step_px: float = 3.0) -> list[np.ndarray]:
    """A camera panning over a texture: frame k shows the texture shifted by k * step_px."""
    tex = _texture()
    return [cv2.warpAffine(tex, np.float32([[1, 0, -k * step_px], [0, 1, 0]]), (W, H)) for k in range(n)]


def _ingest(tmp_path, drive, **params):
    return run_plain(STAGE, IngestParams(**params), {"drive": drive}, tmp_path / "out")


def test_video_keyframes_follow_motion(tmp_path):
    write_video(tmp_path / "v.mp4", iter(_moving(40)), fps=20)
    io = _ingest(tmp_path, tmp_path / "v.mp4", target_motion=0.1, min_keyframes=0)
    rows = read_rows(io.outputs["frames"])
    assert io.metrics["frames_read"] == 40 and io.metrics["frames_failed"] == 0
    # 3 px per frame on a 160 px width: a keyframe every ~6 frames (0.1 * 160 / 3)
    gaps = np.diff([r["frame_index"] for r in rows])
    assert 4 <= np.median(gaps) <= 7, gaps
    assert all((io.outputs["frames"].parent / r["image"]).exists() for r in rows)
    assert abs(rows[1]["t_s"] - rows[1]["frame_index"] / 20) < 1e-6


def test_blurred_frames_are_skipped(tmp_path):
    frames = _moving(40)
    blurred = {12, 13, 18, 19, 24, 25}
    frames = [cv2.GaussianBlur(f, (0, 0), 4) if i in blurred else f for i, f in enumerate(frames)]
    write_video(tmp_path / "v.mp4", iter(frames), fps=20)
    rows = read_rows(_ingest(tmp_path, tmp_path / "v.mp4", target_motion=0.1, min_keyframes=0).outputs["frames"])
    assert not blurred & {r["frame_index"] for r in rows}


def test_frame_folder_and_mixed_resolutions(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_moving(12, 6.0)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    io = _ingest(tmp_path, folder, target_motion=0.05)
    assert io.metrics["frames_read"] == 12 and table_meta(io.outputs["frames"])["source_kind"] == "frames"
    cv2.imwrite(str(folder / "100.png"), np.zeros((H + 2, W, 3), np.uint8))
    with pytest.raises(StageError, match="mixed resolutions"):
        _ingest(tmp_path, folder)


def test_a_short_sequence_is_not_thinned_below_what_sfm_can_chain(tmp_path):
    """12 stills 2 px apart on a 160 px width: the default target (8 px) would keep 3; the floor keeps all."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_moving(12, 2.0)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    assert _ingest(tmp_path / "plain", folder, min_keyframes=0).metrics["frames_kept"] <= 4
    io = _ingest(tmp_path, folder)
    assert io.metrics["frames_kept"] >= 10 and io.metrics["target_motion"] < IngestParams().target_motion
    assert len(list((io.outputs["frames"].parent / "keyframes").glob("kf_*.jpg"))) == io.metrics["frames_kept"]


def test_still_camera_is_an_error(tmp_path):
    write_video(tmp_path / "still.mp4", iter([_texture()[:, :W].copy()] * 20), fps=20)
    with pytest.raises(StageError, match="still camera"):
        _ingest(tmp_path, tmp_path / "still.mp4")


def test_corrupt_and_truncated_video(tmp_path):
    (tmp_path / "junk.mp4").write_bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(StageError, match="corrupt or truncated"):
        _ingest(tmp_path, tmp_path / "junk.mp4")
    write_video(tmp_path / "v.mp4", iter(_moving(30)), fps=20)
    data = (tmp_path / "v.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 2])
    with pytest.raises(StageError, match="corrupt or truncated|zero frames"):
        _ingest(tmp_path, tmp_path / "cut.mp4")


def test_video_cut_behind_its_index_is_refused(tmp_path):
    import av

    with av.open(str(tmp_path / "v.mp4"), mode="w", format="mp4", options={"movflags": "faststart"}) as out:
        stream = out.add_stream("libx264", rate=20)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for rgb in [*_moving(60), None]:
            for packet in stream.encode(None if rgb is None else av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                out.mux(packet)
    data = (tmp_path / "v.mp4").read_bytes()
    assert 0 <= data.find(b"moov") < data.find(b"mdat")  # the index is at the front
    assert _ingest(tmp_path, tmp_path / "v.mp4").metrics["frames_read"] == 60
    (tmp_path / "cut.mp4").write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(StageError, match=r"truncated video: its index promises 60 frames, only \d+ could be read"):
        _ingest(tmp_path, tmp_path / "cut.mp4")


def test_zero_decodable_frames(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        (folder / f"{i}.png").write_bytes(b"not a png")
    with pytest.raises(StageError, match="zero frames"):
        _ingest(tmp_path, folder)


def test_mcap_drive_roundtrip_with_gnss(tmp_path):
    frames = _moving(30)
    jpegs = [(k / 10, cv2.imencode(".jpg", f)[1].tobytes()) for k, f in enumerate(frames)]
    fixes = [GnssFix(k / 5, 52.0 + k * 1e-6, 5.0, 10.0) for k in range(16)]
    path = write_drive_mcap(tmp_path / "drive.mcap", jpegs, fixes)
    assert len(list(read_mcap_images(path))) == 30
    assert [round(f.t_s, 3) for f in read_mcap_gnss(path)][:3] == [0.0, 0.2, 0.4]
    io = _ingest(tmp_path, path, target_motion=0.1)
    rows = read_rows(io.outputs["frames"])
    assert io.metrics["frames_read"] == 30
    # north moves 1e-6 deg (0.111 m) per 0.2 s: at t the keyframe is 0.556 m/s * t north of the start
    for r in rows:
        assert abs(r["north_m"] - 0.5559 * r["t_s"]) < 0.01


def test_unreadable_mcap(tmp_path):
    (tmp_path / "bad.mcap").write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 50)
    with pytest.raises(StageError, match="MCAP"):
        _ingest(tmp_path, tmp_path / "bad.mcap")


def test_drive_folder_reads_metadata_and_gnss_csv(tmp_path):
    drive = tmp_path / "drive"
    drive.mkdir()
    write_video(drive / "video.mp4", iter(_moving(30)), fps=10)
    (drive / "drive.json").write_text('{"survey_id": "s1", "camera_height_m": 1.5, "source": "video.mp4"}')
    with open(drive / "gnss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "lat", "lon", "alt"])
        w.writerows([[k, 52.0, 5.0 + k * 1e-5, 0] for k in range(4)])
    for given in (drive, drive / "video.mp4"):  # the folder, or its video: the same drive.json and gnss.csv
        io = _ingest(tmp_path, given, target_motion=0.1)
        meta = table_meta(io.outputs["frames"])
        assert meta["drive"]["camera_height_m"] == 1.5  # what the scale stage reads the mounting height from
        east = [r["east_m"] for r in read_rows(io.outputs["frames"])]
        assert np.all(np.diff(east) > 0)


def _write_rotated(path, frames, degrees: int, fps: float = 20) -> None:
    """An MP4 whose display matrix says 'turn me `degrees` counter-clockwise' (a phone held upright)."""
    import av

    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        stream.set_display_rotation(degrees)
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def test_rotation_metadata_turns_the_frames(tmp_path):
    frames = _moving(30)
    _write_rotated(tmp_path / "portrait.mp4", frames, 90)
    io = _ingest(tmp_path, tmp_path / "portrait.mp4", target_motion=0.1)
    meta = table_meta(io.outputs["frames"])
    assert (meta["width"], meta["height"]) == (H, W)  # portrait, as the phone showed it
    first = cv2.cvtColor(cv2.imread(str(io.outputs["frames"].parent / read_rows(io.outputs["frames"])[0]["image"])),
                         cv2.COLOR_BGR2RGB)
    assert np.abs(first.astype(float) - np.rot90(frames[0]).astype(float)).mean() < 6
    kept = _ingest(tmp_path / "as_stored", tmp_path / "portrait.mp4", target_motion=0.1, rotate="0")
    assert (table_meta(kept.outputs["frames"])["width"], table_meta(kept.outputs["frames"])["height"]) == (W, H)
    with pytest.raises(StageError, match="rotate must be"):
        _ingest(tmp_path / "bad", tmp_path / "portrait.mp4", rotate="45")


def test_letterbox_is_cropped_and_a_burnt_in_overlay_masked(tmp_path):
    bar = 16
    frames = []
    for f in _moving(40):
        f = np.pad(f, ((bar, bar), (0, 0), (0, 0)))
        cv2.rectangle(f, (W - 60, bar + 4), (W - 6, bar + 20), (30, 30, 30), -1)  # a timestamp box in the picture
        cv2.putText(f, "12:04", (W - 56, bar + 17), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (240, 240, 240), 1)
        cv2.putText(f, "(c) cam", (4, H + 2 * bar - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (240, 240, 240), 1)  # in the bar
        frames.append(f)
    write_video(tmp_path / "v.mp4", iter(frames), fps=20)
    io = _ingest(tmp_path, tmp_path / "v.mp4", target_motion=0.1)
    meta = table_meta(io.outputs["frames"])
    assert meta["crop"] == [0, bar + 2, W, H - 4], meta["crop"]
    mask = cv2.imread(str(io.outputs["frames"].parent / meta["mask"]), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (H - 4, W)
    box = mask[4:16, W - 58:W - 8]  # the timestamp box, in the cropped picture's pixels
    assert (box == 0).mean() > 0.9 and (mask[40:, : W // 2] == 255).all()  # the moving scene is kept
    assert 0.02 < io.metrics["masked_fraction"] < 0.2
    plain = _ingest(tmp_path / "plain", tmp_path / "v.mp4", target_motion=0.1, crop_bars=False, mask_overlays=False)
    assert table_meta(plain.outputs["frames"])["crop"] is None


def test_a_camera_that_gnss_moves_is_not_still(tmp_path):
    drive = tmp_path / "drive"
    drive.mkdir()
    write_video(drive / "video.mp4", iter([_texture()[:, :W].copy()] * 40), fps=10)  # the picture never changes
    with open(drive / "gnss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "lat", "lon", "alt"])
        w.writerows([[k / 2, 52.0 + k * 2e-6, 5.0, 0] for k in range(9)])  # 0.22 m per fix: 1.8 m in 4 s
    with pytest.raises(StageError, match="still camera"):
        _ingest(tmp_path, drive)  # 1.8 m is within GNSS noise
    io = _ingest(tmp_path / "moving", drive, gnss_still_m=1.0, gnss_spacing_m=0.4)
    assert io.metrics["frames_kept"] >= 3 and io.metrics["gnss_travelled_m"] > 1.0


def test_a_bonnet_in_view_is_masked_and_the_road_above_it_kept(tmp_path):
    """The generator's bonnet (smooth dark body, a highlight along its edge) over the bottom of a moving picture."""
    from stages.synth.render import bonnet

    frames = [bonnet(f, 20) for f in _moving(40)]
    write_video(tmp_path / "v.mp4", iter(frames), fps=20)
    io = _ingest(tmp_path, tmp_path / "v.mp4", target_motion=0.1)
    meta = table_meta(io.outputs["frames"])
    mask = cv2.imread(str(io.outputs["frames"].parent / meta["mask"]), cv2.IMREAD_GRAYSCALE)
    body = np.all(frames[0] == frames[-1], axis=2)  # the bonnet's pixels: the same in every frame
    assert (mask[body] == 0).mean() > 0.97 and (mask[: H - 30] == 255).all()
    assert 0.05 < io.metrics["masked_fraction"] < 0.25
