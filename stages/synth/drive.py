"""A complete synthetic survey drive folder, the format `roadhealth survey DRIVE_DIR` reads.

    drive.json      survey_id, route_id, survey_date, camera_height_m, camera_pitch_deg, intrinsics, fps, files
    video.mp4       H.264 rendered video
    drive.mcap      the same frames as foxglove CompressedImage (JPEG) + LocationFix GNSS
    gnss.csv        t_s, lat, lon, alt of the camera (antenna at the camera), from a lat/lon origin
    poses.parquet   exact per-frame camera poses and intrinsics (truth)
    truth_potholes.parquet   the scene's pothole truth table
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from stages.synth.render import (
    VIEW_AHEAD_M,
    RenderParams,
    camera_poses,
    intrinsics,
    render_frames,
    video_intrinsics,
    write_video,
)
from stages.synth.road import RoadParams
from storage.atomic import write_bytes_atomic
from storage.mcap_io import GnssFix, local_to_gnss, write_drive_mcap
from storage.tables import write_table


@dataclass(frozen=True)
class DriveParams:
    survey_id: str = "synth-0"
    route_id: str = "synth-route"
    survey_date: str = "2026-01-15"
    origin_lat: float = 52.0
    origin_lon: float = 5.0
    origin_alt: float = 10.0
    gnss_rate_hz: float = 10.0
    gnss_sigma_m: float = 0.3  # noise on the fixes (horizontal; 1.5x vertical), metres
    write_mcap: bool = True
    jpeg_quality: int = 92
    render: RenderParams = field(default_factory=RenderParams)


def road_for(render: RenderParams, **road) -> RoadParams:
    """The generator's road (`road`: RoadParams options), lengthened where the drive would otherwise see its
    end (a longer road spreads the same number of each feature over its length)."""
    p = RoadParams(**road)
    need = render.start_s + render.speed_mps * render.duration_s + VIEW_AHEAD_M - p.margin_m
    return p if need <= p.length_m else replace(p, length_m=float(math.ceil(need)))


def gnss_fixes(poses: list[dict], p: DriveParams) -> list[GnssFix]:
    """Camera positions at the GNSS rate as lat/lon/alt; world x is east, y is north."""
    t = np.array([r["t_s"] for r in poses])
    ts = np.arange(0.0, t[-1] + 1e-9, 1.0 / p.gnss_rate_hz)
    xyz = np.array([[r["cx"], r["cy"], r["cz"]] for r in poses])
    x, y, z = (np.interp(ts, t, xyz[:, k]) for k in range(3))
    if p.gnss_sigma_m > 0:
        rng = np.random.default_rng(p.render.seed + 7)
        x = x + rng.normal(0, p.gnss_sigma_m, len(x))
        y = y + rng.normal(0, p.gnss_sigma_m, len(y))
        z = z + rng.normal(0, 1.5 * p.gnss_sigma_m, len(z))
    lat, lon = local_to_gnss(x, y, p.origin_lat, p.origin_lon)
    return [GnssFix(float(a), float(b), float(c), float(d + p.origin_alt)) for a, b, c, d in zip(ts, lat, lon, z)]


def _prefetch(items, depth: int):
    """Iterate `items` in a background thread, up to `depth` ahead; its exceptions re-raise here."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def work():
        try:
            for item in items:
                if stop.is_set():
                    return
                q.put(item)
            q.put(done)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            q.put(e)

    th = threading.Thread(target=work, daemon=True)
    th.start()
    try:
        while (item := q.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while th.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                th.join(0.05)


def write_drive(scene, out_dir: str | Path, p: DriveParams | None = None) -> dict:
    """Render the drive and write the folder; returns timings in seconds per output."""
    p = p or DriveParams()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    poses = camera_poses(scene, p.render)
    jpegs: list[tuple[float, bytes]] = []

    timings["jpeg_s"] = 0.0

    def frames():  # rendering runs in a thread ahead of the encoders (both cores busy)
        for t_s, rgb in _prefetch(render_frames(scene, p.render, poses, timings), depth=4):
            if p.write_mcap:
                t1 = time.perf_counter()
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, p.jpeg_quality])
                jpegs.append((t_s, buf.tobytes()))
                timings["jpeg_s"] += time.perf_counter() - t1
            yield rgb

    write_video(out / "video.mp4", frames(), p.render.fps, p.render.crf, timings)
    timings["render_video_s"] = time.perf_counter() - t0
    write_table(out / "poses.parquet", poses, meta={"intrinsics": intrinsics(p.render), "frame": "world",
                                                    "units": "m", "render": asdict(p.render)})
    fixes = gnss_fixes(poses, p)
    with open(out / "gnss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "lat", "lon", "alt"])
        w.writerows([[f"{fx.t_s:.3f}", f"{fx.lat:.9f}", f"{fx.lon:.9f}", f"{fx.alt:.3f}"] for fx in fixes])
    if p.write_mcap:
        t1 = time.perf_counter()
        write_drive_mcap(out / "drive.mcap", jpegs, fixes)
        timings["mcap_s"] = time.perf_counter() - t1
    write_table(out / "truth_potholes.parquet", scene.truth_table())
    drive = {"survey_id": p.survey_id, "route_id": p.route_id, "survey_date": p.survey_date,
             "camera_height_m": p.render.camera_height_m, "camera_pitch_deg": p.render.pitch_deg,
             "intrinsics": video_intrinsics(p.render),
             "fps": p.render.fps, "source": "video.mp4", "mcap": "drive.mcap" if p.write_mcap else None,
             "gnss": "gnss.csv", "gnss_origin": {"lat": p.origin_lat, "lon": p.origin_lon, "alt": p.origin_alt},
             "truth": {"poses": "poses.parquet", "potholes": "truth_potholes.parquet"},
             "scene": asdict(scene.params) if hasattr(scene, "params") else {}}
    write_bytes_atomic(out / "drive.json", json.dumps(drive, indent=2, default=str).encode())
    timings["total_s"] = time.perf_counter() - t0
    return timings
