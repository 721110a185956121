"""A kilometre drive in bounded memory: the chunked pothole run on a long cloud against a short one.

Two generated roads of one point density (the features of the default 60 m road per metre): a short
one (default 70 m) through the ordinary `roadhealth potholes`, and a long one (default 1 km, 10 M
points) through `roadhealth potholes --chunk-m auto`, each in a child process, so its CPU time and peak
memory (ru_maxrss, from wait4) are its own. The long road has a pothole planted on every cut the
chunk plan will make (predicted from a coarse sample of the scene, as the planner computes it), so
each is in two chunks' windows; the table says whether each was found once and whole. Both clouds are
generated piece by piece (`stages.synth.long_road`), in a child of its own too.

    python -m bench.long [--length 1000] [--points 10000000] [--short 70] [--seed 0] [--whole-long] [--skip-real]

The short road runs whole and chunked (one chunk): "vs short chunked" is the same code's cost per point
on a 14x longer road, "vs short whole" against the ordinary run (whose import step costs more per point).

Times are CPU seconds (user + system of the child): on a shared machine wall time is whatever share
of the cores the others leave; wall is printed beside it with the load average.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.potholes import match, score, truth_class
from flows.store_cmds import format_table

ROOT = Path(__file__).resolve().parent.parent


def make(path: Path, length: float, n_points: int, seed: int, plant: bool) -> None:
    """Child: generate the road (potholes planted on the predicted cuts) and its truth beside it."""
    from stages.potholes.chunk_split import ChunkParams
    from stages.synth.long_road import long_road_params, planned_cuts, plant_potholes, write_long_cloud
    from stages.synth.road import make_road

    scene = make_road(long_road_params(length, seed))
    planted = []
    if plant:
        before = {f.pothole_id for f in scene.potholes}
        scene = plant_potholes(scene, planned_cuts(scene, n_points, ChunkParams(), seed), seed)
        planted = [f.pothole_id for f in scene.potholes if f.pothole_id not in before]
    info = write_long_cloud(path, scene, n_points, seed=seed)
    truth = [{**t, "planted": t["pothole_id"] in planted} for t in scene.truth_table()]
    path.with_suffix(".truth.json").write_text(json.dumps({"truth": truth, **info}, default=float))


def _usage(use) -> dict:
    return {} if use is None else {"cpu_s": use.ru_utime + use.ru_stime, "peak_gib": use.ru_maxrss / 2**20}


def run_child(args: list[str]) -> dict:
    """Run `python ARGS` as a child: its wall and CPU seconds and peak resident memory (GiB, from wait4)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2"}
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=out, stderr=err, text=True)
        _, status, use = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if proc.returncode:
        raise RuntimeError(f"{' '.join(map(str, args[:5]))} failed ({proc.returncode}):\n{stderr[-3000:]}")
    return {"wall_s": wall, "load": load, "stdout": stdout, **_usage(use)}


def evaluate(out: Path, truth: list[dict]) -> dict:
    from storage.tables import read_rows

    found = read_rows(out / "potholes.parquet")
    bowls = [t for t in truth if t["kind"] in ("pothole", "dip", "patch")]
    s = score(match(found, bowls))
    planted = [t for t in truth if t.get("planted")]
    once, whole, depth_err = 0, 0, []
    for t in planted:
        near = [f for f in found if math.hypot(f["x"] - t["x"], f["y"] - t["y"]) <= max(0.5 * t["diameter_m"], 0.1)]
        once += len(near) == 1
        if len(near) == 1:
            depth_err.append(1000 * abs(near[0]["max_depth_m"] - t["max_depth_m"]))
            whole += abs(near[0]["area_m2"] - t["area_m2"]) <= 0.3 * t["area_m2"]
    return {"found": len(found), "recall": s["targets_found"] / max(s["targets"], 1),
            "recall_n": f"{s['targets_found']}/{s['targets']}",
            "precision": s["true_detections"] / max(s["detections"], 1),
            "precision_n": f"{s['true_detections']}/{s['detections']}",
            "depth_err_mm": float(np.median(s["depth_err_mm"])) if s["depth_err_mm"] else float("nan"),
            "planted": len(planted), "once": once, "whole": whole,
            "planted_depth_err_mm": max(depth_err) if depth_err else float("nan")}


def real_scan(folder: Path) -> None:
    """Stagakis' scanned pothole (real points, mm) cut through the pothole by a chunked run, against the whole run."""
    from bench.potholes import REAL
    from flows import pipelines
    from flows.pipelines import POTHOLES, POTHOLES_CHUNKED
    from storage.pointcloud import read_cloud, write_las
    from storage.runner import Session
    from storage.tables import read_rows

    if not REAL.exists():
        print(f"\nreal scan: {REAL} not found, skipped")
        return
    laz = write_las(folder / "stagakis.laz", read_cloud(REAL))  # mm, as scanned; the split streams LAS/LAZ only
    params = {"road_isolate": {"cell_m": 0.01, "surface_sigma_m": 0.1, "close_m": 0.03, "min_area_m2": 0.05},
              "potholes": {"min_diameter_m": 0.02, "ring_m": 0.01, "max_growth_m": 0.02, "surface_sigma_m": 0.05}}
    split = {"units": "mm", "chunk_m": 0.3, "overlap_m": 0.15, "bin_m": 0.05}  # a cut through the 40 mm pothole
    with Session.open(None, survey_id="stagakis") as session:
        res = pipelines.run(session, POTHOLES, {"input": laz}, {**params, "pointcloud_import": {"units": "mm"}})
        whole = read_rows(res["distresses"].outputs["potholes"].path)
        res = pipelines.run_chunked(session, POTHOLES_CHUNKED, {"input": laz}, {**params, "chunk_split": split})
        merged = read_rows(res["merge"].outputs["potholes"].path)
        per_chunk = [len(read_rows(c["distresses"].outputs["potholes"].path)) for c in res["chunks"]]
        cut = json.loads(Path(res["split"].outputs["plan"].path).read_text())["chunks"][2]["core"][0]
    rows = [(name, len(r), ", ".join(f"{1000 * p['max_depth_m']:.2f}" for p in r),
             ", ".join(f"{1e4 * p['area_m2']:.2f}" for p in r)) for name, r in (("whole", whole), ("chunked", merged))]
    print(f"\nReal scan {REAL.name} (Stagakis, 86 k points, mm): {len(per_chunk)} chunks, one cut at {cut:g} m along it, "
          f"{1000 * abs(merged[0]['s_m'] - cut) if merged else float('nan'):.0f} mm from the pothole's centre; "
          f"the chunks found {per_chunk} pothole(s)")
    print(format_table(["run", "potholes", "max depth mm", "area cm2"], rows))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.long", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length", type=float, default=1000.0)
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--short", type=float, default=70.0, help="length of the short road (same density)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-real", action="store_true", help="skip the real scan cut in two")
    ap.add_argument("--whole-long", action="store_true", help="also run the long road unchunked (all of it in memory)")
    ap.add_argument("--make", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--plant", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.make:
        make(args.make, args.length, args.points, args.seed, args.plant)
        return 0
    short_points = int(round(args.points * args.short / args.length))
    rows, notes, results = [], [], {}
    runs = [("short", False), ("short", True), ("long", True), *([("long", False)] if args.whole_long else [])]
    with tempfile.TemporaryDirectory(prefix="bench-long-") as tmp:
        folder = Path(tmp)
        for name, length, n in (("short", args.short, short_points), ("long", args.length, args.points)):
            cloud = folder / f"{name}.laz"
            gen = run_child(["-m", "bench.long", "--make", str(cloud), "--length", str(length), "--points", str(n),
                             "--seed", str(args.seed), *(["--plant"] if name == "long" else [])])
            info = json.loads(cloud.with_suffix(".truth.json").read_text())
            targets = sum(truth_class(t) == "target" for t in info["truth"])
            notes.append(f"{name}: {length:g} m, {info['n_points']:,} points, {targets} target potholes; generated in "
                         f"{gen['cpu_s']:.0f} CPU s, peak {gen['peak_gib']:.2f} GiB")
            for _, chunked in (r for r in runs if r[0] == name):
                out = folder / f"{name}-{'chunked' if chunked else 'whole'}"
                run = run_child(["-m", "flows.cli", "potholes", str(cloud), "--out", str(out),
                                 *(["--chunk-m", "auto"] if chunked else [])])
                plan = json.loads((out / "chunk_plan.json").read_text()) if chunked else {"chunks": [], "core_m": 0}
                results[name, chunked] = {**run, "n": info["n_points"], "chunks": len(plan["chunks"]),
                                          "core_m": plan["core_m"], **evaluate(out, info["truth"])}
    per_point = {key: r["cpu_s"] / r["n"] for key, r in results.items()}
    for (name, chunked), r in results.items():
        rows.append((f"{name} ({'chunked' if chunked else 'whole'})", f"{r['n']:,}",
                     f"{r['chunks']} x {r['core_m']:g} m" if chunked else "-", round(r["cpu_s"], 1),
                     f"{1e6 * per_point[name, chunked]:.2f}", f"{per_point[name, chunked] / per_point['short', False]:.2f}",
                     f"{per_point[name, chunked] / per_point['short', True]:.2f}", round(r["wall_s"], 1),
                     round(r["load"], 1), f"{r['peak_gib']:.2f}", f"{r['recall']:.3f} ({r['recall_n']})",
                     f"{r['precision']:.3f} ({r['precision_n']})", f"{r['depth_err_mm']:.1f}",
                     (f"{r['once']}/{r['planted']} once, {r['whole']} whole, depth err max {r['planted_depth_err_mm']:.1f} mm"
                      if r["planted"] else "-")))
    print(f"Long drive in chunks vs a short one at the same density ({os.cpu_count()} CPUs; cpu_s: the child's "
          "user+system seconds; load: 1-min load average at its start)")
    print(format_table(["run", "points", "chunks", "cpu_s", "cpu us/point", "vs short whole", "vs short chunked",
                        "wall_s", "load", "peak GiB", "recall", "precision", "depth err mm (med)", "potholes on cuts"], rows))
    for n in notes:
        print(n)
    if not args.skip_real:
        with tempfile.TemporaryDirectory(prefix="bench-long-real-") as tmp:
            real_scan(Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
