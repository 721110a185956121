"""Tracking potholes between surveys against truth: frame alignment, link accuracy, growth error.

Each seed generates a road, a first survey in the world frame and a repeat survey weeks later in
an unrelated frame (potholes grown by known factors, some repaired, some new), runs both through
the pothole job and the comparison, and scores the links against the generator's truth links.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from bench.potholes import match
from flows.compare import compare_surveys
from flows.potholes import detect_potholes
from flows.store_cmds import format_table
from stages.synth import synth_cloud
from storage.runner import Session
from storage.store import Store
from storage.tables import read_rows, table_meta


def _survey(store: Store, survey_id: str, date: str, params: synth_cloud.SynthCloudParams) -> dict:
    with Session.open(store, survey_id=survey_id, survey_meta={"route_id": "bench", "survey_date": date},
                      flow="bench-compare") as session:
        synth = session.run(synth_cloud.STAGE, params, {})
        results = detect_potholes(session, synth.outputs["cloud"])
    truth = [{**t, "x": t["x_cloud"], "y": t["y_cloud"]} for t in read_rows(synth.outputs["truth_potholes"].path)
             if t["kind"] == "pothole" and t["covered"]]
    found = read_rows(results["potholes"].outputs["potholes"].path)
    return {"found": {f["pothole_id"]: f for f in found},
            "to_truth": {f["pothole_id"]: t for f, t in match(found, truth) if f is not None and t is not None},
            "world_from_cloud": np.array(table_meta(synth.outputs["truth_potholes"].path)["truth_world_from_cloud"]),
            "links": read_rows(synth.outputs["truth_links"].path)}


def bench_seed(seed: int, n_points: int, folder: Path) -> dict:
    store = Store(folder / f"store{seed}")
    base = dict(seed=seed, n_points=n_points)
    a = _survey(store, "a", "2026-09-01", synth_cloud.SynthCloudParams(**base))
    b = _survey(store, "b", "2026-10-13", synth_cloud.SynthCloudParams(**base, weeks_later=6.0, frame="local"))
    cmp = compare_surveys(store, "b", "a")
    T = np.array(table_meta(cmp["result"].outputs["matches"].path)["current_to_previous"])
    # truth: b-cloud -> world -> a-cloud
    T_true = np.linalg.inv(a["world_from_cloud"]) @ b["world_from_cloud"]
    rot_err = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2, -1, 1)))
    probe = np.array([30.0, 0.0, 0.0])
    probe_b = (np.linalg.inv(b["world_from_cloud"]) @ np.r_[probe, 1])[:3]
    pos_err = np.linalg.norm((T[:3, :3] @ probe_b + T[:3, 3]) - (T_true[:3, :3] @ probe_b + T_true[:3, 3]))
    true_links = {(r["old_id"], r["new_id"]) for r in b["links"] if r["status"] == "grown"}
    made = correct = 0
    growth_err = []
    for m in read_rows(cmp["result"].outputs["matches"].path):
        if m["status"] != "matched":
            continue
        tb, ta = b["to_truth"].get(m["pothole_id"]), a["to_truth"].get(m["previous_pothole_id"])
        if tb is None or ta is None:
            continue
        made += 1
        if (ta["pothole_id"], tb["pothole_id"]) in true_links:
            correct += 1
            found_change = b["found"][m["pothole_id"]]["max_depth_m"] - a["found"][m["previous_pothole_id"]]["max_depth_m"]
            growth_err.append(1000 * abs(found_change - (tb["max_depth_m"] - ta["max_depth_m"])))
    detected_pairs = sum(1 for r in b["links"] if r["status"] == "grown"
                         and any(t["pothole_id"] == r["old_id"] for t in a["to_truth"].values())
                         and any(t["pothole_id"] == r["new_id"] for t in b["to_truth"].values()))
    return {"seed": seed, "rot_err_deg": rot_err, "pos_err_m": pos_err, "links_made": made, "links_correct": correct,
            "trackable": detected_pairs, "true_grown": len(true_links),
            "growth_err_mm": float(np.median(growth_err)) if growth_err else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.compare", description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--points", type=int, default=1_000_000)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            r = bench_seed(seed, args.points, Path(tmp))
            rows.append((r["seed"], f"{r['rot_err_deg']:.3f}", f"{r['pos_err_m']:.3f}", r["true_grown"], r["trackable"],
                         r["links_made"], r["links_correct"],
                         f"{r['links_correct'] / r['links_made']:.2f}" if r["links_made"] else "n/a",
                         f"{r['links_correct'] / r['trackable']:.2f}" if r["trackable"] else "n/a",
                         f"{r['growth_err_mm']:.1f}"))
    print(format_table(["seed", "align_rot_deg", "align_pos_m@30m", "true_grown", "both_detected", "links_made",
                        "links_correct", "link_precision", "link_recall", "depth_growth_err_mm_median"], rows))
    print("both_detected: grown potholes found in both surveys (the most the tracker can link); "
          "link_recall is against that.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
