"""A pixel mask and outline per detected sign, which tightens the detector's loose axis-aligned box.

Box-prompted segmentation: GrabCut (OpenCV) by default, SAM (`segment_anything`) when the user
gives a checkpoint and has the package. Then outlier removal (largest component, holes filled,
pole trimmed) and the convex polygonal contour; the tight box is that contour's extent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.kitti import KittiStereo, read_detections
from storage.stage import Stage, StageError, StageIO, stage_main


@dataclass(frozen=True)
class SignMaskParams:
    method: str = "grabcut"  # grabcut | sam
    grabcut_iters: int = 3
    rect_margin_px: float = 2.0  # the prompt box grows by this much on each side
    context: float = 0.4  # crop = box grown by this fraction, for the colour models
    min_side_px: int = 8  # smaller boxes keep the detector box as mask
    min_fill: float = 0.25  # masks covering less of the box than this are rejected
    poly_epsilon: float = 0.02  # polygon simplification, fraction of the perimeter
    sam_checkpoint: str = ""
    sam_model: str = "vit_b"


def _sam_predictor(p: SignMaskParams):
    try:
        from segment_anything import SamPredictor, sam_model_registry
    except ImportError:
        raise StageError("method=sam needs the segment-anything package (pip install segment-anything)") from None
    if not p.sam_checkpoint or not Path(p.sam_checkpoint).is_file():
        raise StageError(f"method=sam needs sam_checkpoint pointing at a SAM .pth file, got {p.sam_checkpoint!r}")
    return SamPredictor(sam_model_registry[p.sam_model](checkpoint=p.sam_checkpoint))


def grabcut_mask(img: np.ndarray, box, p: SignMaskParams) -> tuple[np.ndarray, tuple[int, int]]:
    """Foreground mask of a crop around the box and the crop's (x0, y0) origin."""
    h, w = img.shape[:2]
    u1, v1, u2, v2 = box
    cu, cv = (u2 - u1) * p.context + 4, (v2 - v1) * p.context + 4
    x0, y0 = max(0, int(np.floor(u1 - cu))), max(0, int(np.floor(v1 - cv)))
    x1, y1 = min(w, int(np.ceil(u2 + cu)) + 1), min(h, int(np.ceil(v2 + cv)) + 1)
    crop = img[y0:y1, x0:x1]
    m = p.rect_margin_px
    rx0, ry0 = max(0, int(np.floor(u1 + 0.5 - m)) - x0), max(0, int(np.floor(v1 + 0.5 - m)) - y0)
    rx1, ry1 = min(x1 - x0, int(np.ceil(u2 + 0.5 + m)) - x0), min(y1 - y0, int(np.ceil(v2 + 0.5 + m)) - y0)
    rect_mask = np.zeros(crop.shape[:2], np.uint8)
    rect_mask[ry0:ry1, rx0:rx1] = 1
    if min(u2 - u1, v2 - v1) < p.min_side_px or rx1 - rx0 < 3 or ry1 - ry0 < 3:
        return rect_mask.astype(bool), (x0, y0)
    gc = np.zeros(crop.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(crop, gc, (rx0, ry0, rx1 - rx0, ry1 - ry0), bgd, fgd, p.grabcut_iters, cv2.GC_INIT_WITH_RECT)
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD), (x0, y0)


def clean_mask(mask: np.ndarray) -> np.ndarray:
    """Largest component with its holes filled (the symbol), and a thin pole below it trimmed."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    big = lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    contours, _ = cv2.findContours(big.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    rows = np.flatnonzero(filled.any(1))
    widths = filled[rows].sum(1)
    narrow = widths <= 0.25 * widths.max()
    run = 0
    while run < len(rows) and narrow[len(rows) - 1 - run]:
        run += 1
    if run >= 3 and np.std(widths[len(rows) - run:]) <= 1.5:
        filled[rows[len(rows) - run:]] = 0
    return filled.astype(bool)


def outline(mask: np.ndarray, epsilon: float) -> np.ndarray:
    """Convex polygon (k, 2) of the mask in crop pixel coordinates."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    hull = cv2.convexHull(np.vstack(contours))
    poly = cv2.approxPolyDP(hull, epsilon * cv2.arcLength(hull, True), True)
    return poly.reshape(-1, 2).astype(np.float64)


def sign_mask(io: StageIO, params: SignMaskParams) -> None:
    """Per detection: mask crop, polygon and the tightened box (masks.npz)."""
    if params.method not in ("grabcut", "sam"):
        raise StageError(f"method must be grabcut or sam, got {params.method!r}")
    ds = KittiStereo.open(io.input("stereo"))
    dets = read_detections(io.input("detections"))
    predictor = _sam_predictor(params) if params.method == "sam" else None
    out: dict[str, np.ndarray] = {}
    tight: list = [None] * len(dets)
    fallback = 0
    by_frame: dict[str, list[int]] = {}
    for i, d in enumerate(dets):
        by_frame.setdefault(d["frame"], []).append(i)
    for frame, idxs in by_frame.items():
        img = ds.image(frame, 2)
        if predictor is not None:
            predictor.set_image(img[..., ::-1])
        for i in idxs:
            d = dets[i]
            box = (d["u1"], d["v1"], d["u2"], d["v2"])
            if predictor is not None:
                masks, _, _ = predictor.predict(box=np.array(box), multimask_output=False)
                raw, origin = masks[0], (0, 0)
            else:
                raw, origin = grabcut_mask(img, box, params)
            mask = clean_mask(raw)
            area_box = max((box[2] - box[0]) * (box[3] - box[1]), 1.0)
            if mask.sum() < params.min_fill * area_box:
                fallback += 1
                mask = np.zeros_like(raw, dtype=bool)
                x0, y0 = origin
                mask[max(0, int(round(box[1] + 0.5)) - y0):int(round(box[3] + 0.5)) - y0,
                     max(0, int(round(box[0] + 0.5)) - x0):int(round(box[2] + 0.5)) - x0] = True
            poly = outline(mask, params.poly_epsilon) + np.array(origin)
            ys, xs = np.nonzero(mask)
            tb = [xs.min() + origin[0] - 0.5, ys.min() + origin[1] - 0.5,
                  xs.max() + origin[0] + 0.5, ys.max() + origin[1] + 0.5]
            tight[i] = tb
            out[f"mask_{i}"] = mask
            out[f"origin_{i}"] = np.array(origin)
            out[f"poly_{i}"] = poly
        io.rec.boxes2d(f"/signs/{frame}/boxes2d/tight", np.array([tight[k] for k in idxs]).reshape(-1, 4))
    out["frame"] = np.array([d["frame"] for d in dets], dtype=str)
    out["cls"] = np.array([d["cls"] for d in dets], dtype=str)
    out["score"] = np.array([d["score"] for d in dets], dtype=np.float64)
    out["det_box"] = np.array([[d["u1"], d["v1"], d["u2"], d["v2"]] for d in dets], dtype=np.float64).reshape(-1, 4)
    out["box"] = np.array(tight, dtype=np.float64).reshape(-1, 4)
    np.savez_compressed(io.output("masks", "masks.npz", kind="masks"), **out)
    io.metric("n_masks", len(dets))
    io.metric("n_fallback_to_box", fallback)
    if fallback:
        io.warn(f"{fallback} of {len(dets)} masks fell back to the detector box")


def load_masks(path: Path) -> tuple[dict[str, np.ndarray], list[tuple[np.ndarray, tuple[int, int]]]]:
    """Table arrays and the (mask, origin) of each detection from a sign_mask artifact."""
    with np.load(path) as z:
        table = {k: z[k] for k in ("frame", "cls", "score", "det_box", "box")}
        masks = [(z[f"mask_{i}"], tuple(int(v) for v in z[f"origin_{i}"])) for i in range(len(table["frame"]))]
    return table, masks


STAGE = Stage(name="sign_mask", fn=sign_mask, params=SignMaskParams, inputs=("stereo", "detections"),
              outputs=("masks",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
