"""Survey benchmark: rendered drives with exact truth through ingest -> SfM -> dense -> scale -> potholes,
plus the real samples in ../shared/data. Prints the figures of the survey's target table (not pass/fail).

    .venv/bin/python -m bench.survey [--sizes 640x360,1280x720] [--duration 10] [--seed 0] [--real]
        [--no-potholes] [--work DIR (a drive rendered there before is reused)] [--trap footage ...]

Each size runs twice: with the drive's intrinsics, and as a bare video (`bare`: no intrinsics, so SfM takes
the focal length from the mounting pitch; --no-bare skips it). --trap renders the drive with one of the
generator's traps of real footage as well (TRAPS: a skyline at infinity over a forward drive, letterbox bars with a watermark in them, both, water mirroring the sky in
potholes (under a blue sky, or an overcast one: `overcast`, grey water as in the real walk clip), low-contrast
asphalt, a bonnet in view, camera-shake blur, a nearly level dash cam), judged against the same truth.

Road coverage (road_coverage) is the issue's figure: of the road within 8 m of the camera path that a registered
camera had in its picture (a rendered drive: the truth's carriageway; a real clip: everything within 8 m, its
road's width unknown), the share of 10 cm cells holding points, after dense, clean and road_isolate, so the
stage that loses road shows; road_cover_3m is the older lane figure (3 m either side, first to last camera).
phase_*: how repeatable the calls are (grid_phase_figures): the pothole stages again with the grid moved by a
quarter cell, as two surveys of one road never share a grid.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from stages.geometry.transform import umeyama
from stages.survey.sfm import camera_matrices
from storage.mcap_io import gnss_to_local
from storage.pointcloud import read_cloud
from storage.tables import read_rows

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# render options of the generator's real-footage traps (stages.synth.render.RenderParams)
TRAPS = {"skyline": {"backdrop": True},
         "letterbox": {"letterbox_px": 60, "watermark": "(c) RoadCam 2026-12-15 12:04:33"},
         "footage": {"backdrop": True, "letterbox_px": 60, "watermark": "(c) RoadCam 2026-12-15 12:04:33"},
         # water mirroring the sky in four of the deep potholes (two of them >= 40 mm, >= 0.3 m, in view of a 10 s
         # drive from s = 10 m: it ends at 60 m, the road at 70)
         "water": {"water_mirror": True, "start_s": 10.0},
         # the same under an overcast sky: the water mirrors grey, as the real walk clip's pools do
         "overcast": {"water_mirror": True, "overcast": True, "start_s": 10.0},
         # worn grey asphalt: its grain at 30% of the contrast (the real 15-frame sequence's road looks so)
         "lowcontrast": {"asphalt_contrast": 0.3},
         "bonnet": {"bonnet_px": 54},  # the car's bonnet over the bottom 15% of the picture
         "blur": {"shake_blur_px": 9.0},  # camera shake smearing one frame in four
         # a dash cam looking nearly level (3 degrees down): with -p sfm.use_known_intrinsics=false its focal
         # comes from its height and the GNSS path, its pitch too small to give it
         "level": {"pitch_deg": -3.0}}
# road options of the traps (stages.synth.road.RoadParams), beside the rendering's
TRAP_ROADS = {"water": {"n_water": 4}, "overcast": {"n_water": 4}}


def _pose_points(rows: list[dict]) -> np.ndarray:
    """Camera centres plus points 1 m ahead and 1 m up of each: fixes roll about a straight track."""
    out = []
    for r in rows:
        _, R, t = camera_matrices(r)
        c = -R.T @ t
        out += [c, c + R[2], c - R[1]]
    return np.array(out)


def align_to_truth(cams: list[dict], truth_by_frame: dict[int, dict], frames: list[dict], with_scale: bool):
    """Similarity (or rigid) from reconstructed metric cameras to the true poses of the same frames."""
    frame_of = {f["keyframe"]: f["frame_index"] for f in frames}
    truth = [truth_by_frame[frame_of[c["keyframe"]]] for c in cams]
    return umeyama(_pose_points(cams), _pose_points(truth), with_scale=with_scale)


def road_height_errors(scene, xyz_world: np.ndarray) -> np.ndarray:
    """z - true ground height for reconstructed points on the carriageway (not on water)."""
    on = scene.road_mask(xyz_world[:, 0], xyz_world[:, 1])
    water = np.isfinite(scene.water_surface(xyz_world[on, 0], xyz_world[on, 1]))
    pts = xyz_world[on][~water]
    return pts[:, 2] - scene.height(pts[:, 0], pts[:, 1])


def evaluate_drive(drive: Path, results: dict) -> dict:
    """Figures of one reconstructed synthetic drive against its truth."""
    from stages.synth.road import RoadParams, make_road

    meta = json.loads((drive / "drive.json").read_text())
    scene = make_road(RoadParams(**{k: v for k, v in meta["scene"].items() if k in RoadParams.__dataclass_fields__}))
    truth = {r["frame"]: r for r in read_rows(drive / "poses.parquet")}
    frames = read_rows(results["ingest"].outputs["frames"].path)
    cams = read_rows(results["scale"].outputs["cameras"].path)
    cams = [c for c in cams if c["model"] == 0]
    s, R, t = align_to_truth(cams, truth, frames, with_scale=True)
    _, Rr, tr = align_to_truth(cams, truth, frames, with_scale=False)
    cloud = read_cloud(results["scale"].outputs["cloud"].path)
    err_rigid = road_height_errors(scene, cloud.xyz @ Rr.T + tr)
    err_sim = road_height_errors(scene, s * cloud.xyz @ R.T + t)
    centres = np.array([[c["cx"], c["cy"], c["cz"]] for c in cams])
    frame_of = {f["keyframe"]: f["frame_index"] for f in frames}
    true_c = np.array([[truth[frame_of[c["keyframe"]]][k] for k in ("cx", "cy", "cz")] for c in cams])
    pos_err = np.linalg.norm(s * centres @ R.T + t - true_c, axis=1)
    sfm_m = results["sfm"].metrics
    return {
        "keyframes": sfm_m["keyframes"], "registered_pct": 100 * sfm_m["registered_fraction"],
        "mapping": sfm_m.get("mapping"), "focal_err_pct": 100 * (cams[0]["fx"] / truth[frames[0]["frame_index"]]["fx"] - 1),
        "off_road_keyframes": sfm_m.get("off_road_keyframes", 0), "n_models": sfm_m["n_models"],
        "scale_err_pct": 100 * (1 / s - 1), "scale_unc_pct": 100 * results["scale"].metrics["scale_rel_uncertainty"],
        "cam_pos_rms_mm": 1000 * float(np.sqrt((pos_err ** 2).mean())),
        "road_pts": len(err_rigid),
        "height_rms_mm": _rms_mm(err_rigid), "height_med_abs_mm": 1000 * float(np.median(np.abs(err_rigid))),
        "height_rms_sim3_mm": _rms_mm(err_sim),
        "dense_points": results["dense"].metrics["dense_points"],
    }


def _rms_mm(e: np.ndarray) -> float:
    return 1000 * float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")


def _in_truth_frame(found: list[dict], drive: Path, results: dict) -> np.ndarray:
    """(N, 2) centres of reported potholes in the generator's frame (the cameras aligned rigidly to the truth)."""
    cams = [c for c in read_rows(results["scale"].outputs["cameras"].path) if c["model"] == 0]
    frames = read_rows(results["ingest"].outputs["frames"].path)
    truth_poses = {r["frame"]: r for r in read_rows(drive / "poses.parquet")}
    _, R, t = align_to_truth(cams, truth_poses, frames, with_scale=False)
    xyz = np.array([[f.get("x", np.nan), f.get("y", np.nan), f.get("z", 0.0)] for f in found]).reshape(-1, 3)
    return (xyz @ R.T + t)[:, :2]


def _near(tp: dict, xy: np.ndarray) -> np.ndarray:
    """Distances of `xy` to a true pothole's centre, and whether each is within half its diameter (>= 0.2 m)."""
    d = np.hypot(xy[:, 0] - tp["x"], xy[:, 1] - tp["y"])
    return d, d < max(0.5 * tp["diameter_m"], 0.2)


def _matches(truth: list[dict], found: list[dict], xy: np.ndarray) -> list[tuple[dict, dict | None]]:
    """Each true pothole with the nearest reported one whose centre (`xy`, in the true frame) lies within half
    its diameter (at least 0.2 m), or None."""
    out = []
    for tp in truth:
        d, ok = _near(tp, xy)
        out.append((tp, found[int(np.argmin(np.where(ok, d, np.inf)))] if ok.any() else None))
    return out


def pothole_figures(drive: Path, results: dict) -> dict:
    """Recall and max-depth error of potholes >= 40 mm deep and >= 0.3 m across, detected from video, and the
    GNSS georeference of those found against the generator's map."""
    if "potholes" not in results:
        return {}
    true_potholes = [r for r in read_rows(drive / "truth_potholes.parquet") if r["is_pothole"]]
    truth = [r for r in true_potholes if not r["water_filled"] and r["max_depth_m"] >= 0.04 and r["diameter_m"] >= 0.3]
    found = read_rows(results["distresses"].outputs["potholes"].path)
    if not truth:
        return {"potholes_truth": 0}
    xy = _in_truth_frame(found, drive, results)
    pairs = [(tp, f) for tp, f in _matches(truth, found, xy) if f is not None]
    depth_err = [abs(f.get("max_depth_m", np.nan) - tp["max_depth_m"]) for tp, f in pairs]
    # precision: a reported pothole is true when it lies on any true pothole (of any size, water-filled or not)
    on_one = np.zeros(len(found), bool)
    for tp in true_potholes:
        on_one |= _near(tp, xy)[1]
    origin = json.loads((drive / "drive.json").read_text()).get("gnss_origin")
    map_err = []
    for tp, f in pairs:
        if origin and f.get("lat") is not None:
            east, north = gnss_to_local(f["lat"], f["lon"], origin["lat"], origin["lon"])
            map_err.append(float(np.hypot(east - tp["x"], north - tp["y"])))
    return {"potholes_truth": len(truth), "potholes_found": len(found), "recall": len(pairs) / len(truth),
            "found_on_a_true_pothole": int(on_one.sum()),
            "precision": float(on_one.mean()) if len(found) else float("nan"),
            "max_depth_err_med_mm": 1000 * float(np.median(depth_err)) if depth_err else float("nan"),
            **({"latlon_err_med_m": float(np.median(map_err)), "latlon_err_max_m": float(np.max(map_err))}
               if map_err else {})}


def water_figures(drive: Path, results: dict, ahead_m: float = 8.0) -> dict:
    """Water-filled potholes (>= 40 mm, >= 0.3 m) within `ahead_m` ahead of the registered cameras: how many are
    reported as potholes, how many of those with water_filled, and the reported depth against the true one
    (a lower bound: the water hides the floor; deeper than the truth would be a false hole)."""
    if "distresses" not in results:
        return {}
    frames = {f["keyframe"]: f["frame_index"] for f in read_rows(results["ingest"].outputs["frames"].path)}
    poses = {r["frame"]: r for r in read_rows(drive / "poses.parquet")}
    seen = [poses[frames[c["keyframe"]]]["s_m"] for c in read_rows(results["scale"].outputs["cameras"].path)
            if c["model"] == 0]
    truth = [r for r in read_rows(drive / "truth_potholes.parquet")
             if r["is_pothole"] and r["water_filled"] and r["max_depth_m"] >= 0.04 and r["diameter_m"] >= 0.3
             and min(seen) <= r["s"] <= max(seen) + ahead_m]
    if not truth:
        return {}
    found = read_rows(results["distresses"].outputs["potholes"].path)
    pairs = [(tp, f) for tp, f in _matches(truth, found, _in_truth_frame(found, drive, results)) if f is not None]
    return {"water_truth": len(truth), "water_found": len(pairs),
            "water_flagged": sum(bool(f.get("water_filled")) for _, f in pairs),
            "water_depth_mm": " ".join(f"{1000 * f['max_depth_m']:.0f}/{1000 * tp['max_depth_m']:.0f}"
                                       for tp, f in pairs),
            "water_deeper_than_truth": sum(f["max_depth_m"] > tp["max_depth_m"] + 0.01 for tp, f in pairs)}


def truth_road(drive: Path, results: dict):
    """The rendered road's carriageway as a function of levelled points (the coverage figures' `on_road`)."""
    from stages.geometry.transform import apply, invert
    from stages.potholes.road_grid import read_transform
    from stages.synth.road import RoadParams, make_road

    meta = json.loads((drive / "drive.json").read_text())
    scene = make_road(RoadParams(**{k: v for k, v in meta["scene"].items() if k in RoadParams.__dataclass_fields__}))
    cams = [c for c in read_rows(results["scale"].outputs["cameras"].path) if c["model"] == 0]
    _, R, t = align_to_truth(cams, {r["frame"]: r for r in read_rows(drive / "poses.parquet")},
                             read_rows(results["ingest"].outputs["frames"].path), with_scale=False)
    back = invert(read_transform(results["level"].outputs["transform"].path))

    def on_road(levelled: np.ndarray) -> np.ndarray:
        world = apply(back, levelled) @ R.T + t
        return scene.road_mask(world[:, 0], world[:, 1])

    return on_road


def _rendered(drive: Path, render, road) -> bool:
    """True when `drive` already holds this rendering of this road (a --work folder reused between runs)."""
    from dataclasses import asdict

    from storage.tables import table_meta

    try:
        scene = json.loads((drive / "drive.json").read_text()).get("scene") or {}
        rendered = table_meta(drive / "poses.parquet").get("render") or {}
        # options added to the generator since a drive was rendered had their defaults then
        defaults = [json.loads(json.dumps(asdict(type(x)()))) for x in (road, render)]
        return ({**defaults[0], **scene} == json.loads(json.dumps(asdict(road)))
                and {**defaults[1], **rendered} == json.loads(json.dumps(asdict(render))))
    except (OSError, ValueError):
        return False


def coverage_cells(path: np.ndarray, reach_m: float, half_width_m: float, past_last: bool = True,
                   cell_m: float = 0.1):
    """The 10 cm cells of the road a coverage figure counts, around a camera path (N, 2) in the levelled
    frame: within `reach_m` of the path, not behind its first camera (a forward camera never saw that) nor,
    without `past_last`, beyond its last, and within `half_width_m` of it across the road (the road's half
    width where its edges are known, else the reach). Returns (origin, cells shape, mask of counted cells)."""
    from scipy.spatial import cKDTree

    lo, hi = path.min(0) - reach_m, path.max(0) + reach_m
    n = np.ceil((hi - lo) / cell_m).astype(int)
    centres = (lo + cell_m * (np.stack(np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij"), -1) + 0.5)
               ).reshape(-1, 2)
    dense_path = np.concatenate([np.linspace(a, b, 20) for a, b in zip(path[:-1], path[1:])]) if len(path) > 1 else path
    dist, nearest = cKDTree(dense_path).query(centres)
    length = float(np.linalg.norm(path[-1] - path[0]))
    heading = (path[-1] - path[0]) / max(length, 1e-9)
    along = (centres - path[0]) @ heading
    d = centres - dense_path[nearest]
    across = np.abs(heading[0] * d[:, 1] - heading[1] * d[:, 0])
    counted = (dist <= reach_m) & (along >= 0) & (across <= half_width_m)
    return lo, n, counted & (past_last | (along <= length))


def cell_share(xy: np.ndarray, lo: np.ndarray, n: np.ndarray, counted: np.ndarray, cell_m: float = 0.1) -> float:
    """Share of the counted cells holding at least one of the points xy."""
    ij = np.floor((xy - lo) / cell_m).astype(int)
    ok = ((ij >= 0) & (ij < n)).all(1)
    has = np.zeros(n, bool)
    has[ij[ok, 0], ij[ok, 1]] = True
    return float(has.reshape(-1)[counted].mean()) if counted.any() else float("nan")


def in_view(cams: list[dict], xyz: np.ndarray, reach_m: float) -> np.ndarray:
    """Which points (metric frame of `cams`) lie in the picture of at least one camera, within `reach_m` of it."""
    seen = np.zeros(len(xyz), bool)
    for c in cams:
        K, R, t = camera_matrices(c)
        cam = xyz @ R.T + t
        z = np.maximum(cam[:, 2], 1e-9)
        u, v = K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]
        seen |= ((cam[:, 2] > 0) & (u >= 0) & (u < c["width"]) & (v >= 0) & (v < c["height"])
                 & (np.linalg.norm(cam, axis=1) <= reach_m))
    return seen


def road_coverage(results: dict, road_half_width_m: float | None = None, reach_m: float = 8.0,
                  lane_m: float = 3.0, on_road=None) -> dict:
    """Isolated road area, and the share of the road's 10 cm cells that hold road points, at each stage that
    can lose road (the metric dense cloud near the road plane, after clean, after road_isolate):

    * road_cover_8m: the issue's target, the road within `reach_m` of the camera path (coverage_cells;
      across the road at most `road_half_width_m`: where the clip's road width is unknown, the reach; with
      `on_road`, a function of levelled (N, 3) points, only the cells it says are on the road: a rendered
      drive's truth), of it only what a registered camera had in its picture within `reach_m` (the ground
      beside the first cameras was never seen);
    * road_cover_3m: the older, narrower figure: within `lane_m` of the path, between its first and last camera.
    """
    from stages.geometry.transform import apply, invert
    from stages.potholes.road_grid import read_transform

    if "road_isolate" not in results:
        return {}
    T = read_transform(results["level"].outputs["transform"].path)
    cams = [c for c in read_rows(results["scale"].outputs["cameras"].path) if c["model"] == 0]
    path = apply(T, np.array([[c["cx"], c["cy"], c["cz"]] for c in cams]))[:, :2]
    clouds = {"dense": results["scale"].outputs["cloud"], "clean": results["clean"].outputs["cloud"],
              "road": results["road_isolate"].outputs["cloud"]}
    levelled = {k: apply(T, read_cloud(a.path).xyz) for k, a in clouds.items()}
    levelled = {k: (v[np.abs(v[:, 2]) <= 0.3] if k != "road" else v)[:, :2] for k, v in levelled.items()}
    out = {"road_area_m2": results["road_isolate"].metrics.get("road_area_m2"),
           "path_m": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())}
    wide = coverage_cells(path, reach_m, reach_m if road_half_width_m is None else road_half_width_m)
    lane = coverage_cells(path, lane_m, lane_m, past_last=False)
    lo, n, counted = wide
    xy = (lo + 0.1 * (np.stack(np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij"), -1) + 0.5)
          ).reshape(-1, 2)[counted]
    ground = np.column_stack([xy, np.zeros(len(xy))])
    keep = in_view(cams, apply(invert(T), ground), reach_m)
    if on_road is not None:
        keep &= on_road(ground)
    counted[np.flatnonzero(counted)] = keep
    for name, (lo, n, counted) in ((f"{reach_m:g}m", wide), (f"{lane_m:g}m", lane)):
        for stage, xy in levelled.items():
            key = f"road_cover_{name}_pct" if stage == "road" else f"{stage}_cover_{name}_pct"
            out[key] = 100 * cell_share(xy, lo, n, counted)
    return out


# quarter cells: the potholes stage's own phases are half cells apart (PotholeParams.grid_phases), so a shift
# by half a cell would give it the same grids again
PHASES = ((0.0, 0.0), (0.25, 0.0), (0.0, 0.25), (0.25, 0.25))


def grid_phase_figures(results: dict, work: Path, overrides: dict, phases=PHASES) -> dict:
    """How repeatable the calls are: the potholes and distresses stages again on the same road with the
    levelled frame moved by a quarter cell along and across (the grid's phase, which two surveys of one road
    never share). Of the calls at phase 0, the share found at every phase, and the median over them of the
    max depth's spread."""
    from flows import pipelines
    from flows.pipelines import SURVEY

    cell = results["potholes"].metrics["cell_m"]
    level = json.loads(Path(results["level"].outputs["transform"].path).read_text())
    road = {k: pipelines.given(**{name: a.path for name, a in results[k].outputs.items()})
            for k in ("road_isolate", "tiles", "plane_fit")}
    runs = []
    for k, (fx, fy) in enumerate(phases):
        m = np.array(level["input_to_level"])
        m[0, 3] += fx * cell
        m[1, 3] += fy * cell
        folder = work / f"phase_{k}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "transform.json").write_text(json.dumps({**level, "input_to_level": m.tolist()}))
        # the declared pothole steps from the road on, the levelled frame moved
        res = pipelines.run(pipelines.PlainRunner(folder), SURVEY, {}, overrides,
                            done={**road, "level": pipelines.given(transform=folder / "transform.json")},
                            steps=SURVEY.between(after="plane_fit", until="distresses"))
        runs.append(read_rows(res["distresses"].outputs["potholes"]))
    spread, stable = [], 0
    for p in runs[0]:
        depths = [q["max_depth_m"] for r in runs for q in r
                  if np.hypot(q["x"] - p["x"], q["y"] - p["y"]) < max(0.5 * p["diameter_m"], 0.1)]
        stable += len(depths) >= len(runs)
        spread.append(1000 * float(np.ptp(depths)))
    return {"phase_calls": " ".join(str(len(r)) for r in runs),
            "phase_stable_pct": 100 * stable / max(len(runs[0]), 1),
            "phase_depth_spread_med_mm": float(np.median(spread)) if spread else float("nan")}


def run_synthetic(width: int, height: int, duration: float, potholes: bool, work: Path, overrides: list[str],
                  seed: int = 0, trap: str = "", bare: bool = False) -> dict:
    """One rendered drive through the survey flow; `bare`: as a bare video's user runs it, without the drive's
    intrinsics (its camera height and pitch as the flags give them)."""
    from flows.pipelines import SURVEY, parse_params
    from flows.survey import run_survey
    from stages.synth.drive import DriveParams, road_for, write_drive
    from stages.synth.render import RenderParams
    from stages.synth.road import make_road
    from storage.runner import Session

    drive = work / f"drive_{width}x{height}" if seed == 0 else work / f"drive_{width}x{height}_seed{seed}"
    drive = drive.with_name(f"{drive.name}_{trap}") if trap else drive
    render = RenderParams(width=width, height=height, duration_s=duration, seed=seed, **TRAPS.get(trap, {}))
    road = road_for(render, seed=seed, **TRAP_ROADS.get(trap, {}))
    row = {"input": f"synthetic {width}x{height} {duration:g}s seed {seed}" + (f" trap {trap}" if trap else "")
                    + (" bare: no intrinsics, pitch and height given" if bare else "")}
    overrides = overrides + ["sfm.use_known_intrinsics=false"] if bare else overrides
    if _rendered(drive, render, road):
        row["render_s"] = "reused"
    else:
        row["render_s"] = write_drive(make_road(road), drive, DriveParams(render=render))["render_video_s"]
    t0 = time.perf_counter()
    store = work / f"store_{drive.name.removeprefix('drive_')}{'_bare' if bare else ''}"
    with Session.open(store, survey_id=f"bench-{width}", flow="bench") as session:
        results = run_survey(session, drive, parse_params(SURVEY, overrides), until=None if potholes else "scale")
    row["total_s"] = time.perf_counter() - t0
    survey_steps = [s.name for s in SURVEY.between(until="scale")]
    row.update({f"{k}_s": results[k].seconds for k in survey_steps})
    if potholes:  # the pothole stages (clean .. heatmap) and the flow's own overhead
        row["potholes_s"] = row["total_s"] - sum(results[k].seconds for k in survey_steps)
    row.update(evaluate_drive(drive, results))
    row.update(pothole_figures(drive, results))
    row.update(water_figures(drive, results))
    row.update(road_coverage(results, on_road=truth_road(drive, results)) if potholes else {})
    row.update(grid_phase_figures(results, work / f"grid_phase_{store.name}", parse_params(SURVEY, overrides))
               if potholes else {})
    return row


def run_real(name: str, source: Path, work: Path, overrides: list[str], compare=None, **params) -> dict:
    """Ingest -> SfM -> dense (no truth) on a real sample: registered frames, dense points."""
    from flows.pipelines import SURVEY, parse_params
    from flows.survey import run_survey
    from storage.runner import Session

    o = parse_params(SURVEY, [f"{k}={v}" for k, v in params.items()] + overrides)
    t0 = time.perf_counter()
    row = {"input": name}
    try:
        with Session.open(work / f"store_{name}", survey_id=name, flow="bench") as session:
            results = run_survey(session, source, o, until="dense")
        row.update({f"{k}_s": r.seconds for k, r in results.items()})
        row.update(registered_pct=100 * results["sfm"].metrics["registered_fraction"],
                   keyframes=results["sfm"].metrics["keyframes"], n_models=results["sfm"].metrics["n_models"],
                   off_road_keyframes=results["sfm"].metrics.get("off_road_keyframes", 0),
                   dense_points=results["dense"].metrics["dense_points"])
        if compare is not None:
            row.update(compare(results, source))
    except Exception as exc:  # a benchmark reports a failing input and goes on
        row["error"] = str(exc).splitlines()[0][:120]
    row["total_s"] = time.perf_counter() - t0
    return row


def fox_centres(results: dict, folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Our registered camera centres and transforms.json's for the same images (matched by file name)."""
    meta = json.loads((folder.parent / "transforms.json").read_text())
    theirs = {Path(f["file_path"]).name: np.array(f["transform_matrix"])[:3, 3] for f in meta["frames"]}
    files = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    frame_of = {f["keyframe"]: f["frame_index"] for f in read_rows(results["ingest"].outputs["frames"].path)}
    pairs = [([c["cx"], c["cy"], c["cz"]], theirs[files[frame_of[c["keyframe"]]]])
             for c in read_rows(results["sfm"].outputs["cameras"].path)
             if c["model"] == 0 and files[frame_of[c["keyframe"]]] in theirs]
    return np.array([a for a, _ in pairs]).reshape(-1, 3), np.array([b for _, b in pairs]).reshape(-1, 3)


def fox_pose_figures(results: dict, folder: Path) -> dict:
    """Our camera centres vs the COLMAP-derived ones in instant-ngp's transforms.json (after a similarity)."""
    ours, ref = fox_centres(results, folder)
    if len(ours) < 3:
        return {"fox_matched_cameras": len(ours)}
    s, R, t = umeyama(ours, ref)
    err = np.linalg.norm(s * ours @ R.T + t - ref, axis=1)
    extent = float(np.linalg.norm(ref - ref.mean(0), axis=1).mean())
    return {"fox_matched_cameras": len(ours), "fox_centre_rms_pct_of_radius": 100 * float(np.sqrt((err ** 2).mean())) / extent}


def _print_table(rows: list[dict]) -> None:
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    for r in rows:
        print("\n" + str(r.get("input")))
        for k in keys:
            if k in r and k != "input":
                v = r[k]
                print(f"  {k:24s} {v:.2f}" if isinstance(v, float) else f"  {k:24s} {v}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.survey", description=__doc__)
    ap.add_argument("--sizes", default="640x360", help="comma-separated WxH of rendered drives")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--real", action="store_true", help="also the real samples in ../shared/data")
    ap.add_argument("--no-potholes", action="store_true")
    ap.add_argument("--no-bare", action="store_true",
                    help="skip the plain drive run as a bare video (no intrinsics: the focal from the pitch)")
    ap.add_argument("--seed", type=int, default=0, help="scene and sensor-noise seed of the rendered drives")
    ap.add_argument("--work", type=Path, default=None, help="keep drives and stores here")
    ap.add_argument("--trap", action="append", default=[], choices=sorted(TRAPS),
                    help="also render each size with this real-footage trap (repeatable)")
    ap.add_argument("--traps-only", action="store_true", help="with --trap: skip the plain drives")
    ap.add_argument("--param", "-p", action="append", default=[], metavar="STAGE.KEY=VALUE",
                    help="stage parameter overrides for every run, e.g. -p dense.threads=1")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_survey_"))
    rows = []
    for size in filter(None, args.sizes.split(",")):
        w, h = (int(v) for v in size.lower().split("x"))
        for trap in ([] if args.traps_only and args.trap else [""]) + args.trap:
            rows.append(run_synthetic(w, h, args.duration, not args.no_potholes, work, args.param, args.seed, trap))
            _print_table(rows[-1:])
        if not args.no_bare and not args.traps_only:
            rows.append(run_synthetic(w, h, args.duration, not args.no_potholes, work, args.param, args.seed, bare=True))
            _print_table(rows[-1:])
    if args.real:
        rows.append(run_real("laila_scene2", DATA / "pothole_road_seq_laila" / "Scene2", work, args.param))
        rows.append(run_real("walk_video_40s", DATA / "pothole_videos" / "damaged_road_walk_prabhakarsharma.mp4",
                             work, args.param))
        rows.append(run_real("fox", DATA / "sfm_fox_instantngp" / "images", work, args.param, fox_pose_figures,
                             **{"ingest.target_motion": 0.0, "dense.mode": "fronto", "sfm.max_height_change": 0}))
        _print_table(rows[-3:])
    print(f"\nwork folder: {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
