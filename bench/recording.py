"""Recording benchmark: how long a 300-keyframe survey's recording takes to open in the viewer (the target:
under 10 s in the web viewer on this machine), its size and entity count.

    python -m bench.recording [--keyframes 300] [--points 600000] [--work DIR] [--data ../shared/data]
                              [--recording FILE.rrd] [--no-native] [--web [--via grpc|http]]

The recording is made through the real code paths, in the survey flow's order: into a store session's
recorder what the survey stages log (sfm's sparse cloud and path in its own frame, dense's depth maps on
`sfm/camera`, scale's keyframes with their pinholes on `camera`), the keyframe images taken from the real
walk video in the data folder (a generated picture where it is missing), then the potholes pipeline on a
generated road (clouds, tile planes, outlines, heatmap, tables). It is then opened in the native viewer, headless, drawing with the
machine's Vulkan adapter (Mesa's lavapipe, software, without a GPU; bench/viewer.py), and timed to the
first frame drawn in full. Without a viewer that can draw here the table says so and the bench skips.

With --web, an empty recording (the viewer's own start-up) and the survey's are each opened twice in the web
viewer in headless Chromium (SwiftShader WebGL; bench/webviewer.py): cold (a new profile) and warm (a second
browser on that profile), with where the time went from the DevTools events (page, the viewer's wasm
downloaded and started, the recording's bytes received, the content drawn), the frames the viewer drew
until then and the browser's CPU seconds from its first picture until then.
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


WEB_COLUMNS = {"load": "load", "page_loaded": "page", "wasm_downloaded": "wasm got", "wasm_started": "wasm run",
               "data_first": "data 1st", "data_last": "data end", "drawn": "drawn", "settled": "settled",
               "frames": "frames", "frame_median_s": "s/frame", "cpu": "CPU s"}


def web_table(path: Path, via: str, timeout_s: float) -> None:
    """Time the web viewer on an empty recording and on `path`, cold and warm, and print where the time went:
    seconds from the navigation to each step (bench.webviewer.phases), frames drawn until the content was
    and the median time of one, the browser's CPU seconds until then."""
    from bench.viewer import NoViewer
    from bench.webviewer import cold_and_warm, empty_recording

    print(f"\nweb viewer (headless Chromium, SwiftShader WebGL), via {via}; seconds from the navigation, target "
          f"drawn < 10 s; load: the 1-min load average at the start, on {os.cpu_count()} cores")
    print("| recording | open | " + " | ".join(WEB_COLUMNS.values()) + " | wasm cached |")
    print("|---|---|" + "---:|" * len(WEB_COLUMNS) + "---|")
    empty = empty_recording(Path(tempfile.mkdtemp(prefix="bench-recording-")) / "empty.rrd")
    for rec in (empty, path):
        try:
            opens = cold_and_warm(rec, via, timeout_s)
        except NoViewer as e:
            print(f"skipped the web viewer: {e}")
            return
        except TimeoutError as e:  # SwiftShader on a loaded machine: no frame at all within the wait
            print(f"| {rec.name} | - | not within {timeout_s:.0f} s ({str(e)[:80]}) |")
            continue
        for which, t, png in opens:
            t["cpu"] = sum(v for k, v in t.items() if k.startswith("cpu_"))
            shot = rec.with_suffix(f".web-{which}.png")
            shot.write_bytes(png)  # to see that what settled is the default view, not a welcome or error screen
            cells = [f"{t[k]:.2f}" if isinstance(t.get(k), float) else str(t.get(k, "-")) for k in WEB_COLUMNS]
            print(f"| {rec.name} | {which} | " + " | ".join(cells) + f" | {t.get('wasm_from_cache', '-')} |",
                  flush=True)
    print(f"(settled pictures: {path.with_suffix('.web-cold.png')} and beside it)")


def native_table(path: Path) -> None:
    """Time the native viewer, headless, on `path` and print it (or why it was skipped)."""
    from bench.viewer import NoViewer, adapter_name, open_and_settle, open_viewer, view_reports

    print(f"\nseconds to open {path.name} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print(f"| {'viewer: what':<64} | {'seconds':>7} |")
    print(f"|{'-' * 66}|{'-' * 9}|")
    try:
        with open_viewer() as viewer:
            adapter = adapter_name(viewer)
            timing = open_and_settle(viewer, [str(path)])
            reports = view_reports(viewer)
    except NoViewer as e:
        print(f"skipped the native viewer: {e}")
        return
    print(f"| {f'native, headless ({adapter}): nothing left loading':<64} | {timing['loaded']:7.1f} |")
    print(f"| {'native: first frame drawn in full (to one screenshot)':<64} | {timing['settled']:7.1f} | "
          f"view errors: {'; '.join(reports) or 'none'}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=300)
    ap.add_argument("--points", type=int, default=600_000, help="points of the generated road cloud")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--recording", type=Path, default=None, help="time opening this .rrd instead of making one")
    ap.add_argument("--web", action="store_true", help="also time the web viewer in headless Chromium")
    ap.add_argument("--web-timeout", type=float, default=300.0, help="seconds to wait for the web viewer")
    ap.add_argument("--via", choices=("grpc", "http"), default="grpc",
                    help="how the web viewer gets the .rrd: rerun's gRPC proxy (as `roadhealth open --web`) or a "
                         "static file over plain HTTP")
    ap.add_argument("--no-native", action="store_true", help="skip the native viewer")
    args = ap.parse_args(argv)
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
    if not args.no_native:
        native_table(path)
    if args.web:
        web_table(path, args.via, args.web_timeout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
