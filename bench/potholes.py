"""Pothole benchmark: detection and measurement against generated truth, speed, MSAC vs Open3D,
and the real semi-synthetic scan. Prints tables of figures; it does not pass or fail.

    .venv/bin/python -m bench.potholes [--seeds 0 1 2] [--points 2000000] [--speed-points 5000000]
                                             [--skip-speed] [--skip-detection] [--skip-distresses] [--real PATH]
                                             [--tuning-seeds 0 1 2] [--held-out-seeds 3 4 5] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flows import pipelines
from flows.pipelines import POTHOLES
from stages.geometry.msac import fit_plane
from stages.potholes import pointcloud_import
from storage.pointcloud import read_cloud, write_las
from storage.runner import Session
from storage.tables import read_rows

METHODS = {  # label: (plane fit method, depth reference)
    "msac": ("msac", "local"),
    "open3d": ("open3d", "local"),
    "report": ("report", "plane"),
    "msac/plane": ("msac", "plane"),
    "open3d/plane": ("open3d", "plane"),
}
REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pothole_pc_semisynthetic_stagakis" / "final.ply"
TARGET_DEPTH_M, TARGET_DIAMETER_M = 0.025, 0.15


def make_drive(folder: Path, n_points: int, seed: int) -> tuple[Path, list[dict]]:
    from stages.synth.cloud import CloudParams, sample_cloud
    from stages.synth.road import RoadParams, make_road

    scene = make_road(RoadParams(seed=seed))
    cloud = sample_cloud(scene, CloudParams(n_points=n_points, seed=seed))
    path = write_las(folder / f"drive_{seed}_{n_points}.laz", cloud)
    return path, scene.truth_table()


def truth_class(t: dict) -> str:
    if t["kind"] != "pothole" or not t["is_pothole"]:
        return t["kind"]  # dip | patch
    if t["water_filled"]:
        return "water"
    if t["max_depth_m"] >= TARGET_DEPTH_M and t["diameter_m"] >= TARGET_DIAMETER_M:
        return "target"
    return "small_or_shallow"


def match(found: list[dict], truth: list[dict]) -> list[tuple[dict | None, dict | None]]:
    """Greedy one-to-one matching by centroid distance, within half the true diameter (at least 0.1 m)."""
    pairs = sorted(((math.hypot(f["x"] - t["x"], f["y"] - t["y"]), i, j) for i, f in enumerate(found)
                    for j, t in enumerate(truth)), key=lambda p: p[0])
    used_f, used_t, out = set(), set(), []
    for d, i, j in pairs:
        if i in used_f or j in used_t or d > max(0.5 * truth[j]["diameter_m"], 0.1):
            continue
        used_f.add(i)
        used_t.add(j)
        out.append((found[i], truth[j]))
    out += [(f, None) for i, f in enumerate(found) if i not in used_f]
    out += [(None, t) for j, t in enumerate(truth) if j not in used_t]
    return out


def score(pairs: list[tuple[dict | None, dict | None]]) -> dict:
    s = {"targets": 0, "targets_found": 0, "detections": 0, "true_detections": 0, "dips_reported": 0,
         "patches_reported": 0, "water": 0, "water_found": 0, "small_or_shallow": 0, "small_or_shallow_found": 0,
         "depth_err_mm": [], "area_err": [], "volume_err": []}
    for f, t in pairs:
        cls = truth_class(t) if t is not None else None
        if f is not None:
            s["detections"] += 1
            if cls in ("target", "water", "small_or_shallow"):
                s["true_detections"] += 1
            elif cls in ("dip", "patch"):
                s[f"{cls}es_reported" if cls == "patch" else "dips_reported"] += 1
        if cls in ("target", "water", "small_or_shallow"):
            key = "targets" if cls == "target" else cls
            s[key] += 1
            if f is not None:
                s[f"{key}_found"] += 1
        if cls == "target" and f is not None:
            s["depth_err_mm"].append(1000 * abs(f["max_depth_m"] - t["max_depth_m"]))
            s["area_err"].append(abs(f["area_m2"] - t["area_m2"]) / t["area_m2"])
            s["volume_err"].append(abs(f["volume_m3"] - t["volume_m3"]) / t["volume_m3"])
    return s


def describe(f: dict | None, t: dict | None) -> str:
    found = "-" if f is None else f"{f['pothole_id']} {1000 * f['max_depth_m']:.1f} mm {f['area_m2']:.3f} m2"
    true = "-" if t is None else (f"{truth_class(t)} {1000 * t['max_depth_m']:.1f} mm {t['area_m2']:.3f} m2 "
                                  f"d={t['diameter_m']:.2f} at ({t['x']:.2f}, {t['y']:.2f})")
    return f"{found:<28} <-> {true}"


def merge(scores: list[dict]) -> dict:
    out: dict = {}
    for s in scores:
        for k, v in s.items():
            out[k] = out.get(k, [] if isinstance(v, list) else 0) + v
    return out


def med(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def bench_detection(seeds: list[int], n_points: int, folder: Path, verbose: bool) -> None:
    per_method: dict[str, list[dict]] = {m: [] for m in METHODS}
    for seed in seeds:
        path, truth = make_drive(folder, n_points, seed)
        with Session.open(None, survey_id=f"bench{seed}") as session:
            road = pipelines.run(session, POTHOLES, {"input": path}, steps=POTHOLES.between(until="road_isolate"))
            for label, (method, surface) in METHODS.items():
                params = {"plane_fit": {"method": method}, "potholes": {"surface": surface}}
                found = pipelines.run(session, POTHOLES, {}, params, done=road,
                                      steps=POTHOLES.between(after="road_isolate"))
                rows = read_rows(found["potholes"].outputs["potholes"].path)
                pairs = match(rows, truth)
                per_method[label].append(score(pairs))
                if verbose:
                    for f, t in pairs:
                        print(f"  seed {seed} {label:<12} {describe(f, t)}")
    print(f"\n## Detection and measurement vs truth ({len(seeds)} generated 60 m drives, {n_points:,} points each, "
          "3 mm noise, 1% outliers, clutter, crown, grade)")
    print(f"targets: potholes >= {TARGET_DEPTH_M * 1000:.0f} mm deep and >= {TARGET_DIAMETER_M} m across, not water-filled")
    head = ("method", "recall", "precision", "depth err mm (med)", "area err (med)", "volume err (med)",
            "dips rep.", "patches rep.", "water found", "small/shallow found")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for label, scores in per_method.items():
        s = merge(scores)
        recall = s["targets_found"] / max(s["targets"], 1)
        precision = s["true_detections"] / max(s["detections"], 1)
        print(f"{label} | {recall:.3f} ({s['targets_found']}/{s['targets']}) | {precision:.3f} "
              f"({s['true_detections']}/{s['detections']}) | {med(s['depth_err_mm']):.1f} | {med(s['area_err']):.1%} | "
              f"{med(s['volume_err']):.1%} | {s['dips_reported']} | {s['patches_reported']} | "
              f"{s['water_found']}/{s['water']} | {s['small_or_shallow_found']}/{s['small_or_shallow']}")


DISTRESS_ROAD = {"n_manholes": 4, "n_ruts": 3, "n_depressions": 2}
# the distress classifier's thresholds were tuned on these seeds; the held-out ones were not looked at while tuning
TUNING_SEEDS, HELD_OUT_SEEDS = (0, 1, 2), (3, 4, 5)


def _nearest(rows: list[dict], t: dict, radius: float) -> tuple[float, dict | None]:
    near = [(math.hypot(r["x"] - t["x"], r["y"] - t["y"]), r) for r in rows]
    near = [(d, r) for d, r in near if d <= radius]
    return min(near, key=lambda p: p[0]) if near else (float("nan"), None)


def distress_run(seed: int, n_points: int, folder: Path, store: Path | None) -> tuple:
    """One generated road with lids, ruts and depressions through the pothole pipeline: (scene, distress rows,
    potholes, candidates, (potholes seconds, distresses seconds)). With a store, unchanged stages are reused."""
    from stages.synth.cloud import CloudParams, sample_cloud
    from stages.synth.road import RoadParams, make_road

    scene = make_road(RoadParams(seed=seed, **DISTRESS_ROAD))
    path = folder / f"distress_{seed}_{n_points}.laz"
    if not path.exists():  # a cache folder keeps the clouds (the generator is deterministic)
        write_las(path, sample_cloud(scene, CloudParams(n_points=n_points, seed=seed, water="hole")))
    with Session.open(store, survey_id=f"distress{seed}") as session:
        res = pipelines.run(session, POTHOLES, {"input": path})
        out = (read_rows(res["distresses"].outputs["distresses"].path),
               read_rows(res["distresses"].outputs["potholes"].path),
               read_rows(res["potholes"].outputs["potholes"].path),
               (res["potholes"].seconds, res["distresses"].seconds))
    return (scene, *out, path)


def visible_extent(feat, tree, step: float = 0.1, radius: float = 0.1) -> tuple[float, float, float] | None:
    """A rut's centre (x, y) and length as far as the cloud sees it: the span of its axis with points within
    `radius` (a car parked over one end hides that end from any survey); None when none of it is seen."""
    u = np.arange(-feat.half_length_m, feat.half_length_m + 1e-9, step)
    c, s = math.cos(feat.angle), math.sin(feat.angle)
    seen = np.array([len(h) > 0 for h in tree.query_ball_point(np.column_stack([feat.x + c * u, feat.y + s * u]),
                                                                  radius)])
    if not seen.any():
        return None
    lo, hi = u[seen].min(), u[seen].max()
    mid = 0.5 * (lo + hi)
    return feat.x + c * mid, feat.y + s * mid, hi - lo


def score_distresses(seeds, n_points: int, folder: Path, store: Path | None, verbose: bool) -> dict:
    """Each kind against its truth over `seeds`: counts, errors and what was missed."""
    tally: dict = {}

    def add(key, value=1):
        tally[key] = tally.get(key, 0) + value if not isinstance(value, list) else tally.get(key, []) + value

    from scipy.spatial import cKDTree

    for seed in seeds:
        scene, rows, potholes, candidates, seconds, path = distress_run(seed, n_points, folder, store)
        add("seconds", [seconds])
        truth = scene.truth_table()
        tree = None
        if any(t["kind"] == "rut" for t in truth):  # the road's own points (a parked car's roof hides the road)
            xyz = read_cloud(path).xyz
            tree = cKDTree(xyz[np.abs(xyz[:, 2] - scene.height(xyz[:, 0], xyz[:, 1])) < 0.05, :2])
        pothole_truth = [t for t in truth if t["kind"] in ("pothole", "dip", "patch")]
        for label, found in (("candidates", candidates), ("potholes", potholes)):
            sc = score(match(found, pothole_truth))
            add(f"{label}_targets", sc["targets"])
            add(f"{label}_found", sc["targets_found"])
            add(f"{label}_det", sc["detections"])
            add(f"{label}_true", sc["true_detections"])
        for t in truth:
            kind = t["kind"]
            feat = scene.feature(t["pothole_id"])
            # a rut is found when a rut's centre lies within 1 m of the true centre (the target)
            radius = 1.0 if kind == "rut" else max(0.5 * t["diameter_m"], 0.2)
            dist, hit = _nearest([r for r in rows if r["kind"] == kind] if kind == "rut" else rows, t, radius)
            if kind == "rut":
                near_any = _nearest([r for r in rows if r["kind"] == "rut"], t, 0.5 * t["length_m"])
                add("ruts")
                seen = visible_extent(feat, tree)
                if seen is not None:
                    add("ruts_visible")
                    vis = {"x": seen[0], "y": seen[1]}
                    d_vis, hit_vis = _nearest([r for r in rows if r["kind"] == "rut"], vis, 1.0)
                    if hit_vis is not None:
                        add("ruts_visible_found")
                        add("rut_visible_centre_m", [d_vis])
                        add("rut_visible_length_err_m", [hit_vis["length_m"] - seen[2]])
                    if seen[2] < t["length_m"] - 0.5:
                        add("rut_hidden", [f"seed {seed}: {t['length_m'] - seen[2]:.1f} of {t['length_m']:.1f} m unseen"])
                if hit is not None:
                    add("ruts_found")
                    add("rut_depth_err_mm", [1000 * abs(hit["depth_m"] - feat.rut_depth_m)])
                    add("rut_centre_m", [dist])
                    add("rut_length_err_m", [hit["length_m"] - t["length_m"]])
                    add("rut_width_err_m", [hit["width_m"] - t["width_m"]])
                else:
                    add("rut_missed", [f"seed {seed} {1000 * feat.rut_depth_m:.1f} mm x {t['length_m']:.1f} m ("
                                       + ("nothing" if near_any[1] is None else
                                          f"a rut {near_any[0]:.2f} m off, {near_any[1]['length_m']:.1f} m long")
                                       + ")"])
                if verbose:
                    print(f"  seed {seed} rut {1000 * feat.rut_depth_m:.1f} mm {t['length_m']:.1f} x {t['width_m']:.2f} m"
                          + (f" ({seen[2]:.1f} m seen)" if seen is not None else " (unseen)")
                          + " <-> " + ("-" if hit is None else f"{1000 * hit['depth_m']:.1f} mm {hit['length_m']:.1f} x "
                                      f"{hit['width_m']:.2f} m, {dist:.2f} m off"))
            elif kind == "manhole":
                add("lids")
                add("lids_found", int(hit is not None and hit["kind"] == "manhole"))
                if hit is None or hit["kind"] != "manhole":
                    add("lid_missed", [f"seed {seed} {'sunk' if t['max_depth_m'] > 0.003 else 'raised' if t['max_depth_m'] < -0.003 else 'flush'}"
                                       f" {1000 * abs(t['max_depth_m']):.0f} mm ({hit['kind'] if hit else 'nothing'})"])
                add("lids_as_potholes", int(_nearest(potholes, t, max(0.5 * t["diameter_m"], 0.2))[1] is not None))
            elif kind == "patch":
                add("patches")
                if hit is not None and hit["kind"] == "patch":
                    add("patches_found")
                    add("patch_area_err", [abs(hit["area_m2"] - t["area_m2"]) / t["area_m2"]])
            elif kind in ("depression", "dip"):
                add(f"{kind}s")
                ok = hit is not None and hit["kind"] == "depression"
                add(f"{kind}s_found", int(ok))
                if kind == "depression":
                    if ok:
                        add("depression_depth_err_mm", [1000 * abs(hit["depth_m"] - t["max_depth_m"])])
                        add("depression_area_err", [abs(hit["area_m2"] - t["area_m2"]) / t["area_m2"]])
                    else:
                        add("depression_missed", [f"seed {seed} {1000 * t['max_depth_m']:.0f} mm/{t['diameter_m']:.1f} m "
                                                  f"({hit['kind'] if hit else 'nothing'})"])
                    if verbose:
                        print(f"  seed {seed} depression {1000 * t['max_depth_m']:.1f} mm {t['area_m2']:.2f} m2 <-> "
                              + ("-" if hit is None else f"{hit['kind']} {1000 * hit['depth_m']:.1f} mm "
                                 f"{hit['area_m2']:.2f} m2"))
        water = [t for t in truth if t["water_filled"]]
        add("water", len(water))
        add("water_sizes", [f"{t['diameter_m']:.2f} m" for t in water])
        add("water_found", sum(_nearest([r for r in rows if r["kind"] == "water"], t,
                                        max(0.5 * t["diameter_m"], 0.2))[1] is not None for t in water))
        for r in rows:
            add(f"called_{r['kind']}")
    return tally


def print_distresses(t: dict, title: str) -> None:
    def mx(key):
        return max(t.get(key, [float("nan")]), key=abs)

    print(f"\n## {title}")
    print("potholes table | recall (targets) | precision")
    print("--- | --- | ---")
    for label in ("candidates", "potholes"):
        print(f"{'pothole stage (candidates)' if label == 'candidates' else 'after the classifier'} | "
              f"{t[label + '_found'] / max(t[label + '_targets'], 1):.3f} ({t[label + '_found']}/{t[label + '_targets']}) | "
              f"{t[label + '_true'] / max(t[label + '_det'], 1):.3f} ({t[label + '_true']}/{t[label + '_det']})")
    print("\nkind | found as that kind | measure")
    print("--- | --- | ---")
    print(f"rut (6-15 mm; centre within 1 m) | {t.get('ruts_found', 0)}/{t.get('ruts', 0)} | depth err med "
          f"{med(t.get('rut_depth_err_mm', [])):.1f} mm, max {mx('rut_depth_err_mm'):.1f} mm; centre off max "
          f"{mx('rut_centre_m'):.2f} m; length err med {med(t.get('rut_length_err_m', [])):+.2f} m (max "
          f"{mx('rut_length_err_m'):+.2f}); width err med {med(t.get('rut_width_err_m', [])):+.2f} m (max "
          f"{mx('rut_width_err_m'):+.2f}); missed: {', '.join(t.get('rut_missed', [])) or '-'}")
    print(f"rut, the part the cloud sees (centre within 1 m) | {t.get('ruts_visible_found', 0)}/{t.get('ruts_visible', 0)} | "
          f"centre off max {mx('rut_visible_centre_m'):.2f} m; length err med "
          f"{med(t.get('rut_visible_length_err_m', [])):+.2f} m (max {mx('rut_visible_length_err_m'):+.2f}); partly "
          f"hidden: {', '.join(t.get('rut_hidden', [])) or '-'}")
    print(f"manhole | {t.get('lids_found', 0)}/{t.get('lids', 0)} | reported as potholes: {t.get('lids_as_potholes', 0)}; "
          f"missed: {', '.join(t.get('lid_missed', [])) or '-'}")
    print(f"patch | {t.get('patches_found', 0)}/{t.get('patches', 0)} | area err med "
          f"{med(t.get('patch_area_err', [])):.1%}, max {mx('patch_area_err'):.1%}")
    print(f"depression (6-22 mm, 1.2-2.5 m) | {t.get('depressions_found', 0)}/{t.get('depressions', 0)} | depth err med "
          f"{med(t.get('depression_depth_err_mm', [])):.1f} mm (max {mx('depression_depth_err_mm'):.1f}), area err med "
          f"{med(t.get('depression_area_err', [])):.0%} (max {mx('depression_area_err'):.0%}); missed: "
          f"{', '.join(t.get('depression_missed', [])) or '-'}")
    print(f"dip (3-11 mm, the old generator's) | {t.get('dips_found', 0)}/{t.get('dips', 0)} | -")
    print(f"water (hole) | {t.get('water_found', 0)}/{t.get('water', 0)} | water-filled potholes of "
          f"{', '.join(t.get('water_sizes', [])) or '-'}")
    print("calls: " + ", ".join(f"{k[7:]} {v}" for k, v in sorted(t.items()) if k.startswith("called_")))
    print("seconds (potholes stage, distresses stage): " + ", ".join(f"{a:.1f}/{b:.1f}" for a, b in t["seconds"]))


def bench_distresses(tuning: list[int], held_out: list[int], n_points: int, folder: Path, store: Path | None,
                     verbose: bool) -> None:
    """Generated roads that also carry lids, ruts and depressions: each kind against its truth, on the seeds the
    thresholds were tuned on and, apart, on held-out seeds."""
    road = f"generated 60 m drives with {DISTRESS_ROAD}, {n_points:,} points, water as holes"
    for label, seeds in (("tuning", tuning), ("held-out", held_out)):
        if seeds:
            t = score_distresses(seeds, n_points, folder, store, verbose)
            print_distresses(t, f"Distresses vs truth, {label} seeds {' '.join(map(str, seeds))} ({road})")


def speed_worker(path: Path) -> None:
    """Child process of bench_speed: the CLI's stages on one cloud; prints per-stage JSON."""
    with Session.open(None, survey_id="speed") as session:
        t0 = time.perf_counter()
        pipelines.run(session, POTHOLES, {"input": path})
        total = time.perf_counter() - t0
        stages = [{"stage": r.stage, "seconds": r.seconds, "n_in": r.metrics.get("n_in") or r.metrics.get("n_points")}
                  for r in session.results]
    print(json.dumps({"total_s": total, "stages": stages}))


def bench_speed(n_points: int, folder: Path) -> Path:
    path, _ = make_drive(folder, n_points, seed=0)
    env = {**os.environ, "OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "bench.potholes", "--speed-worker", str(path)], env=env,
                         capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    peak_gib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    report = json.loads(out.stdout.strip().splitlines()[-1])
    n = len(read_cloud(path))
    print(f"\n## Speed: {n:,}-point 60 m drive through all stages (child process, 2 threads; "
          f"load average at start {os.getloadavg()[0]:.1f})")
    print("stage | seconds | points/s")
    print("--- | --- | ---")
    for s in report["stages"]:
        print(f"{s['stage']} | {s['seconds']:.2f} | {n / max(s['seconds'], 1e-9):,.0f}")
    print(f"all stages | {report['total_s']:.1f} | {n / report['total_s']:,.0f}")
    print(f"process wall {wall:.1f} s (incl. start-up), peak memory {peak_gib:.2f} GiB")
    return path


def bench_msac_vs_open3d(path: Path, trials: int = 1000) -> None:
    import open3d as o3d

    xyz = read_cloud(path).xyz
    sel = (xyz[:, 0] > 20) & (xyz[:, 0] < 25) & (np.abs(xyz[:, 1]) < 3.0)
    pts = xyz[sel]
    rows = []
    for label, kw in (("ours, subsample scoring", {}), ("ours, full scoring", {"score_sample": None})):
        t0 = time.perf_counter()
        fit = fit_plane(pts, 0.01, max_trials=trials, adaptive=False, **kw)
        rows.append((label, time.perf_counter() - t0, int(fit.inliers.sum()), fit.rms))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    t0 = time.perf_counter()
    model, idx = pcd.segment_plane(0.01, 3, trials, probability=1.0)
    dt = time.perf_counter() - t0
    n = np.asarray(model[:3]) / np.linalg.norm(model[:3])
    r = pts[np.asarray(idx)] @ n + model[3] / np.linalg.norm(model[:3])
    rows.append(("open3d segment_plane", dt, len(idx), float(np.sqrt(np.mean(r**2)))))
    print(f"\n## One tile ({len(pts):,} points, 5 m), {trials} trials each, 10 mm threshold")
    print("fitter | seconds | inliers | inlier RMS mm")
    print("--- | --- | --- | ---")
    for label, sec, inl, rms in rows:
        print(f"{label} | {sec:.3f} | {inl:,} | {1000 * rms:.2f}")


def bench_real(path: Path, folder: Path) -> None:
    """Stagakis' semi-synthetic scan: the first 3121 points of final.ply are the pothole."""
    if not path.exists():
        print(f"\n## Real scan: {path} not found, skipped")
        return
    params = {"pointcloud_import": {"units": "mm"},  # a mould-sized patch: by its shape alone it could be cm
              "road_isolate": {"cell_m": 0.01, "surface_sigma_m": 0.1, "close_m": 0.03, "min_area_m2": 0.05},
              "potholes": {"min_diameter_m": 0.02, "ring_m": 0.01, "max_growth_m": 0.02, "surface_sigma_m": 0.05}}
    source = read_cloud(path)
    with Session.open(None, survey_id="stagakis") as session:
        results = pipelines.run(session, POTHOLES, {"input": path}, params)
        rows = read_rows(results["distresses"].outputs["potholes"].path)
        found = read_cloud(results["distresses"].outputs["cloud"].path).xyz
        scale = results["pointcloud_import"].metrics.get("units_assumed")
        kinds = read_rows(results["distresses"].outputs["distresses"].path)
    factor = pointcloud_import.UNIT_TO_M[scale]
    from scipy.spatial import cKDTree

    truth = np.zeros(len(source), bool)
    truth[:3121] = True
    predicted = np.zeros(len(source), bool)
    if len(found):
        d, idx = cKDTree(source.xyz * factor).query(found, k=1)
        predicted[idx[d < 2e-4]] = True
    tp = int((predicted & truth).sum())
    true_depth = float((source.xyz[3121:, 2].max() - source.xyz[:3121, 2].min()) * factor)
    print(f"\n## Real scan: {path.name} ({len(source):,} points; units assumed {scale}; min diameter 20 mm)")
    print("potholes | point precision | point recall | max depth found mm | true max depth mm | area m2")
    print("--- | --- | --- | --- | --- | ---")
    depth = max((r["max_depth_m"] for r in rows), default=float("nan"))
    area = sum(r["area_m2"] for r in rows)
    print(f"{len(rows)} | {tp / max(predicted.sum(), 1):.3f} | {tp / truth.sum():.3f} | {1000 * depth:.1f} | "
          f"{1000 * true_depth:.1f} | {area:.5f}")
    print("\ndistress classifier on the same run: kind | depth mm | area m2 | why")
    print("--- | --- | --- | ---")
    for d in kinds:
        print(f"{d['kind']} | {1000 * d['depth_m']:.1f} | {d['area_m2']:.5f} | {d['reason']}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.potholes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--speed-points", type=int, default=5_000_000)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-detection", action="store_true")
    parser.add_argument("--skip-distresses", action="store_true")
    parser.add_argument("--tuning-seeds", type=int, nargs="*", default=list(TUNING_SEEDS),
                        help="distress seeds the thresholds were tuned on")
    parser.add_argument("--held-out-seeds", type=int, nargs="*", default=list(HELD_OUT_SEEDS),
                        help="distress seeds never looked at while tuning")
    parser.add_argument("--cache", type=Path, help="keep the generated distress clouds and a store here: a rerun "
                                                   "reuses every unchanged stage")
    parser.add_argument("--real", type=Path, default=REAL.resolve())
    parser.add_argument("--verbose", action="store_true", help="list every match")
    parser.add_argument("--speed-worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.speed_worker:
        speed_worker(args.speed_worker)
        return 0
    with tempfile.TemporaryDirectory(prefix="bench-potholes-") as tmp:
        folder = Path(tmp)
        bench_real(args.real, folder)
        if not args.skip_detection:
            bench_detection(args.seeds, args.points, folder, args.verbose)
        if not args.skip_distresses:
            cache = args.cache.resolve() if args.cache else None
            if cache:
                cache.mkdir(parents=True, exist_ok=True)
            bench_distresses(args.tuning_seeds, args.held_out_seeds, args.points, cache or folder,
                             cache / "store" if cache else None, args.verbose)
        if not args.skip_speed:
            speed_path = bench_speed(args.speed_points, folder)
            bench_msac_vs_open3d(speed_path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
