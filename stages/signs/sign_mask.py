"""A pixel mask and outline per detected sign, which tightens the detector's loose axis-aligned box.

Box-prompted segmentation: GrabCut (OpenCV) by default, on an upsampled crop for small signs so
the box edges land between pixels; SAM (`segment_anything`) when the user gives a checkpoint and
has the package. Then outlier removal (largest component, holes filled,
pole trimmed) and the convex polygonal contour; the tight box is that contour's extent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.kitti import KittiStereo, read_detections
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main


@dataclass(frozen=True)
class SignMaskParams:
    method: str = "grabcut"  # grabcut | sam
    grabcut_iters: int = 3
    rect_margin_px: float = 2.0  # the prompt box grows by this much on each side
    context: float = 0.4  # crop = box grown by this fraction, for the colour models
    min_side_px: float = 4.0  # smaller boxes keep the detector box as mask
    upsample_to_px: float = 64.0  # small signs are segmented on an upsampled crop about this wide
    max_upsample: int = 8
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


def crop_around(img: np.ndarray, box, context: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The image around a box, grown by `context` of its size plus 4 px, and the crop's (x0, y0)."""
    h, w = img.shape[:2]
    u1, v1, u2, v2 = box
    cu, cv = (u2 - u1) * context + 4, (v2 - v1) * context + 4
    x0, y0 = max(0, int(np.floor(u1 - cu))), max(0, int(np.floor(v1 - cv)))
    x1, y1 = min(w, int(np.ceil(u2 + cu)) + 1), min(h, int(np.ceil(v2 + cv)) + 1)
    return img[y0:y1, x0:x1], (x0, y0)


def box_mask(shape: tuple[int, int], box, origin: tuple[int, int], scale: int, margin: float = 0.0) -> np.ndarray:
    """Pixels of a crop at `scale` x resolution that a box (image coordinates) covers."""
    u1, v1, u2, v2 = box
    x0, y0 = origin
    rx0, ry0 = max(0, int(np.floor((u1 - margin - x0 + 0.5) * scale))), max(0, int(np.floor((v1 - margin - y0 + 0.5) * scale)))
    rx1, ry1 = int(np.ceil((u2 + margin - x0 + 0.5) * scale)), int(np.ceil((v2 + margin - y0 + 0.5) * scale))
    mask = np.zeros(shape, bool)
    mask[ry0:ry1, rx0:rx1] = True
    return mask


def grabcut_mask(img: np.ndarray, box, p: SignMaskParams) -> tuple[np.ndarray, tuple[int, int], int]:
    """Foreground mask of a crop around the box, upsampled `scale` times, the crop's (x0, y0) and the scale.

    Small signs are segmented on a crop upsampled to about `upsample_to_px` across, which gives
    GrabCut enough pixels for its colour models and puts the mask's edges at sub-pixel precision.
    """
    crop, origin = crop_around(img, box, p.context)
    side = max(min(box[2] - box[0], box[3] - box[1]), 1.0)
    scale = int(np.clip(np.ceil(p.upsample_to_px / side), 1, p.max_upsample))
    if scale > 1:
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    rect = box_mask(crop.shape[:2], box, origin, scale, p.rect_margin_px)
    ys, xs = np.nonzero(rect)
    if side < p.min_side_px or not len(xs) or np.ptp(xs) < 3 or np.ptp(ys) < 3:
        return box_mask(crop.shape[:2], box, origin, scale), origin, scale
    gc = np.zeros(crop.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    r = (int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1)
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's generator: seeded per call, a mask is one function of its crop
    cv2.grabCut(crop, gc, r, bgd, fgd, p.grabcut_iters, cv2.GC_INIT_WITH_RECT)
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD), origin, scale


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
                raw, origin, scale = masks[0], (0, 0), 1
            else:
                raw, origin, scale = grabcut_mask(img, box, params)
            fine = clean_mask(raw)
            area_box = max((box[2] - box[0]) * (box[3] - box[1]), 1.0)
            if fine.sum() < params.min_fill * area_box * scale * scale:
                fallback += 1
                fine = box_mask(raw.shape, box, origin, scale)
            poly = (outline(fine, params.poly_epsilon) + 0.5) / scale - 0.5 + np.array(origin)
            ys, xs = np.nonzero(fine)
            tight[i] = [origin[0] - 0.5 + xs.min() / scale, origin[1] - 0.5 + ys.min() / scale,
                        origin[0] - 0.5 + (xs.max() + 1) / scale, origin[1] - 0.5 + (ys.max() + 1) / scale]
            hh, ww = fine.shape[0] // scale, fine.shape[1] // scale
            cover = fine[:hh * scale, :ww * scale].reshape(hh, scale, ww, scale).mean(axis=(1, 3))
            mask = cover >= 0.5 if (cover >= 0.5).any() else cover > 0
            out[f"mask_{i}"] = mask
            out[f"origin_{i}"] = np.array(origin)
            out[f"poly_{i}"] = poly
        io.rec.set_frame(frame)
        io.rec.boxes2d("/signs/camera/image/tight", np.array([tight[k] for k in idxs]).reshape(-1, 4),
                       colors=[(0, 200, 255)])
        io.rec.lines2d("/signs/camera/image/mask", [np.vstack([out[f"poly_{k}"], out[f"poly_{k}"][:1]]) for k in idxs],
                       labels=[dets[k]["cls"] for k in idxs], colors=[(0, 200, 255)])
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


def load_polygons(path: Path) -> list[np.ndarray]:
    """The outline polygon (k, 2), image pixels, of each detection from a sign_mask artifact."""
    with np.load(path) as z:
        return [z[f"poly_{i}"] for i in range(len(z["frame"]))]


STAGE = Stage(name="sign_mask", fn=sign_mask, params=SignMaskParams, inputs=("stereo", "detections"),
              outputs=("masks",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
