"""Study 2 figures: stereo depth on real GT pairs, the report's table on held-out generated scenes,
stereo and LiDAR refinement, the flow's detector's precision and recall (held-out generated frames,
and the real KITTI odometry frames against our own labels in bench/labels), those real frames end to
end (timing, sign position stability), the sign inventory on them from KITTI's poses (with our labels
as an oracle detector, the fusion alone, and with the default detector) and on a generated drive past
fixed signs, and the default detector (colour proposals + SignVerifier) on real photos it never saw
(GTSDB validation split, KITTI labels, sign-free frames, speed).

    python -m bench.signs [--data ../shared/data] [--out bench_out/signs] [--frames N] [--only SECTION ...]
    python -m bench.signs --only detector           (the detector on real photos only)
    python -m bench.signs --only generated --flow-detector proposals   (the flow with another detector)

Prints tables of figures (not pass/fail); the targets are shown beside them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from flows.signs import draw_boxes, generate, run_signs
from stages.signs import rln, sign_detect, sign_net, sign_verifier
from stages.signs.sign_detect import box_iou
from stages.signs.sign_eval import detection_figures, format_summary, match
from stages.signs.stereo_depth import StereoDepthParams, fill_holes, sgbm_disparity
from storage.kitti import KittiStereo, read_detections, write_detections
from storage.runner import Session
from storage.tables import read_rows

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LABELS = Path(__file__).parent / "labels" / "kitti_odom02_signs.csv"  # our own 2D sign boxes for those frames
# our labels of the real signs GTSDB's photos hold and its truth leaves out (plates, signs under 16 px)
GTSDB_UNLABELLED = Path(__file__).parent / "labels" / "gtsdb_unlabelled_signs.csv"


def read_pfm(path: Path) -> np.ndarray:
    """Middlebury PFM disparity (rows stored bottom to top; inf = unknown)."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        w, h = (int(x) for x in f.readline().split())
        scale = float(f.readline())
        data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4")
    channels = 3 if kind == b"PF" else 1
    return np.flipud(data.reshape(h, w, channels)[..., 0] if channels == 3 else data.reshape(h, w))


def depth_figures(disp: np.ndarray, gt: np.ndarray, focal_baseline: float, doffs: float = 0.0) -> dict:
    """D1-all (|err| > 3 px and > 5 %) over GT pixels (no prediction counts as an error), and depth abs-rel."""
    known = np.isfinite(gt) & (gt > 0)
    err = np.abs(disp - gt)
    bad = known & ((disp <= 0) | ((err > 3) & (err > 0.05 * gt)))
    both = known & (disp > 0)
    z, z_gt = focal_baseline / (disp[both] + doffs), focal_baseline / (gt[both] + doffs)
    return {"D1_all_pct": 100 * bad.sum() / known.sum(), "abs_rel": float(np.mean(np.abs(z - z_gt) / z_gt)),
            "density_pct": 100 * both.sum() / known.sum()}


def bench_stereo(data: Path) -> list[tuple]:
    rows = []
    k = data / "stereo_gt_sttr" / "KITTI_2015" / "training"
    if k.is_dir():
        left, right = cv2.imread(str(k / "image_2" / "000046_10.png")), cv2.imread(str(k / "image_3" / "000046_10.png"))
        gt = cv2.imread(str(k / "disp_occ_0" / "000046_10.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
        t0 = time.perf_counter()
        disp, valid = sgbm_disparity(left, right, StereoDepthParams())
        filled = fill_holes(disp, valid)
        dt = time.perf_counter() - t0
        rows.append(("KITTI 2015 000046 (LR-checked)", depth_figures(np.where(valid, disp, 0), gt, 721.5 * 0.54), dt))
        rows.append(("KITTI 2015 000046 (holes filled)", depth_figures(filled, gt, 721.5 * 0.54), dt))
    m = data / "stereo_gt_sttr" / "MIDDLEBURY_2014" / "trainingQ" / "Motorcycle"
    if m.is_dir():
        calib = dict(line.split("=", 1) for line in (m / "calib.txt").read_text().splitlines() if "=" in line)
        f = float(calib["cam0"].strip("[").split()[0])
        left, right = cv2.imread(str(m / "im0.png")), cv2.imread(str(m / "im1.png"))
        gt = read_pfm(m / "disp0GT.pfm")
        t0 = time.perf_counter()
        disp, valid = sgbm_disparity(left, right, StereoDepthParams(num_disparities=96))
        filled = fill_holes(disp, valid)
        dt = time.perf_counter() - t0
        fb, doffs = f * float(calib["baseline"]) / 1000.0, float(calib["doffs"])
        rows.append(("Middlebury Motorcycle Q (LR-checked)", depth_figures(np.where(valid, disp, 0), gt, fb, doffs), dt))
        rows.append(("Middlebury Motorcycle Q (holes filled)", depth_figures(filled, gt, fb, doffs), dt))
    return rows


def bench_generated(out: Path, n_sets: int, frames: int, lidar: bool, supersample: int = 2,
                    detector: str = sign_detect.SignDetectParams.detector) -> list[tuple[str, list[dict]]]:
    """The flow with `detector` on held-out scenes (seeds 900+: unseen by RLN/detector training)."""
    dirs = generate(out / "scenes", n_sets, frames, 900, lidar=lidar, supersample=supersample)
    summaries = {}
    with Session.open(None, survey_id="bench-signs", flow="bench-signs") as session:
        for d in dirs:
            for source in ("stereo", "lidar") if lidar else ("stereo",):
                results = run_signs(session, d, {"sign_refine": {"source": source}, "sign_detect": {"detector": detector}},
                                    gt=d / "signs_truth.parquet")
                summaries.setdefault(source, []).append(read_rows(results["sign_eval"].outputs["boxes"].path))
            detected = results["sign_detect"].outputs["detections"].path
            dets = [{**r, "frame": f"{d.name}/{r['frame']}"} for r in read_detections(detected)]
            truth = [{**r, "frame": f"{d.name}/{r['frame']}"} for r in read_detections(d / "signs_truth.parquet")]
            summaries.setdefault("detections", []).append((dets, truth))
    detections = summaries.pop("detections")
    return [(source, sum(per, [])) for source, per in summaries.items()], \
        detection_figures(sum((a for a, _ in detections), []), sum((b for _, b in detections), []))


def summarise(rows: list[dict], truth_total: int) -> list[dict]:
    """Per-step summary over all held-out scenes, from the per-sign rows."""
    from stages.signs.sign_eval import _mean

    matched = [r for r in rows if r.get("gt_index", -1) >= 0]
    out = []
    for s in ("init", "rln", "refined"):
        near = [r for r in matched if r["gt_range_m"] <= 30.0]
        big_near = [r for r in near if max(r["gt_w"], r["gt_h"]) >= 0.5]
        out.append({"step": s, "n_pred": len(rows), "n_gt": truth_total, "n_matched": len(matched),
                    "precision": len(matched) / max(len(rows), 1), "recall": len(matched) / max(truth_total, 1),
                    "reproj_error_pct": _mean(r[f"reproj_error_{s}"] for r in matched),
                    "one_minus_iou": _mean(1 - r[f"iou_{s}"] for r in matched),
                    "centre_err_m": _mean(r[f"centre_err_{s}"] for r in matched),
                    "centre_err_pct_range": _mean(100 * r[f"centre_err_{s}"] / r["gt_range_m"] for r in matched),
                    "centre_err_pct_range_near": _mean(100 * r[f"centre_err_{s}"] / r["gt_range_m"] for r in near),
                    "size_err_m": _mean(r[f"size_err_{s}"] for r in matched),
                    "yaw_err_deg": _mean(r[f"yaw_err_{s}"] for r in matched),
                    "yaw_err_deg_near_big": _mean(r[f"yaw_err_{s}"] for r in big_near)})
    return out


def by_range(rows: list[dict]) -> list[str]:
    lines = []
    for lo, hi in ((5, 15), (15, 30), (30, 45), (45, 61)):
        sel = [r for r in rows if r.get("gt_index", -1) >= 0 and lo <= r["gt_range_m"] < hi]
        if sel:
            ce = [100 * r["centre_err_refined"] / r["gt_range_m"] for r in sel]
            rect = [r["yaw_err_refined"] for r in sel if r["cls"] == "rectangle"]
            known = [r["yaw_err_refined"] for r in sel if r["cls"] != "rectangle"]
            lines.append(f"  {lo:>2}-{hi:<2} m: {len(sel):3d} signs  centre err {np.mean(ce):5.2f}% of range "
                         f"(median {np.median(ce):5.2f}%)  yaw init {np.mean([r['yaw_err_init'] for r in sel]):5.1f} "
                         f"-> refined {np.mean([r['yaw_err_refined'] for r in sel]):5.1f} deg "
                         f"(known-aspect shapes {np.mean(known) if known else np.nan:4.1f} n={len(known)}, rectangles "
                         f"{np.mean(rect) if rect else np.nan:4.1f} n={len(rect)})  reproj "
                         f"{np.mean([r['reproj_error_init'] for r in sel]):5.2f}% -> "
                         f"{np.mean([r['reproj_error_rln'] for r in sel]):5.2f}%")
    return lines


def format_detection(f: dict) -> str:
    return (f"precision {f['precision']:.2f} recall {f['recall']:.2f} at IoU >= 0.5 ({f['tp']} hits of {f['n_labels']} "
            f"signs, {f['fp']} false positives, {f['ignored']} on dontcare regions)")


def draw_detections(ds: KittiStereo, dets: list[dict], labels: list[dict], out_dir: Path, min_iou: float = 0.5
                    ) -> list[Path]:
    """Left images with our labels (white; dontcare grey) and the detections: green where they hit a
    label, red where they are false positives (IoU >= min_iou one to one, as in detection_figures)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    care = [g for g in labels if g["cls"] != "dontcare"]
    hits = {i for i, _ in match(dets, care, min_iou)}
    paths = []
    for frame in sorted({g["frame"] for g in labels}):
        img = ds.image(frame, 2)
        for g in (g for g in labels if g["frame"] == frame):
            colour = (150, 150, 150) if g["cls"] == "dontcare" else (255, 255, 255)
            cv2.rectangle(img, (round(g["u1"]), round(g["v1"])), (round(g["u2"]), round(g["v2"])), colour, 1)
        for i, r in enumerate(dets):
            if r["frame"] == frame:
                colour = (0, 220, 0) if i in hits else (0, 0, 255)
                cv2.rectangle(img, (round(r["u1"]) - 1, round(r["v1"]) - 1), (round(r["u2"]) + 1, round(r["v2"]) + 1),
                              colour, 1)
        paths.append(out_dir / f"{frame}.png")
        cv2.imwrite(str(paths[-1]), img)
    return paths


SECTIONS = ["stereo", "detector", "generated", "kitti", "inventory", "route"]
POSES = "poses_02_first20_with_time.txt"  # KITTI's ground-truth poses of those frames


def bench_kitti(data: Path, out: Path, detector: str = sign_detect.SignDetectParams.detector) -> dict:
    """The default detector end to end on the KITTI odometry frames; its precision and recall against our labels
    (bench/labels); the sign inventory from the GT poses: one entry per labelled physical sign?"""
    root = data / "kitti_odom02_stereo"
    t0 = time.perf_counter()
    with Session.open(None, survey_id="bench-kitti-signs", flow="bench-signs") as session:
        results = run_signs(session, root, {"sign_detect": {"detector": detector}}, poses=root / POSES)
        rows = read_rows(results["sign_refine"].outputs["boxes"].path)
        dets = read_detections(results["sign_detect"].outputs["detections"].path)
        signs = read_rows(results["sign_inventory"].outputs["signs"].path)
        views = read_rows(results["sign_inventory"].outputs["views"].path)
        stage_s = {r.stage: r.seconds for r in session.results}
    wall = time.perf_counter() - t0
    draw_boxes(KittiStereo.open(root), rows, out / "kitti_images")
    labels = read_detections(LABELS)
    draw_detections(KittiStereo.open(root), dets, labels, out / "kitti_detections")
    return {"n_frames": len({r["frame"] for r in rows}), "n_boxes": len(rows), "wall_s": wall, "stage_s": stage_s,
            "signs": signs, "physical": physical_signs(signs, views, labels), "detector": detection_figures(dets, labels)}


def physical_signs(signs: list[dict], views: list[dict], labels: list[dict]) -> list[dict]:
    """Per physical sign of our labels (their notes name it): the inventory entries whose views hit its boxes."""
    care = [g for g in labels if g["cls"] != "dontcare"]
    physical: dict[str, list[dict]] = {}
    for g in care:
        physical.setdefault(g.get("note", g["cls"]), []).append(g)
    entries = []
    for name, lab in physical.items():
        hit_signs: dict[str, int] = {}
        for v in views:
            for g in lab:
                if g["frame"] == v["frame"] and box_iou([v["u1"], v["v1"], v["u2"], v["v2"]],
                                                        [g["u1"], g["v1"], g["u2"], g["v2"]])[0, 0] >= 0.5:
                    hit_signs[v["sign_id"]] = hit_signs.get(v["sign_id"], 0) + 1
        matched = [s for s in signs if s["sign_id"] in hit_signs]
        entries.append({"name": name, "n_label_frames": len(lab), "entries": matched,
                        "views_in_entries": [hit_signs[s["sign_id"]] for s in matched]})
    return entries


def bench_inventory(data: Path, out: Path) -> dict[str, dict]:
    """The inventory on the KITTI frames twice: our labels' boxes as an oracle detector (the fusion alone) and
    the default detector (end to end)."""
    root = data / "kitti_odom02_stereo"
    labels = read_detections(LABELS)
    oracle = out / "oracle_detections.csv"
    write_detections(oracle, [g for g in labels if g["cls"] != "dontcare"])
    res = {}
    for name, det in (("our labels as the detector", oracle), ("default detector", None)):
        t0 = time.process_time()
        with Session.open(None, survey_id="bench-kitti-inventory", flow="bench-signs") as session:
            results = run_signs(session, root, detections=det, poses=root / POSES)
            signs = read_rows(results["sign_inventory"].outputs["signs"].path)
            views = read_rows(results["sign_inventory"].outputs["views"].path)
            t_inv = next(r.seconds for r in session.results if r.stage == "sign_inventory")
        res[name] = {"signs": signs, "physical": physical_signs(signs, views, labels), "cpu_s": time.process_time() - t0,
                     "inventory_s": t_inv}
    return res


ROUTE_SIGNS = (("circle", -4.0, 25.0), ("rectangle", 4.5, 30.0), ("triangle", -5.0, 40.0), ("octagon", 5.5, 45.0),
               ("diamond", -4.5, 55.0), ("rectangle", 6.0, 60.0), ("circle", 5.0, 70.0), ("triangle", -6.0, 80.0))


def bench_route(out: Path, frames: int = 12) -> dict[str, list[dict]]:
    """The inventory on a generated drive past fixed signs (exact world truth, KITTI-size cameras 2 m a
    frame): with the truth's boxes as the detector (the fusion alone) and with the default detector."""
    from stages.synth.signs import RouteSign, SignSceneParams, make_sign_route

    route = out / "route"
    signs = [RouteSign(shape, x, z, yaw_deg=10.0 * (k % 3 - 1)) for k, (shape, x, z) in enumerate(ROUTE_SIGNS)]
    make_sign_route(SignSceneParams(n_frames=frames, seed=950, supersample=1, sign_supersample=4), signs, route)
    world = read_rows(route / "signs_world.parquet")
    res = {}
    for name, det in (("truth boxes as the detector", route / "signs_truth.parquet"), ("default detector", None)):
        with Session.open(None, survey_id="bench-route-inventory", flow="bench-signs") as session:
            results = run_signs(session, route, detections=det, poses=route / "poses.txt")
            entries = read_rows(results["sign_inventory"].outputs["signs"].path)
            views = read_rows(results["sign_inventory"].outputs["views"].path)
        truth = read_rows(route / "signs_truth.parquet")
        rows = []
        for w in world:
            mine = {(t["frame"], t["sign_id"]) for t in truth if t["sign_id"] == w["sign_id"]}
            boxes = {(t["frame"], (t["u1"], t["v1"], t["u2"], t["v2"])) for t in truth if (t["frame"], t["sign_id"]) in mine}
            hit = {v["sign_id"] for v in views for f, b in boxes
                   if v["frame"] == f and box_iou([v["u1"], v["v1"], v["u2"], v["v2"]], list(b))[0, 0] >= 0.5}
            got = [e for e in entries if e["sign_id"] in hit]
            err = [float(np.linalg.norm([e["x"] - w["x"], e["y"] - w["y"], e["z"] - w["z"]])) for e in got]
            rows.append({**w, "entries": got, "err_m": err})
        res[name] = rows
    return res


def print_route(res: dict[str, list[dict]]) -> None:
    for name, rows in res.items():
        print(f"\n## Sign inventory on a generated drive past {len(rows)} fixed signs (exact truth), {name}")
        print(f"{'sign':10s} {'world x, z':>12s} {'frames':>6s} {'entries':>7s} {'views':>9s} {'error m':>8s} "
              f"{'% range':>8s} {'std m':>6s} {'views scatter %':>15s}")
        def cells(values, fmt: str) -> str:
            return "/".join(format(v, fmt) for v in values) or "-"

        for r in rows:
            e = r["entries"]
            pct = [100 * v / x["range_min_m"] for v, x in zip(r["err_m"], e)]
            print(f"{r['cls']:10s} {r['x']:5.1f}, {r['z']:5.1f} {r['n_frames']:6d} {len(e):7d} "
                  f"{cells([x['n_views'] for x in e], 'd'):>9s} {cells(r['err_m'], '.2f'):>8s} {cells(pct, '.1f'):>8s} "
                  f"{cells([x['position_std_m'] for x in e], '.2f'):>6s} "
                  f"{cells([x['view_spread_pct_range'] for x in e], '.1f'):>15s}")
        seen = [r for r in rows if r["n_frames"] >= 3]
        one = [r for r in seen if len(r["entries"]) == 1]
        print(f"signs in view >= 3 frames: {len(seen)}; one entry each: {len(one)}; of those within 2% of range "
              f"(nearest view): {sum(r['err_m'][0] <= 0.02 * r['entries'][0]['range_min_m'] for r in one)}")


def print_inventory(signs: list[dict], physical: list[dict]) -> None:
    print(f"sign inventory from the GT poses: {len(signs)} entries, {sum(s['n_views'] >= 3 for s in signs)} seen in "
          f">= 3 frames (target: each labelled physical sign in view >= 3 frames is one entry, position std <= 2% of "
          f"range)")
    for e in physical:
        desc = "; ".join(f"{s['sign_id']} {s['cls']} {s['n_views']} views (frames {s['first_frame']}-{s['last_frame']}, "
                         f"range {s['range_min_m']:.1f}-{s['range_max_m']:.1f} m) at world "
                         f"({s['x']:.2f}, {s['y']:.2f}, {s['z']:.2f}) std {s['position_std_m']:.2f} m = "
                         f"{s['position_std_pct_range']:.1f}% of range, views scatter {s['view_spread_pct_range']:.1f}%, "
                         f"reprojection {s['reproj_rms_px']:.1f} px" for s in e["entries"]) or "no entry"
        print(f"  {e['name']} (labelled in {e['n_label_frames']} frames): {len(e['entries'])} entr"
              f"{'y' if len(e['entries']) == 1 else 'ies'}: {desc}")
    others = [s for s in signs if s["n_views"] >= 3 and not any(s in e["entries"] for e in physical)]
    for s in others[:5]:
        print(f"  unlabelled entry {s['sign_id']} {s['cls']} {s['n_views']} views, frames {s['first_frame']}-"
              f"{s['last_frame']}, std {s['position_std_pct_range']:.1f}% of range (check the pictures)")


def bench_detector(data: Path, weights: Path = sign_detect.DEFAULT_WEIGHTS) -> dict:
    """The default detector (colour proposals + SignVerifier; sign_detect's default and `signs detect`'s),
    or any weights `Detector` loads, on real photos it never saw: the GTSDB validation split recorded in
    its checkpoint (class-agnostic AP at IoU 0.5), our KITTI labels (precision/recall at the default
    score and the best recall at precision >= 0.8), sign-free KITTI frames (false positives), its speed."""
    det = sign_detect.Detector(weights)
    ckpt = torch.load(weights, map_location="cpu", weights_only=True)
    p, low = det.resolve(sign_detect.NetParams()), sign_detect.NetParams(min_score=0.05)
    res: dict = {"figures": ckpt.get("figures", {}), "bytes": weights.stat().st_size, "min_score": p.min_score,
                 "source": det.source, "weights": weights.name}
    gtsdb = data / "gtsdb_train"
    if (gtsdb / "gt.txt").is_file() and ckpt.get("val_stems"):
        images, boxes = sign_net.read_gtsdb(gtsdb)
        by_stem = {q.stem: q for q in images}
        val = [s for s in ckpt["val_stems"] if s in by_stem]
        truth = {s: np.array([b[:4] for b in boxes[s]]).reshape(-1, 4) for s in val}
        extra = sign_net.read_unlabelled_signs(GTSDB_UNLABELLED) if GTSDB_UNLABELLED.is_file() else {}
        ignore = sign_net.unlabelled_boxes(extra, val)
        ev = sign_verifier.evaluate(lambda img: det(img, low), [by_stem[s] for s in val], truth, ignore or None)
        at = ev["scores"] >= p.min_score
        res["gtsdb"] = {"n_images": len(val), "n_boxes": ev["n_boxes"], "ap50": ev["ap50_truth_only"],
                        "ap50_unlabelled_ignored": ev["ap50"], "n_ignored": sum(len(v) for v in ignore.values()),
                        "max_recall": float(ev["recall"][-1]) if len(ev["recall"]) else 0.0,
                        "precision": float(ev["precision"][at][-1]) if at.any() else float("nan"),
                        "recall": float(ev["recall"][at][-1]) if at.any() else 0.0}
        imgs = [cv2.imread(str(by_stem[s])) for s in val[:10]]
        for threads in (1, 2):
            torch.set_num_threads(threads)
            det(imgs[0], p)
            t0, c0 = time.perf_counter(), time.process_time()
            for img in imgs:
                det(img, p)
            res[f"images_per_s_{threads}"] = len(imgs) / (time.perf_counter() - t0)
            res[f"cpu_s_per_image_{threads}"] = (time.process_time() - c0) / len(imgs)
        torch.set_num_threads(1)
    root = data / "kitti_odom02_stereo"
    if root.is_dir():
        ds = KittiStereo.open(root)
        dets = [{"frame": f, **r} for f in ds.frames() for r in det(ds.image(f, 2), low)]
        labels = read_detections(LABELS)
        res["kitti"] = detection_figures(dets, labels, min_score=p.min_score)
        best = None
        for t in sorted({round(r["score"], 3) for r in dets}):
            f = detection_figures(dets, labels, min_score=t)
            if f["precision"] >= 0.8 and (best is None or f["recall"] > best[1]["recall"]):
                best = (t, f)
        res["kitti_best"] = best
    free = data / "kitti_object_vis_samples" / "image_2"
    if free.is_dir():
        res["sign_free"] = {q.stem: [r for r in det(cv2.imread(str(q)), p)] for q in sorted(free.glob("*.png"))}
    return res


def print_detector(d: dict) -> None:
    fig = d["figures"]
    print(f"\n## Sign detector ({d['source']}, {d['weights']}, {d['bytes'] / 1e6:.2f} MB) on real photos it never saw; "
          f"default score >= {d['min_score']:.2f}")
    if fig:
        cpu = f", {fig['train_cpu_seconds'] / 60:.1f} CPU min, {fig['threads']} threads" if "train_cpu_seconds" in fig else ""
        print(f"trained: `{fig.get('command', '?')}`: {fig.get('n_train_images')} GTSDB photos, "
              f"{fig.get('train_seconds', float('nan')) / 60:.1f} min on {fig.get('device')}{cpu}")
    print(f"{'set':44s} {'AP@0.5':>7s} {'precision':>9s} {'recall':>7s} {'target':>28s}")
    if "gtsdb" in d:
        g = d["gtsdb"]
        print(f"{'GTSDB validation split (' + str(g['n_images']) + ' photos, ' + str(g['n_boxes']) + ' signs)':44s} "
              f"{g['ap50']:7.3f} {'':>9s} {'':>7s} {'AP >= 0.90':>28s}  (its labels only: a real sign they "
              f"leave out counts as false)")
        print(f"{'  ignoring ' + str(g['n_ignored']) + ' real signs GTSDB leaves unlabelled':44s} "
              f"{g['ap50_unlabelled_ignored']:7.3f} {g['precision']:9.3f} {g['recall']:7.3f} {'':>28s}  (max recall "
              f"{g['max_recall']:.3f}; P/R at the default score)")
    if "kitti" in d:
        k = d["kitti"]
        print(f"{'KITTI odometry 02, our ' + str(k['n_labels']) + ' labels':44s} {'':>7s} {k['precision']:9.3f} "
              f"{k['recall']:7.3f} {'recall >= 0.9 at P >= 0.8':>28s}")
        if d.get("kitti_best"):
            t, b = d["kitti_best"]
            print(f"{'  best recall at precision >= 0.8 (score ' + format(t, '.2f') + ')':44s} {'':>7s} "
                  f"{b['precision']:9.3f} {b['recall']:7.3f}")
        else:
            print("  no score threshold reaches precision 0.8 on the KITTI labels")
    if "sign_free" in d:
        n = sum(len(v) for v in d["sign_free"].values())
        print(f"sign-free KITTI frames ({', '.join(d['sign_free'])}): {n} false positive(s) (target 0)"
              + "".join(f"; {f}: {r['cls']} {r['score']:.2f} at {r['u1']:.0f},{r['v1']:.0f}"
                        for f, rows in d["sign_free"].items() for r in rows))
    for threads in (1, 2):
        if f"images_per_s_{threads}" in d:
            print(f"speed at 1360x800, {threads} thread(s): {d[f'images_per_s_{threads}']:.1f} images/s "
                  f"({d[f'cpu_s_per_image_{threads}']:.2f} CPU s an image; target >= 5 images/s on 2 cores)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.signs", description=__doc__)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("bench_out/signs"))
    ap.add_argument("--sets", type=int, default=6,
                    help="held-out generated scene folders (seeds 900+; 6: ~20 rectangles at 15-30 m, 3 gave 11)")
    ap.add_argument("--frames", type=int, default=8, help="frames per held-out folder")
    ap.add_argument("--supersample", type=int, default=4,
                    help="held-out scenes rendered with this many samples per pixel side (default 4: with 2, every "
                         "edge lands on a half pixel, a ~0.3 px disparity error no real camera has; the RLN is "
                         "trained on 4x4 windows around its signs)")
    ap.add_argument("--skip", nargs="*", default=[], choices=SECTIONS)
    ap.add_argument("--only", nargs="*", default=None, choices=SECTIONS,
                    help="run just these sections (e.g. --only inventory)")
    ap.add_argument("--detector", type=Path, default=sign_detect.DEFAULT_WEIGHTS,
                    help="weights for the detector section (default: the stereo flow's default detector's; "
                         "stages/signs/weights/sign_net.pt: SignNet)")
    ap.add_argument("--flow-detector", choices=sign_detect.DETECTORS, default=sign_detect.SignDetectParams.detector,
                    help="sign_detect's detector in the generated and KITTI flows (default: the flow's default)")
    args = ap.parse_args(argv)
    if args.only is not None:
        args.skip = [s for s in SECTIONS if s not in args.only]
    torch.set_num_threads(1)  # tiny nets: one thread is faster than two on a shared CPU
    args.out.mkdir(parents=True, exist_ok=True)
    if "stereo" not in args.skip:
        print("## Stereo depth (SGBM) on real pairs with GT disparity")
        print(f"{'pair':40s} {'D1-all %':>9s} {'abs-rel':>8s} {'density %':>9s} {'seconds':>8s}")
        for name, fig, dt in bench_stereo(args.data):
            print(f"{name:40s} {fig['D1_all_pct']:9.2f} {fig['abs_rel']:8.3f} {fig['density_pct']:9.1f} {dt:8.2f}")
    if "detector" not in args.skip and args.detector.is_file():
        print_detector(bench_detector(args.data, args.detector))
    if "generated" not in args.skip:
        ckpt = torch.load(rln.DEFAULT_WEIGHTS, map_location="cpu", weights_only=True) if rln.DEFAULT_WEIGHTS.is_file() else {}
        fig = ckpt.get("figures", {})
        if fig:
            print("\n## RLN training figures of the shipped checkpoint (report: train 18.65% -> 0.97%, test 16.30% -> 0.57%)")
            for name in ("train", "test"):
                print(f"{name:>6}: {fig[f'{name}_reproj_error_init_pct']:.2f}% -> {fig[f'{name}_reproj_error_rln_pct']:.2f}%"
                      f"  ({fig[f'n_{name}']} {'samples: signs, perturbed and mirrored copies' if name == 'train' else 'signs'})"
                      + ("" if name == "train" else f", one pass; the flow runs {ckpt.get('passes', 1)}"))
        t0 = time.perf_counter()
        results, detector = bench_generated(args.out, args.sets, args.frames, lidar=True, supersample=args.supersample,
                                            detector=args.flow_detector)
        n_truth = sum(len(read_rows(d)) for d in sorted((args.out / "scenes").glob("scenes_*/signs_truth.parquet")))
        print(f"\n## Held-out generated scenes ({args.sets}x{args.frames} frames, seeds 900+, detector {args.flow_detector}), "
              f"{time.perf_counter() - t0:.0f} s")
        print("targets: reprojection after RLN <= 0.5%; centre <= 3% of range within 30 m; yaw <= 5 deg (>= 0.5 m, <= 30 m)")
        print(f"detector ({args.flow_detector}): {format_detection(detector)}")
        for source, rows in results:
            print(f"\n# refinement on {source} points")
            print(format_summary(summarise(rows, n_truth)))
            print("\n".join(by_range(rows)))
    if "kitti" not in args.skip and (args.data / "kitti_odom02_stereo").is_dir():
        k = bench_kitti(args.data, args.out, args.flow_detector)
        print(f"\n## Real KITTI odometry 02, {k['n_frames']} frames with detections, detector {args.flow_detector}, "
              "no GT boxes")
        print(f"whole flow {k['wall_s']:.1f} s (target <= 120 s on 2 cores); stages: "
              + ", ".join(f"{s} {v:.1f}s" for s, v in k["stage_s"].items()))
        print(f"detector against our labels ({LABELS.name}): {format_detection(k['detector'])}; "
              f"pictures in {args.out / 'kitti_detections'}")
        print(f"{k['n_boxes']} sign boxes; pictures in {args.out / 'kitti_images'}")
        print_inventory(k["signs"], k["physical"])
    if "route" not in args.skip:
        print_route(bench_route(args.out))
    if "inventory" not in args.skip and (args.data / "kitti_odom02_stereo").is_dir():
        for name, inv in bench_inventory(args.data, args.out).items():
            print(f"\n## Sign inventory on real KITTI odometry 02 ({POSES}), {name} "
                  f"({inv['cpu_s']:.0f} s CPU for the flow, {inv['inventory_s']:.2f} s the inventory)")
            print_inventory(inv["signs"], inv["physical"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
