"""Ingest a survey drive: video, frame folder or MCAP -> sharp, well-spaced keyframes for SfM.

Every decoded frame is looked at once, at a small analysis scale: sharpness is the variance of
the Laplacian, motion is the median displacement of tracked corners since the last keyframe.
A frame becomes a keyframe when the camera has moved `target_motion` (a fraction of the image
width) and it is not blurred compared with its neighbours. Fewer, better frames make SfM both
faster and more reliable than feeding it every frame of a 30 fps video.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.drive import read_drive, read_gnss_csv
from storage.mcap_io import McapError, gnss_to_local, read_mcap_gnss, read_mcap_images
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm", ".ts")
DRIVE_SOURCES = ("video.mp4", "drive.mcap", "frames")


@dataclass(frozen=True)
class IngestParams:
    target_motion: float = 0.05  # median feature displacement between keyframes, fraction of image width
    blur_ratio: float = 0.6  # reject a frame sharper than this fraction of its neighbours' median
    max_wait: int = 4  # frames to wait past the target for a sharp one
    max_keyframes: int = 0  # 0 = no limit
    analysis_width: int = 320
    still_motion: float = 0.01  # whole-drive motion below this fraction of the width = still camera
    source: str = ""  # in a drive folder: video.mp4 | drive.mcap | frames (default: first present)
    jpeg_quality: int = 95


@dataclass
class DriveSource:
    kind: str  # video | frames | mcap
    path: Path
    meta: dict  # drive.json contents (may be empty)
    gnss_csv: Path | None


def resolve_source(path: Path, prefer: str = "") -> DriveSource:
    """Work out what a drive path is: a drive folder (drive.json), a video, a frame folder, an MCAP."""
    path = Path(path)
    if not path.exists():
        raise StageError(f"{path}: no such file or folder")
    drive = read_drive(path)  # a video or MCAP file: the drive.json and gnss.csv beside it, as for its folder
    meta, gnss = drive.meta, drive.gnss_csv
    if path.is_file():
        return _source_for(path, meta, gnss)
    candidates = [prefer] if prefer else [drive.source] if drive.source else list(DRIVE_SOURCES)
    for name in candidates:
        cand = path / name
        if cand.exists():
            return _source_for(cand, meta, gnss)
    if meta or prefer:
        raise StageError(f"{path}: drive folder has none of {', '.join(candidates)}")
    if any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
        return DriveSource("frames", path, meta, gnss)
    for p in sorted(path.iterdir()):
        if p.suffix.lower() in VIDEO_SUFFIXES + (".mcap",):
            return _source_for(p, meta, gnss)
    raise StageError(f"{path}: no video, MCAP or image frames in this folder")


def _source_for(path: Path, meta: dict, gnss: Path | None) -> DriveSource:
    if path.is_dir():
        return DriveSource("frames", path, meta, gnss)
    return DriveSource("mcap" if path.suffix.lower() == ".mcap" else "video", path, meta, gnss)


# --- frame readers: yield (t_s, rgb or None when the frame failed to decode) ---

def _video_frames(path: Path) -> Iterator[tuple[float, np.ndarray | None]]:
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise StageError(f"{path}: corrupt or truncated video, cannot open it ({exc})") from None
    with container:
        if not container.streams.video:
            raise StageError(f"{path}: no video stream in this file")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        t0 = None
        n_seen = 0
        for packet in container.demux(stream):
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                n_seen += 1
                yield (t0 or 0.0), None
                continue
            for frame in frames:
                t = float(frame.time) if frame.time is not None else 0.0
                t0 = t if t0 is None else t0
                n_seen += 1
                yield t - t0, frame.to_ndarray(format="rgb24")
        # A cut file whose index sits at the front decodes its first part without an error: refuse
        # it, since a part of the drive would pass for the whole road.
        promised = stream.frames or (round(float(stream.duration * stream.time_base * stream.average_rate))
                                     if stream.duration and stream.average_rate else 0)
        if promised and n_seen < promised - 1:
            raise StageError(f"{path}: truncated video: its index promises {promised} frames, only {n_seen} could "
                             "be read; copy it again")


def _folder_frames(path: Path) -> Iterator[tuple[float, np.ndarray | None]]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    for i, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        yield float(i), None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _mcap_frames(path: Path) -> Iterator[tuple[float, np.ndarray | None]]:
    try:
        for t, data in read_mcap_images(path):
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            yield t, None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    except McapError as exc:
        raise StageError(str(exc)) from None


def iter_frames(src: DriveSource) -> Iterator[tuple[float, np.ndarray | None]]:
    return {"video": _video_frames, "frames": _folder_frames, "mcap": _mcap_frames}[src.kind](src.path)


# --- keyframe selection ---

class KeyframeSelector:
    """Streaming keyframe choice by motion since the last keyframe and relative sharpness."""

    def __init__(self, params: IngestParams):
        self.p = params
        self.kf_pts: np.ndarray | None = None  # corner positions in the last keyframe
        self.cur_pts: np.ndarray | None = None  # the same corners tracked to the previous frame
        self.prev_grey: np.ndarray | None = None
        self.recent_sharpness: list[float] = []
        self.waited = 0
        self.total_motion = 0.0

    def _corners(self, grey: np.ndarray) -> np.ndarray:
        pts = cv2.goodFeaturesToTrack(grey, maxCorners=300, qualityLevel=0.01, minDistance=6)
        return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)

    def offer(self, grey: np.ndarray) -> tuple[bool, float, float]:
        """Look at one frame; returns (keep, sharpness, motion)."""
        w = grey.shape[1]
        sharp = float(cv2.Laplacian(grey, cv2.CV_32F).var())
        self.recent_sharpness = (self.recent_sharpness + [sharp])[-15:]
        sharp_enough = sharp >= self.p.blur_ratio * float(np.median(self.recent_sharpness))
        if self.kf_pts is None:
            if sharp_enough:
                self._set_keyframe(grey)
                return True, sharp, 0.0
            self.prev_grey = grey
            return False, sharp, 0.0
        motion, lost = self._track(grey, w)
        keep = False
        if motion >= self.p.target_motion or lost:
            keep = sharp_enough or self.waited >= self.p.max_wait or lost
            self.waited += 1
        if keep:
            self.total_motion += motion
            self._set_keyframe(grey)
        self.prev_grey = grey
        return keep, sharp, motion

    def _track(self, grey: np.ndarray, w: int) -> tuple[float, bool]:
        if len(self.cur_pts) < 8:
            return 0.0, True
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(self.prev_grey, grey, self.cur_pts, None,
                                                  winSize=(21, 21), maxLevel=3)
        ok = status.reshape(-1) == 1
        self.kf_pts, self.cur_pts = self.kf_pts[ok], nxt[ok]
        if len(self.cur_pts) < 20:
            return self._motion(w), True
        return self._motion(w), False

    def _motion(self, w: int) -> float:
        if len(self.cur_pts) == 0:
            return float("inf")
        return float(np.median(np.linalg.norm((self.cur_pts - self.kf_pts).reshape(-1, 2), axis=1))) / w

    def _set_keyframe(self, grey: np.ndarray) -> None:
        self.kf_pts = self._corners(grey)
        self.cur_pts = self.kf_pts.copy()
        self.prev_grey = grey
        self.waited = 0


def _analysis_grey(rgb: np.ndarray, width: int) -> np.ndarray:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if grey.shape[1] > width:
        h = round(grey.shape[0] * width / grey.shape[1])
        grey = cv2.resize(grey, (width, h), interpolation=cv2.INTER_AREA)
    return grey


def read_gnss(src: DriveSource) -> list[tuple[float, float, float, float]]:
    """(t_s, lat, lon, alt) fixes from gnss.csv beside the drive or the MCAP's LocationFix topic."""
    if src.gnss_csv is not None:
        return read_gnss_csv(src.gnss_csv)
    if src.kind == "mcap":
        try:
            return [(fx.t_s, fx.lat, fx.lon, fx.alt) for fx in read_mcap_gnss(src.path)]
        except McapError as exc:
            raise StageError(str(exc)) from None
    return []


def ingest(io: StageIO, params: IngestParams) -> None:
    """Pick keyframes from a drive and write them with their times (and GNSS) as frames.parquet."""
    src = resolve_source(io.input("drive"), params.source)
    table_path = io.output("frames", "frames.parquet", kind="frames")
    kf_dir = table_path.parent / "keyframes"
    kf_dir.mkdir(exist_ok=True)
    selector = KeyframeSelector(params)
    rows: list[dict] = []
    n_read = n_failed = 0
    shape = None
    for index, (t_s, rgb) in enumerate(iter_frames(src)):
        if rgb is None:
            n_failed += 1
            continue
        n_read += 1
        if shape is None:
            shape = rgb.shape
        elif rgb.shape != shape:
            raise StageError(f"{src.path}: mixed resolutions: frame {index} is {rgb.shape[1]}x{rgb.shape[0]}, "
                             f"the first was {shape[1]}x{shape[0]}")
        keep, sharp, motion = selector.offer(_analysis_grey(rgb, params.analysis_width))
        if not keep:
            continue
        name = f"keyframes/kf_{len(rows):05d}.jpg"
        cv2.imwrite(str(table_path.parent / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality])
        rows.append({"keyframe": len(rows), "frame_index": index, "t_s": t_s, "image": name,
                     "sharpness": sharp, "motion": motion})
        io.rec.set_frame(index)
        if params.max_keyframes and len(rows) >= params.max_keyframes:
            break
    if n_read == 0:
        raise StageError(f"{src.path}: zero frames could be decoded ({n_failed} failed)")
    if len(rows) < 2 or selector.total_motion < params.still_motion:
        raise StageError(f"{src.path}: still camera: {n_read} frames but no motion between them "
                         f"(total {selector.total_motion:.3f} of the image width)")
    _add_gnss(rows, read_gnss(src))
    meta = {"source": str(src.path), "source_kind": src.kind, "frames_read": n_read, "frames_failed": n_failed,
            "frames_kept": len(rows), "width": int(shape[1]), "height": int(shape[0]), "drive": src.meta}
    write_table(table_path, rows, meta=meta)
    for key in ("frames_read", "frames_failed", "frames_kept"):
        io.metric(key, meta[key])
    if n_failed:
        io.warn(f"{n_failed} frame(s) failed to decode and were skipped")


def _add_gnss(rows: list[dict], fixes: list[tuple[float, float, float, float]]) -> None:
    """Interpolate fixes at keyframe times; east/north/up metres from the first fix."""
    if len(fixes) < 2:
        return
    t, lat, lon, alt = (np.array(c, dtype=float) for c in zip(*sorted(fixes)))
    east, north = gnss_to_local(lat, lon, lat[0], lon[0])
    kt = np.array([r["t_s"] for r in rows])
    for r, la, lo, e, n, u in zip(rows, np.interp(kt, t, lat), np.interp(kt, t, lon), np.interp(kt, t, east),
                                  np.interp(kt, t, north), np.interp(kt, t, alt - alt[0])):
        r.update(lat=float(la), lon=float(lo), east_m=float(e), north_m=float(n), up_m=float(u))


STAGE = Stage(name="ingest", fn=ingest, params=IngestParams, inputs=("drive",), outputs=("frames",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
