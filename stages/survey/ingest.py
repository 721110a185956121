"""Ingest a survey drive: video, frame folder or MCAP -> sharp, well-spaced keyframes for SfM.

Every decoded frame is looked at, at a small analysis scale: sharpness is the variance of the
Laplacian, motion is how far tracked corners moved since the last keyframe. A frame becomes a
keyframe when the camera has moved `target_motion` (a fraction of the image width) and it is not
blurred compared with its neighbours. Fewer, better frames make SfM both faster and more reliable
than feeding it every frame of a 30 fps video.

Motion is the median displacement of the strongest corners; when those move less than `stuck_ratio`
of a high percentile of the displacement of corners spread over the lower half of the picture
(where a forward camera sees the road), it is `parallax_factor` times that percentile: driving
straight on, the strongest corners can all sit near the horizon and barely move while the road
streams past. With GNSS, a keyframe is also taken every
`gnss_spacing_m` of smoothed track, and a camera that GNSS shows travelling is never 'still'.

Real footage first goes through one pass (`stages.survey.footage`): the container's rotation is
applied (portrait phone video), black letterbox/pillarbox bars are cropped, and static overlays
(watermark, timestamp, bonnet) become a mask beside the keyframes that the corners here, SIFT in
the sfm stage and the dense sweep leave out.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from stages.survey.footage import Footage, survey_footage
from storage.drive import IMAGE_SUFFIXES, read_drive, read_gnss_csv
from storage.mcap_io import McapError, gnss_to_local, read_mcap_gnss, read_mcap_images
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table


@dataclass(frozen=True)
class IngestParams:
    target_motion: float = 0.05  # feature displacement between keyframes, fraction of image width
    parallax_factor: float = 0.5  # weight of the lower-half corners' high-percentile displacement in the motion
    parallax_percentile: float = 90.0
    stuck_ratio: float = 0.12  # ... used only while the strongest corners move less than this share of it
    gnss_spacing_m: float = 1.5  # with GNSS: a keyframe at least every this many metres travelled (0 = off)
    gnss_still_m: float = 3.0  # with GNSS: a track longer than this is a moving camera, whatever the images say
    blur_ratio: float = 0.6  # reject a frame sharper than this fraction of its neighbours' median
    max_wait: int = 4  # frames to wait past the target for a sharp one
    max_keyframes: int = 0  # 0 = no limit
    # fewer keyframes than this (or than the clip has frames) from a moving camera: the target is lowered and the
    # drive read again. SfM matches a keyframe with its 8 neighbours; a real 15-still sequence kept 4 at the
    # default target and SfM built no model (all 15 with the floor); a rendered 2 s drive keeps 13, untouched
    min_keyframes: int = 10
    analysis_width: int = 320
    still_motion: float = 0.01  # whole-drive motion below this fraction of the width = still camera
    source: str = ""  # in a drive folder: video.mp4 | drive.mcap | frames (default: first present)
    jpeg_quality: int = 95
    crop_bars: bool = True  # crop black letterbox / pillarbox bars
    mask_overlays: bool = True  # mask static overlays (watermark, timestamp, bonnet) for features and dense
    rotate: str = "auto"  # auto: the container's rotation metadata | 0 | 90 | 180 | 270 (counter-clockwise)


@dataclass
class DriveSource:
    kind: str  # video | frames | mcap
    path: Path
    meta: dict  # drive.json contents (may be empty)
    gnss_csv: Path | None


def resolve_source(path: Path, prefer: str = "") -> DriveSource:
    """Work out what a drive path is: a drive folder (drive.json), a video, a frame folder, an MCAP."""
    drive = read_drive(path)  # a video or MCAP file: the drive.json and gnss.csv beside it, as for its folder
    kind, source = drive.camera_source(prefer)
    return DriveSource(kind, source, drive.meta, drive.gnss_csv)


# --- frame readers: yield (t_s, rgb or None when the frame failed to decode) ---

def _video_frames(path: Path, rotate: str = "auto") -> Iterator[tuple[float, np.ndarray | None]]:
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
                yield t - t0, upright(frame.to_ndarray(format="rgb24"), _rotation(frame, rotate))
        # A cut file whose index sits at the front decodes its first part without an error: refuse
        # it, since a part of the drive would pass for the whole road.
        promised = stream.frames or (round(float(stream.duration * stream.time_base * stream.average_rate))
                                     if stream.duration and stream.average_rate else 0)
        if promised and n_seen < promised - 1:
            raise StageError(f"{path}: truncated video: its index promises {promised} frames, only {n_seen} could "
                             "be read; copy it again")


def _rotation(frame, rotate: str) -> int:
    """Counter-clockwise degrees to turn a decoded frame by: the display matrix's (auto) or the given ones."""
    if rotate != "auto":
        return int(rotate)
    return int(round((getattr(frame, "rotation", 0) or 0) / 90.0)) * 90 % 360


def upright(rgb: np.ndarray, degrees: int) -> np.ndarray:
    """The frame as it is meant to be shown: turned `degrees` counter-clockwise (a multiple of 90)."""
    k = (degrees // 90) % 4
    return np.ascontiguousarray(np.rot90(rgb, k)) if k else rgb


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


def iter_frames(src: DriveSource, rotate: str = "auto") -> Iterator[tuple[float, np.ndarray | None]]:
    """(t_s, RGB or None) per frame; `rotate` turns video frames (auto: as the container says)."""
    if src.kind == "video":
        return _video_frames(src.path, rotate)
    frames = {"frames": _folder_frames, "mcap": _mcap_frames}[src.kind](src.path)
    if rotate in ("auto", "0"):
        return frames
    return ((t, None if rgb is None else upright(rgb, int(rotate))) for t, rgb in frames)


# --- keyframe selection ---

class KeyframeSelector:
    """Streaming keyframe choice by motion since the last keyframe and relative sharpness.

    Two corner sets are tracked from each keyframe: the strongest corners of the picture (their
    median displacement) and corners spread over its lower half (a high percentile of theirs,
    weighted by `parallax_factor`) when the strongest corners are stuck. With GNSS positions (`offer`'s
    `position`), travelling `gnss_spacing_m` since the last keyframe counts as reaching the target.
    """

    def __init__(self, params: IngestParams, mask: np.ndarray | None = None):
        self.p = params
        self.mask = mask  # uint8 at the analysis scale, 0 where a static overlay is: no corners there
        self.kf_pts: np.ndarray | None = None  # corner positions in the last keyframe (strongest, then road)
        self.cur_pts: np.ndarray | None = None  # the same corners tracked to the previous frame
        self.strong: np.ndarray | None = None  # which of them are the strongest-corner set
        self.prev_grey: np.ndarray | None = None
        self.recent_sharpness: list[float] = []
        self.waited = 0
        self.total_motion = 0.0
        self.kf_position: np.ndarray | None = None

    def _corners(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        def detect(n: int, mask) -> np.ndarray:
            pts = cv2.goodFeaturesToTrack(grey, maxCorners=n, qualityLevel=0.01, minDistance=6, mask=mask)
            return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)

        strong = detect(300, self.mask)
        road = np.zeros((0, 1, 2), np.float32)
        if self.p.parallax_factor > 0:
            lower = np.zeros_like(grey) if self.mask is None else self.mask.copy()
            lower[: grey.shape[0] // 2] = 0
            if self.mask is None:
                lower[grey.shape[0] // 2:] = 255
            road = detect(150, lower)
        return np.concatenate([strong, road]), np.r_[np.ones(len(strong), bool), np.zeros(len(road), bool)]

    def offer(self, grey: np.ndarray, position: np.ndarray | None = None) -> tuple[bool, float, float]:
        """Look at one frame (and where GNSS puts it); returns (keep, sharpness, motion)."""
        w = grey.shape[1]
        sharp = float(cv2.Laplacian(grey, cv2.CV_32F).var())
        self.recent_sharpness = (self.recent_sharpness + [sharp])[-15:]
        sharp_enough = sharp >= self.p.blur_ratio * float(np.median(self.recent_sharpness))
        if self.kf_pts is None:
            if sharp_enough:
                self._set_keyframe(grey, position)
                return True, sharp, 0.0
            self.prev_grey = grey
            return False, sharp, 0.0
        motion, lost = self._track(grey, w)
        travelled = (self.p.gnss_spacing_m > 0 and position is not None and self.kf_position is not None
                     and float(np.linalg.norm(position - self.kf_position)) >= self.p.gnss_spacing_m)
        keep = False
        if motion >= self.p.target_motion or lost or travelled:
            keep = sharp_enough or self.waited >= self.p.max_wait or lost
            self.waited += 1
        if keep:
            self.total_motion += motion
            self._set_keyframe(grey, position)
        self.prev_grey = grey
        return keep, sharp, motion

    def _track(self, grey: np.ndarray, w: int) -> tuple[float, bool]:
        if self.strong.sum() < 8:
            return 0.0, True
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(self.prev_grey, grey, self.cur_pts, None,
                                                  winSize=(21, 21), maxLevel=3)
        ok = status.reshape(-1) == 1
        self.kf_pts, self.cur_pts, self.strong = self.kf_pts[ok], nxt[ok], self.strong[ok]
        return self._motion(w), bool(self.strong.sum() < 20)

    def _motion(self, w: int) -> float:
        if not self.strong.any():
            return float("inf")
        d = np.linalg.norm((self.cur_pts - self.kf_pts).reshape(-1, 2), axis=1) / w
        motion = float(np.median(d[self.strong]))
        road = d[~self.strong]
        if len(road) >= 8:
            parallax = float(np.percentile(road, self.p.parallax_percentile))
            if motion < self.p.stuck_ratio * parallax:  # the strongest corners do not see the motion
                motion = max(motion, self.p.parallax_factor * parallax)
        return motion

    def _set_keyframe(self, grey: np.ndarray, position: np.ndarray | None) -> None:
        self.kf_pts, self.strong = self._corners(grey)
        self.cur_pts = self.kf_pts.copy()
        self.prev_grey = grey
        self.waited = 0
        self.kf_position = position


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


def _select(src: DriveSource, params: IngestParams, target: float, footage: Footage | None, track, kf_dir: Path,
            io: StageIO) -> tuple[list[dict], dict]:
    """One pass over the drive: the keyframes for motion `target`, written into `kf_dir`; and what was read."""
    for old in kf_dir.glob("kf_*.jpg"):
        old.unlink()
    selector = KeyframeSelector(replace(params, target_motion=target), _analysis_mask(footage, params.analysis_width))
    rows: list[dict] = []
    n_read = n_failed = 0
    shape, t_first, t_last = None, None, 0.0
    for index, (t_s, rgb) in enumerate(iter_frames(src, params.rotate)):
        if rgb is None:
            n_failed += 1
            continue
        n_read += 1
        t_first, t_last = (t_s if t_first is None else t_first), t_s
        if shape is None:
            shape = rgb.shape
        elif rgb.shape != shape:
            raise StageError(f"{src.path}: mixed resolutions: frame {index} is {rgb.shape[1]}x{rgb.shape[0]}, "
                             f"the first was {shape[1]}x{shape[0]}")
        if footage is not None:
            rgb = footage.apply(rgb)
        position = None if track is None else track(t_s)
        keep, sharp, motion = selector.offer(_analysis_grey(rgb, params.analysis_width), position)
        if not keep:
            continue
        name = f"keyframes/kf_{len(rows):05d}.jpg"
        cv2.imwrite(str(kf_dir.parent / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality])
        rows.append({"keyframe": len(rows), "frame_index": index, "t_s": t_s, "image": name,
                     "sharpness": sharp, "motion": motion})
        io.rec.set_frame(index)
        if params.max_keyframes and len(rows) >= params.max_keyframes:
            break
    if n_read == 0:
        raise StageError(f"{src.path}: zero frames could be decoded ({n_failed} failed)")
    travelled = _track_length(track, t_first, t_last) if track is not None else 0.0
    return rows, {"n_read": n_read, "n_failed": n_failed, "shape": shape, "travelled": travelled,
                  "total_motion": selector.total_motion}


def _moving(seen: dict, params: IngestParams) -> bool:
    """Whether a pass over the drive saw a moving camera: image motion at its keyframes, or GNSS distance."""
    return seen["total_motion"] >= params.still_motion or seen["travelled"] >= params.gnss_still_m


def ingest(io: StageIO, params: IngestParams) -> None:
    """Pick keyframes from a drive and write them with their times (and GNSS) as frames.parquet."""
    if params.rotate not in ("auto", "0", "90", "180", "270"):
        raise StageError(f"ingest: rotate must be auto, 0, 90, 180 or 270 (counter-clockwise), got {params.rotate!r}")
    src = resolve_source(io.input("drive"), params.source)
    table_path = io.output("frames", "frames.parquet", kind="frames")
    kf_dir = table_path.parent / "keyframes"
    kf_dir.mkdir(exist_ok=True)
    fixes = read_gnss(src)
    track = gnss_track(fixes)
    footage = survey_footage((rgb for _, rgb in iter_frames(src, params.rotate)), params.crop_bars,
                             params.mask_overlays) if params.crop_bars or params.mask_overlays else None
    target = params.target_motion
    rows, seen = _select(src, params, target, footage, track, kf_dir, io)
    floor = min(params.min_keyframes, seen["n_read"], params.max_keyframes or seen["n_read"])
    if _moving(seen, params) and len(rows) < floor and target > 0:
        # the motion target thins a short or slow clip below what SfM can chain: aim at twice the floor once, from
        # the motion measured (keyframes ~ total motion / target; tracked corners undercount forward motion, and
        # the real 15-still sequence aimed at the floor lost its second still and with it SfM's first pair), then
        # take every sharp frame
        for lower in (target * max(len(rows) - 1, 1) / (2 * floor), 0.0):
            target = lower
            rows, seen = _select(src, params, target, footage, track, kf_dir, io)
            if len(rows) >= floor:
                break
        io.warn(f"ingest: the motion target {params.target_motion} kept fewer than {floor} keyframes; "
                f"lowered to {target:.3g} ({len(rows)} keyframes)")
    n_read, n_failed, travelled = seen["n_read"], seen["n_failed"], seen["travelled"]
    moving = _moving(seen, params)
    if len(rows) < 2 and travelled >= params.gnss_still_m:
        raise StageError(f"{src.path}: the camera moved {travelled:.1f} m by GNSS but the images gave {len(rows)} "
                         f"keyframe(s) of {n_read} frames: pass a smaller -p ingest.target_motion (now "
                         f"{params.target_motion}) or -p ingest.gnss_spacing_m=M")
    if len(rows) < 2 or not moving:
        raise StageError(f"{src.path}: still camera: {n_read} frames but no motion between them "
                         f"(total {seen['total_motion']:.3f} of the image width"
                         + (f", {travelled:.1f} m by GNSS)" if track is not None else ")"))
    _add_gnss(rows, fixes)
    shape = seen["shape"]
    meta = {"source": str(src.path), "source_kind": src.kind, "frames_read": n_read, "frames_failed": n_failed,
            "frames_kept": len(rows), "target_motion": target, "width": int(_kept_width(shape, footage)),
            "height": int(_kept_height(shape, footage)), "drive": src.meta}
    meta.update(_footage_meta(footage, table_path.parent))
    write_table(table_path, rows, meta=meta)
    for key in ("frames_read", "frames_failed", "frames_kept", "target_motion"):
        io.metric(key, meta[key])
    io.metric("crop", meta["crop"])
    io.metric("masked_fraction", meta["masked_fraction"])
    if travelled:
        io.metric("gnss_travelled_m", travelled)
    if n_failed:
        io.warn(f"{n_failed} frame(s) failed to decode and were skipped")


def _kept_width(shape, footage: Footage | None) -> int:
    return footage.crop[2] if footage is not None else shape[1]


def _kept_height(shape, footage: Footage | None) -> int:
    return footage.crop[3] if footage is not None else shape[0]


def _footage_meta(footage: Footage | None, folder: Path) -> dict:
    """crop (x0, y0, w, h of the keyframes in the decoded frame), the overlay mask file, and its share."""
    if footage is None:
        return {"crop": None, "mask": None, "masked_fraction": 0.0}
    meta = {"crop": list(footage.crop), "mask": None, "masked_fraction": footage.masked_fraction}
    if footage.mask is not None:
        cv2.imwrite(str(folder / "mask.png"), footage.mask)
        meta["mask"] = "mask.png"
    return meta


def _analysis_mask(footage: Footage | None, width: int) -> np.ndarray | None:
    if footage is None or footage.mask is None:
        return None
    m = footage.mask
    if m.shape[1] > width:
        m = cv2.resize(m, (width, round(m.shape[0] * width / m.shape[1])), interpolation=cv2.INTER_AREA)
    return np.where(m == 255, 255, 0).astype(np.uint8)


def gnss_track(fixes: list[tuple[float, float, float, float]], smooth_s: float = 1.0):
    """t_s -> smoothed (east, north) metres from the fixes (a running mean over `smooth_s`), or None."""
    if len(fixes) < 2:
        return None
    t, lat, lon, _ = (np.array(c, dtype=float) for c in zip(*sorted(fixes)))
    east, north = gnss_to_local(lat, lon, lat[0], lon[0])
    rate = (len(t) - 1) / max(t[-1] - t[0], 1e-9)
    k = max(1, int(round(smooth_s * rate)))
    kernel = np.ones(k) / k
    pad = k // 2
    e = np.convolve(np.pad(east, (pad, k - 1 - pad), mode="edge"), kernel, "valid")
    n = np.convolve(np.pad(north, (pad, k - 1 - pad), mode="edge"), kernel, "valid")
    return lambda ts: np.array([np.interp(ts, t, e), np.interp(ts, t, n)])


def _track_length(track, t0: float, t1: float) -> float:
    pts = np.array([track(t) for t in np.linspace(t0, t1, 50)])
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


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
