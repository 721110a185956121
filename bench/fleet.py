"""A night of georeferenced cloud drives: serial against parallel nightly, lat/lon against truth, GeoJSON.

Routes of generated roads (each a first survey and repeats weeks later), every cloud moved to UTM 33N
magnitudes (x ~ 5.8e5, y ~ 4.55e6 m) and written as LAZ naming EPSG:32633 in its WKT VLR, as a GIS
tool writes it. The inbox goes through `roadhealth nightly` serially, with `--workers N` local
processes and, when ray is installed, `--executor ray --workers N` (a local Ray), each into a fresh
store; the table gives each run's wall time, its ratio to the serial run and whether its potholes
and tracks are the serial run's. Then every found pothole's lat/lon is scored against the true
pothole centre put through pyproj, and `roadhealth export --geojson` is counted against the catalog.

    python -m bench.fleet [--routes 3] [--surveys 2] [--points 400000] [--workers 2]

Wall times mean something on an otherwise idle machine only: where other jobs keep the cores busy,
each run gets what share of them the scheduler leaves it, which changes from run to run. cpu_s
(the CPU the job and its local workers used: Ray's workers are not counted) and load (the load
average at the start) say how far a row can be read as speed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.potholes import match
from flows.store_cmds import format_table
from stages.synth import synth_cloud
from storage.catalog import Catalog
from storage.pointcloud import read_cloud
from storage.stage import run_plain
from storage.tables import read_rows

ROOT = Path(__file__).resolve().parent.parent
CRS = "EPSG:32633"
UTM = np.array([580_000.0, 4_550_000.0, 120.0])


def write_gis_laz(path: Path, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
    import laspy
    import pyproj

    header = laspy.LasHeader(point_format=7 if rgb is not None else 6, version="1.4")
    header.scales = [1e-3] * 3
    header.offsets = np.floor(xyz.min(axis=0))
    header.add_crs(pyproj.CRS.from_user_input(CRS))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    if rgb is not None:
        las.red, las.green, las.blue = (rgb.astype(np.uint16) * 257).T
    las.write(path)


def make_inbox(folder: Path, routes: int, surveys: int, points: int) -> dict[str, list[dict]]:
    """Drive folders of `routes` roads, `surveys` each, 6 weeks apart; survey id -> true potholes (UTM)."""
    truth = {}
    for r in range(routes):
        offset = UTM + [0.0, 1_000.0 * r, 0.0]  # one road a kilometre north of the other
        for k in range(surveys):
            survey = f"route{r}-s{k}"
            date = f"2026-{9 + k:02d}-01"
            tmp = folder / ".synth" / survey
            io = run_plain(synth_cloud.STAGE, synth_cloud.SynthCloudParams(
                seed=r, n_points=points, length_m=40.0, weeks_later=6.0 * k, frame="world"), {}, tmp)
            cloud = read_cloud(io.outputs["cloud"])
            drive = folder / survey
            drive.mkdir(parents=True)
            write_gis_laz(drive / "cloud.laz", cloud.xyz + offset, cloud.rgb)
            (drive / "drive.json").write_text(json.dumps({"survey_id": survey, "route_id": f"route{r}",
                                                          "survey_date": date, "cloud": "cloud.laz"}))
            truth[survey] = [{**t, "x": t["x_cloud"] + offset[0], "y": t["y_cloud"] + offset[1]}
                             for t in read_rows(io.outputs["truth_potholes"]) if t["kind"] == "pothole" and t["covered"]]
    return truth


def _children_cpu() -> float:
    import resource

    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def nightly(inbox: Path, store: Path, extra: list[str]) -> tuple[float, float, str]:
    """Wall seconds, CPU seconds of the reaped processes (the job and its local workers; not Ray's) and stdout."""
    t0, cpu0 = time.perf_counter(), _children_cpu()
    proc = subprocess.run([sys.executable, "-m", "flows.cli", "nightly", str(inbox), "--store", str(store), *extra],
                          cwd=ROOT, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    seconds, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    if proc.returncode != 0:
        raise RuntimeError(f"nightly {' '.join(extra)} failed:\n{proc.stderr[-2000:]}")
    return seconds, cpu, proc.stdout


def results(store: Path) -> tuple[list, list]:
    # to a micrometre, a square micrometre, a cubic millimetre: a worker's single-threaded sums differ from the
    # serial run's two-threaded ones in the last bits (volumes in 1e-12 m^3)
    cat = Catalog(store / "catalog.duckdb")
    potholes = cat.query("""SELECT survey_id, pothole_id, round(x, 6), round(y, 6), round(max_depth_m, 9),
                                   round(area_m2, 9), round(volume_m3, 9), severity_astm, round(lat, 10), round(lon, 10)
                            FROM potholes ORDER BY ALL""")[1]
    tracks = cat.query("SELECT survey_id, pothole_id, track_id, previous_survey_id, previous_pothole_id "
                       "FROM pothole_tracks ORDER BY ALL")[1]
    return potholes, tracks


def lat_lon_errors(store: Path, truth: dict[str, list[dict]]) -> list[float]:
    import pyproj

    to_wgs84 = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    cat = Catalog(store / "catalog.duckdb")
    errors = []
    for survey, targets in truth.items():
        found = cat.rows("SELECT x, y, lat, lon FROM potholes WHERE survey_id = ?", [survey])
        for f, t in match(found, targets):
            if f is None or t is None:
                continue
            lon, lat = to_wgs84.transform(t["x"], t["y"])
            errors.append(max(abs(f["lat"] - lat), abs(f["lon"] - lon)))
    return errors


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", type=int, default=3)
    ap.add_argument("--surveys", type=int, default=2, help="surveys per route")
    ap.add_argument("--points", type=int, default=400_000, help="points per cloud")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        folder = Path(tmp)
        truth = make_inbox(folder / "inbox", args.routes, args.surveys, args.points)
        n = args.routes * args.surveys
        modes = [("serial", []), (f"--workers {args.workers}", ["--workers", str(args.workers)])]
        if importlib.util.find_spec("ray") is not None and not args.no_ray:
            modes.append((f"ray, {args.workers} CPUs", ["--executor", "ray", "--workers", str(args.workers)]))
        rows, reference = [], None
        for k, (name, extra) in enumerate(modes):
            store = folder / f"store{k}"
            load = os.getloadavg()[0]
            seconds, cpu, _ = nightly(folder / "inbox", store, extra)
            got = results(store)
            reference = reference or got
            rows.append((name, n, len(got[0]), len(got[1]), round(seconds, 1), round(seconds / rows[0][4], 2)
                         if rows else 1.0, round(cpu, 1) if "ray" not in name else "n/a", round(load, 1),
                         "yes" if got == reference else "NO"))
        print(f"{n} cloud drives on {args.routes} routes, {args.points} points each, {os.cpu_count()} CPUs; "
              "wall time of the whole `roadhealth nightly` command; load: 1-min load average at its start")
        print(format_table(["run", "drives", "potholes", "track rows", "wall_s", "vs serial", "cpu_s", "load",
                            "same result"], rows))
        errors = lat_lon_errors(folder / "store0", truth)
        geojson = folder / "potholes.geojson"
        subprocess.run([sys.executable, "-m", "flows.cli", "export", "--geojson", str(geojson), "--store",
                        str(folder / "store0")], cwd=ROOT, check=True, capture_output=True)
        features = len(json.loads(geojson.read_text())["features"])
        print()
        print(format_table(["figure", "value"], [
            ("potholes matched to truth", len(errors)),
            ("lat/lon error, max (deg)", f"{max(errors):.2e}" if errors else "n/a"),
            ("lat/lon error, median (deg)", f"{float(np.median(errors)):.2e}" if errors else "n/a"),
            ("GeoJSON features / potholes", f"{features} / {len(reference[0])}"),
        ]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
