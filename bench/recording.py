"""Recording benchmark: how long a 300-keyframe survey's recording takes to open in the viewer (the target:
under 10 s in the web viewer on this machine), its size and entity count.

    python -m bench.recording [--keyframes 300] [--points 600000] [--work DIR] [--data ../shared/data]

The recording is made through the real code paths, in the survey flow's order: into a store session's
recorder what the survey stages log (sfm's sparse cloud and path in its own frame, dense's depth maps on
`sfm/camera`, scale's keyframes with their pinholes on `camera`), the keyframe images taken from the real
walk video in the data folder (a generated picture where it is missing), then the potholes pipeline on a
generated road (clouds, tile planes, outlines, heatmap, tables). It is then opened in the native viewer, headless, drawing with the
machine's Vulkan adapter (Mesa's lavapipe, software, without a GPU; bench/viewer.py), and timed to the
first frame drawn in full. Without a viewer that can draw here the table says so and the bench skips.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
WALK = "pothole_videos/damaged_road_walk_prabhakarsharma.mp4"
W, H, FX = 640, 360, 500.0


def keyframe_images(data: Path, n: int):
    """n 640x360 RGB frames: the real walk video's, every 3rd frame, or a generated road picture each."""
    video = data / WALK
    if video.is_file():
        import av

        with av.open(str(video)) as box:
            for i, frame in enumerate(box.decode(video=0)):
                if i % 3 == 0:
                    yield frame.to_ndarray(format="rgb24")
                if i >= 3 * n:
                    return
    rng = np.random.default_rng(0)
    sky = np.linspace(200, 120, H // 2)[:, None, None] * np.ones((1, W, 3))
    while True:
        road = rng.normal(90, 18, (H - H // 2, W, 1)) * np.ones((1, 1, 3))
        yield np.clip(np.vstack([sky, road]), 0, 255).astype(np.uint8)


def road_depth(R: np.ndarray, t: np.ndarray, K: np.ndarray, shape=(H, W)) -> np.ndarray:
    """Depth (along the optical axis) of the plane z = 0 seen by camera x_cam = R x + t; 0 above the horizon."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    rays = np.linalg.inv(K) @ np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)])
    world = R.T @ rays  # ray directions in the world
    centre = -R.T @ t
    s = -centre[2] / world[2]
    return np.where((world[2] < 0) & (s < 60), s, 0.0).reshape(shape).astype(np.float32)


def make_recording(work: Path, keyframes: int, points: int, data: Path) -> tuple[Path, dict]:
    """A survey-sized recording in a store under `work`; returns its path and what went into it."""
    from flows import pipelines
    from flows.cli import main as cli
    from storage.runner import Session

    length = max(30.0, 0.5 * keyframes)  # a keyframe every half metre, as at 15 km/h and 8 keyframes/s
    road = work / "road"
    if not (road / "cloud.laz").exists():
        cli(["synth", "road", "--out", str(road), "--length", f"{length:g}", "--points", str(points), "--seed", "2"])
    K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1.0]])
    pitch = np.radians(-15.0)  # camera x right, y down, z forward; looking along +x, 15 degrees down
    forward = np.array([np.cos(pitch), 0.0, np.sin(pitch)])
    right = np.array([0.0, -1.0, 0.0])
    R = np.stack([right, np.cross(forward, right), forward])
    shutil.rmtree(work / "store", ignore_errors=True)  # a fresh store: cached steps would log nothing
    with Session.open(work / "store", survey_id="kf", survey_meta={"source": "bench.recording"}) as session:
        rec = session.recorder
        centres = np.c_[np.linspace(0.0, length, keyframes), np.full(keyframes, 3.5), np.full(keyframes, 1.6)]
        sfm_to_metric = np.diag([2.0, 2.0, 2.0, 1.0])  # the SfM frame at half scale
        rec.set_stage(100, "sfm")
        rec.frame("sfm", sfm_to_metric)
        rec.lines3d("sfm/camera/path", [centres / 2])
        rec.points("sfm/cloud/sparse", np.random.default_rng(1).uniform([0, 0, 0], [length / 2, 3.5, 0.05], (20_000, 3)))
        rec.set_stage(101, "scale")
        rec.lines3d("camera/path", [centres], colors=[(0, 160, 255)])
        for i, (centre, rgb) in enumerate(zip(centres, keyframe_images(data, keyframes))):
            t = -R @ centre
            rec.set_frame(3 * i)
            rec.camera("camera", K, (R, t), (W, H), image=rgb)
            if i % 2 == 0:  # dense's reference views
                rec.camera("sfm/camera", K, (R, t / 2), depth=road_depth(R, t, K) / 2)
        # then the pothole stages on the metric cloud, as in the survey flow (a viewer gets the data in this order)
        pipelines.run(session, pipelines.POTHOLES, {"input": road / "cloud.laz"}, {"pointcloud_import": {"units": "m"}})
    size = session.recording_path.stat().st_size
    return session.recording_path, {"keyframes": keyframes, "road_m": length, "cloud_points": points, "bytes": size}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=300)
    ap.add_argument("--points", type=int, default=600_000, help="points of the generated road cloud")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--recording", type=Path, default=None, help="time opening this .rrd instead of making one")
    ap.add_argument("--web", action="store_true", help="also time the web viewer in headless Chromium")
    ap.add_argument("--web-timeout", type=float, default=300.0, help="seconds to wait for the web viewer")
    args = ap.parse_args(argv)
    from bench.viewer import NoViewer, adapter_name, open_and_settle, open_viewer, view_reports
    from storage.recording import blueprint_views, entity_summary

    if args.recording:
        path, made = args.recording, {"bytes": args.recording.stat().st_size}
    else:
        work = args.work or Path(tempfile.mkdtemp(prefix="bench-recording-"))
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.process_time()
        path, made = make_recording(work, args.keyframes, args.points, args.data)
        made["make_cpu_s"] = time.process_time() - t0
    made["entities"] = len(entity_summary(path))
    made["views"] = len(blueprint_views(path))
    print(f"{path}")
    for k, v in made.items():
        print(f"  {k:<14} {v:.1f}" if isinstance(v, float) else f"  {k:<14} {v}")
    print(f"\nseconds to open {path.name} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print(f"| {'viewer: what':<64} | {'seconds':>7} | target |")
    print(f"|{'-' * 66}|{'-' * 9}|--------|")

    def row(name: str, seconds: float | None, target: str = "", note: str = "") -> None:
        shown = f"{seconds:7.1f}" if seconds is not None else f"{'-':>7}"
        print(f"| {name:<64} | {shown} | {target:>6} |{' ' + note if note else ''}", flush=True)

    try:
        with open_viewer() as viewer:
            adapter = adapter_name(viewer)
            timing = open_and_settle(viewer, [str(path)])
            reports = view_reports(viewer)
        row(f"native, headless ({adapter}): nothing left loading", timing["loaded"])
        row("native: first frame drawn in full (to one screenshot)", timing["settled"],
            note=f"view errors: {'; '.join(reports) or 'none'}")
    except NoViewer as e:
        print(f"skipped the native viewer: {e}")
    if args.web:
        from bench.webviewer import open_in_web_viewer

        try:
            web, png = open_in_web_viewer(path, timeout_s=args.web_timeout)
            shot = path.with_suffix(".web.png")
            shot.write_bytes(png)  # to see that what settled is the default view, not a welcome or error screen
            row("web (Chromium, SwiftShader WebGL): content drawn", web["drawn"], "< 10",
                note="within 2% of the pixels of the settled picture")
            row("web: drawn in full (then unchanged for 5 s)", web["settled"], "< 10", note=str(shot))
        except NoViewer as e:
            print(f"skipped the web viewer: {e}")
        except TimeoutError as e:  # SwiftShader on a loaded machine: no frame at all within the wait
            row("web (Chromium, SwiftShader WebGL): content drawn", None, "< 10",
                note=f"not within {args.web_timeout:.0f} s ({str(e)[:80]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
