"""Platform overheads: what the runner, catalog and recording cost per stage run."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flows.store_cmds import format_table
from stages.potholes import pointcloud_import
from storage.pointcloud import Cloud, write_las
from storage.runner import Session
from storage.stage import run_plain

ROOT = Path(__file__).resolve().parent.parent


def _cloud(path: Path, n: int) -> Path:
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(0, 60, n), rng.uniform(0, 7, n), rng.normal(0, 0.003, n)]
    return write_las(path, Cloud(xyz=xyz, rgb=rng.integers(0, 255, (n, 3))))


def main(argv: list[str] | None = None) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for n in (100_000, 1_000_000):
            src = _cloud(tmp / f"c{n}.laz", n)
            t0 = time.perf_counter()
            run_plain(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": src}, tmp / f"plain{n}")
            plain = time.perf_counter() - t0
            store = tmp / f"store{n}"
            t0 = time.perf_counter()
            with Session.open(store, survey_id="bench") as s:
                s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": src})
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            with Session.open(store, survey_id="bench") as s:
                hit = s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(), {"source": src})
            cached = time.perf_counter() - t0
            rows.append((f"import {n:,} pts", f"{plain:.2f}", f"{first:.2f}", f"{first - plain:.2f}",
                         f"{cached:.3f}", hit.status))
        store = tmp / "store_writers"
        srcs = [_cloud(tmp / f"w{i}.laz", 50_000) for i in range(4)]
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-m", "flows.cli", "--store", str(store), "import", str(p),
                                   "--survey", f"w{i}"], cwd=ROOT, stdout=subprocess.DEVNULL)
                 for i, p in enumerate(srcs)]
        codes = [p.wait() for p in procs]
        writers = time.perf_counter() - t0
        gc_row = _bench_gc(tmp / "store_gc", [_cloud(tmp / f"gc{i}.laz", 2_000 + i) for i in range(20)])
    print(format_table(["case", "plain_s", "through_store_s", "overhead_s", "cache_hit_s", "second_run"], rows))
    print(f"\n4 concurrent CLI writers into one store: {writers:.1f} s wall, exit codes {codes}")
    print("\n" + format_table(["gc: surveys", "stage runs", "plan_s", "collect_s", "folders freed", "kept"], [gc_row]))
    print("\n" + format_table(["CLI answer (median of 5)", "seconds", "exit"], _bench_cli()))


def _bench_cli(repeats: int = 5) -> list[tuple]:
    """How long a user waits for help and for a usage error: the flows load no stage library for them."""
    rows = []
    for args in (["--help"], ["signs", "--help"], ["survey", "--help"], ["potholes"], ["pipelines", "survey"]):
        times, code = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            code = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=ROOT, capture_output=True).returncode
            times.append(time.perf_counter() - t0)
        rows.append((f"roadhealth {' '.join(args)}", f"{np.median(times):.2f}", code))
    return rows


def _bench_gc(store: Path, sources: list[Path]) -> tuple:
    """A store where every survey was imported twice with different units: half of it is superseded."""
    from storage.gc import collect, plan
    from storage.store import Store

    for i, src in enumerate(sources):
        for units in ("cm", "m"):
            with Session.open(store, survey_id=f"g{i}") as s:
                s.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(units=units), {"source": src})
    t0 = time.perf_counter()
    todo = plan(Store(store))
    planned = time.perf_counter() - t0
    t0 = time.perf_counter()
    done = collect(Store(store))
    return (len(sources), 2 * len(sources), f"{planned:.2f}", f"{time.perf_counter() - t0:.2f}", len(done.folders),
            todo.kept_artifacts)


if __name__ == "__main__":
    main()
