"""Generation time per output of the synthetic road generator: a printed table, not pass/fail.

    .venv/bin/python -m bench.synth [--quick] [--out DIR]

Rows: scene construction, the scene's per-point functions (height, albedo), the ray-casting mesh,
the 60 m photogrammetry cloud at 2 M and 5 M points, the LiDAR variant, LAZ writing, the truth
heightfield raster, the repeat survey, and the whole `synth road` stage as the CLI runs it.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(fn):
    """(result, (wall seconds, CPU seconds of this process)): CPU time is what a shared machine's load hides."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - t0, time.process_time() - c0)


def run(quick: bool, out: Path) -> list[tuple[str, str, tuple[float, float] | float]]:
    from stages.synth import synth_cloud
    from stages.synth.cloud import CloudParams, sample_cloud
    from stages.synth.repeat import RepeatParams, evolve
    from stages.synth.road import RoadParams, make_road
    from storage.pointcloud import write_las
    from storage.stage import run_plain

    rows: list[tuple[str, str, tuple[float, float] | float]] = []
    scene, dt = _timed(lambda: make_road(RoadParams()))
    rows.append(("scene: make_road (60 m, 13 features, 26 objects)", "1 scene", dt))
    n = 200_000 if quick else 1_000_000
    rng = np.random.default_rng(0)
    x, y = scene.to_world(rng.uniform(0, 60, n), rng.uniform(-7.5, 7.5, n))
    z, dt = _timed(lambda: scene.height(x, y))
    rows.append(("scene.height(x, y)", f"{n:,} pts", dt))
    _, dt = _timed(lambda: scene.albedo(np.column_stack([x, y, z])))
    rows.append(("scene.albedo(xyz)", f"{n:,} pts", dt))
    mesh, dt = _timed(lambda: scene.mesh(0.05))
    rows.append(("scene.mesh(res 0.05 m)", f"{len(mesh[1]):,} tris", dt))
    sizes = (300_000,) if quick else (2_000_000, 5_000_000)
    cloud = None
    for size in sizes:
        cloud, dt = _timed(lambda size=size: sample_cloud(scene, CloudParams(n_points=size)))
        rows.append(("cloud: photogrammetry, 60 m", f"{len(cloud):,} pts", dt))
    _, dt = _timed(lambda: write_las(out / "bench.laz", cloud))
    rows.append(("write LAZ (lazrs)", f"{len(cloud):,} pts", dt))
    lidar_params = CloudParams(sensor="lidar", lidar_rings=8, s_end_m=20.0) if quick else CloudParams(sensor="lidar")
    lidar, dt = _timed(lambda: sample_cloud(scene, lidar_params))
    rows.append((f"cloud: LiDAR {lidar_params.lidar_rings} rings every {lidar_params.lidar_spacing_m:g} m", f"{len(lidar):,} pts", dt))
    res = 0.05 if quick else 0.02
    hf, dt = _timed(lambda: scene.heightfield(res))
    rows.append((f"truth heightfield raster ({res:g} m)", f"{hf['z'].size:,} cells", dt))
    _, dt = _timed(lambda: scene.truth_table())
    rows.append(("truth table (analytic)", f"{len(scene.potholes)} rows", dt))
    _, dt = _timed(lambda: evolve(scene, RepeatParams()))
    rows.append(("repeat survey: evolve the scene", "1 scene", dt))
    params = synth_cloud.SynthCloudParams(n_points=300_000 if quick else 2_000_000,
                                          heightfield_res_m=res)
    io, dt = _timed(lambda: run_plain(synth_cloud.STAGE, params, {}, out / "stage"))
    rows.append(("`synth road` stage: cloud.laz + truth parquet + heightfield npz", f"{io.metrics['n_points']:,} pts", dt))
    for name, secs in io.metrics["seconds"].items():
        rows.append((f"  of which {name} (wall)", "", secs))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.synth", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--out", type=Path, default=None, help="scratch folder (default: a temp dir)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        rows = run(args.quick, out)
    print(f"synthetic road generator timings ({os.cpu_count()} CPUs visible, load avg {os.getloadavg()[0]:.1f})")
    width = max(len(r[0]) for r in rows)
    print(f"{'output':<{width}}  {'size':>16}  {'wall s':>8}  {'CPU s':>8}")
    for name, size, secs in rows:
        wall, cpu = secs if isinstance(secs, tuple) else (secs, float("nan"))
        cpu_txt = "" if cpu != cpu else f"{cpu:8.2f}"
        print(f"{name:<{width}}  {size:>16}  {wall:8.2f}  {cpu_txt:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
