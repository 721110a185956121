"""Evaluation of sign boxes, at each step (init, rln, refined), against ground truth.

Reprojection error of a box = mean over its four edges of |edge_pred - edge_gt| divided by the GT
width (left/right edges) or GT height (top/bottom), x 100 %, averaged over signs; also 1 - IoU.
Where the truth has 3D, also: 3D centre error against range, size error and yaw error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.signs.sign_detect import box_iou
from stages.signs.sign_geometry import STEPS, wrap_angle
from storage.kitti import read_detections
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table


@dataclass(frozen=True)
class SignEvalParams:
    match_iou: float = 0.3
    near_range_m: float = 30.0  # the targets' "within 30 m"
    min_size_m: float = 0.5  # the yaw target's "signs >= 0.5 m"


def reprojection_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per box, in %: mean of |du1|/w, |dv1|/h, |du2|/w, |dv2|/h with the GT box's width w and height h."""
    pred, gt = np.asarray(pred, float).reshape(-1, 4), np.asarray(gt, float).reshape(-1, 4)
    w = np.maximum(gt[:, 2] - gt[:, 0], 1e-9)
    h = np.maximum(gt[:, 3] - gt[:, 1], 1e-9)
    err = np.abs(pred - gt) / np.stack([w, h, w, h], -1)
    return err.mean(1) * 100.0


def match(pred: list[dict], gt: list[dict], min_iou: float) -> list[tuple[int, int]]:
    """Greedy one-to-one matching by 2D IoU within each frame: (pred index, gt index) pairs."""
    pairs = []
    for frame in sorted({r["frame"] for r in pred}):
        pi = [i for i, r in enumerate(pred) if r["frame"] == frame]
        gi = [j for j, r in enumerate(gt) if r["frame"] == frame]
        if not pi or not gi:
            continue
        iou = box_iou([[pred[i][k] for k in ("u1", "v1", "u2", "v2")] for i in pi],
                      [[gt[j][k] for k in ("u1", "v1", "u2", "v2")] for j in gi])
        while iou.size and iou.max() >= min_iou:
            a, b = np.unravel_index(np.argmax(iou), iou.shape)
            pairs.append((pi[a], gi[b]))
            iou[a, :] = -1
            iou[:, b] = -1
    return pairs


def evaluate(rows: list[dict], gt: list[dict], p: SignEvalParams) -> tuple[list[dict], list[dict]]:
    """Rows with per-sign errors added (matched ones), and one summary row per step."""
    pairs = match(rows, gt, p.match_iou)
    has_3d = bool(gt) and all(k in gt[0] and gt[0][k] is not None for k in ("x", "z", "w", "h", "yaw"))
    steps = [s for s in STEPS if rows and f"{s}_x" in rows[0]]
    out = [dict(r) for r in rows]
    for r in out:
        r["gt_index"] = -1
    for i, j in pairs:
        g = gt[j]
        r = out[i]
        r["gt_index"] = j
        r.update({f"gt_{k}": g[k] for k in ("u1", "v1", "u2", "v2")})
        gbox = np.array([[g["u1"], g["v1"], g["u2"], g["v2"]]])
        for s in steps:
            pbox = np.array([[r[f"{s}_ru1"], r[f"{s}_rv1"], r[f"{s}_ru2"], r[f"{s}_rv2"]]])
            r[f"reproj_error_{s}"] = float(reprojection_error(pbox, gbox)[0])
            r[f"iou_{s}"] = float(box_iou(pbox, gbox)[0, 0])
            if has_3d:
                rng = float(np.linalg.norm([g["x"], g["y"], g["z"]]))
                r["gt_range_m"] = rng
                r.update({f"gt_{k}": g[k] for k in ("x", "y", "z", "w", "h", "t", "yaw")})
                r[f"centre_err_{s}"] = float(np.linalg.norm([r[f"{s}_x"] - g["x"], r[f"{s}_y"] - g["y"],
                                                              r[f"{s}_z"] - g["z"]]))
                r[f"size_err_{s}"] = float((abs(r[f"{s}_w"] - g["w"]) + abs(r[f"{s}_h"] - g["h"])) / 2)
                r[f"yaw_err_{s}"] = float(np.degrees(abs(wrap_angle(r[f"{s}_yaw"] - g["yaw"]))))
    summary = []
    matched = [out[i] for i, _ in pairs]
    for s in steps:
        row = {"step": s, "n_pred": len(rows), "n_gt": len(gt), "n_matched": len(pairs),
               "precision": len(pairs) / max(len(rows), 1), "recall": len(pairs) / max(len(gt), 1),
               "reproj_error_pct": _mean(r[f"reproj_error_{s}"] for r in matched),
               "one_minus_iou": _mean(1 - r[f"iou_{s}"] for r in matched)}
        if has_3d:
            near = [r for r in matched if r["gt_range_m"] <= p.near_range_m]
            big_near = [r for r in near if max(r["gt_w"], r["gt_h"]) >= p.min_size_m]
            row.update({
                "centre_err_m": _mean(r[f"centre_err_{s}"] for r in matched),
                "centre_err_pct_range": _mean(100 * r[f"centre_err_{s}"] / r["gt_range_m"] for r in matched),
                "centre_err_pct_range_near": _mean(100 * r[f"centre_err_{s}"] / r["gt_range_m"] for r in near),
                "size_err_m": _mean(r[f"size_err_{s}"] for r in matched),
                "yaw_err_deg": _mean(r[f"yaw_err_{s}"] for r in matched),
                "yaw_err_deg_near_big": _mean(r[f"yaw_err_{s}"] for r in big_near),
                "n_near": len(near), "n_near_big": len(big_near)})
        summary.append(row)
    return out, summary


def detection_figures(pred: list[dict], labels: list[dict], min_iou: float = 0.5, min_score: float = 0.0) -> dict:
    """2D detector precision and recall against labelled boxes (one-to-one matches at IoU >= `min_iou`).

    Labels of class `dontcare` mark signs too small to label and sign-like clutter (bollards): an unmatched
    detection lying mostly (>= half its area) inside one is neither a hit nor a false positive."""
    pred = [r for r in pred if r.get("score", 1.0) >= min_score]
    care = [g for g in labels if g["cls"] != "dontcare"]
    ignore = [g for g in labels if g["cls"] == "dontcare"]
    hit = {i for i, _ in match(pred, care, min_iou)}
    n_ignored = 0
    for i, r in enumerate(pred):
        if i in hit:
            continue
        box = np.array([r["u1"], r["v1"], r["u2"], r["v2"]], float)
        area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-9)
        for g in (g for g in ignore if g["frame"] == r["frame"]):
            lt = np.maximum(box[:2], [g["u1"], g["v1"]])
            rb = np.minimum(box[2:], [g["u2"], g["v2"]])
            if np.prod(np.clip(rb - lt, 0, None)) >= 0.5 * area:
                n_ignored += 1
                break
    tp, fp = len(hit), len(pred) - len(hit) - n_ignored
    return {"n_labels": len(care), "n_detections": len(pred), "tp": tp, "fp": fp, "fn": len(care) - tp,
            "ignored": n_ignored, "precision": tp / max(tp + fp, 1), "recall": tp / max(len(care), 1)}


def _mean(values) -> float:
    v = list(values)
    return float(np.mean(v)) if v else float("nan")


def read_truth(path) -> list[dict]:
    """Ground truth: our signs_truth.parquet, a label_2 folder, or a detections-style CSV/Parquet."""
    rows = read_detections(path)
    if not rows:
        raise StageError(f"{path}: no ground-truth signs")
    return rows


def format_summary(summary: list[dict]) -> str:
    """A table: one line per step."""
    lines = []
    for s in summary:
        line = (f"{s['step']:>8}: reprojection error {s['reproj_error_pct']:6.2f}%  1-IoU {s['one_minus_iou']:.3f}"
                f"  ({s['n_matched']}/{s['n_gt']} signs, precision {s['precision']:.2f})")
        if "centre_err_m" in s:
            line += (f"  centre {s['centre_err_m']:.3f} m ({s['centre_err_pct_range']:.2f}% of range, "
                     f"{s['centre_err_pct_range_near']:.2f}% within 30 m)  size {s['size_err_m']:.3f} m"
                     f"  yaw {s['yaw_err_deg']:.1f} deg ({s['yaw_err_deg_near_big']:.1f} deg big+near)")
        lines.append(line)
    return "\n".join(lines)


def sign_eval(io: StageIO, params: SignEvalParams) -> None:
    """Per-sign errors (sign_boxes.parquet) and the per-step summary (eval.parquet)."""
    rows = read_rows(io.input("boxes"))
    out, summary = evaluate(rows, read_truth(io.input("gt")), params)
    write_table(io.output("boxes", "sign_boxes.parquet", kind="sign_boxes"), out)
    write_table(io.output("eval", "eval.parquet", kind="table"), summary)
    for s in summary:
        io.metric(f"reproj_error_pct_{s['step']}", s["reproj_error_pct"])
    io.rec.text("/signs/eval", format_summary(summary))


STAGE = Stage(name="sign_eval", fn=sign_eval, params=SignEvalParams, inputs=("boxes", "gt"),
              outputs=("boxes", "eval"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
