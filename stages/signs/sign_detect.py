"""2D sign detections per frame: an external detector's file, or our detector (SignNet).

SignNet (stages/signs/sign_net.py) is a small one-stage detector trained from scratch on real street
photos (GTSDB) with `roadhealth signs train-detector`; its weights ship in stages/signs/weights/ and
reach the stage as its optional `model` input (the pipelines' shipped default). A user's TorchScript
detector (image tensor in, list of {boxes, scores, labels} out, as torchvision detectors return) can
be that input instead.

Boxes are in the project's pixel coordinates: pixel centres at integers, so a box covering columns
a..b (inclusive) is u1 = a - 0.5, u2 = b + 0.5. `cls` is the sign's shape (rectangle, triangle,
circle, octagon, diamond), the vocabulary the later stages use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stages.signs import sign_net
from stages.signs.stereo_depth import select_frames
from storage.kitti import KittiStereo, read_detections, write_detections
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main

CLASSES = ("background", *sign_net.SHAPES)
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "sign_detector.pt"


@dataclass(frozen=True)
class SignDetectParams:
    min_score: float = 0.5  # GTSDB validation split: precision 0.57, recall 0.65 (python -m bench signs)
    max_height: int = 400  # images taller than this are scaled down to it first (GTSDB's 800 rows: half size)
    nms_iou: float = 0.5
    min_side_px: float = 4.0
    frames: str = ""


class Detector:
    """SignNet or a TorchScript detector, loaded once from a checkpoint file."""

    def __init__(self, path: Path):
        path = Path(path)
        if not path.is_file():
            raise StageError(f"{path}: no detector weights; train them with `roadhealth signs train-detector`")
        self.device = sign_net.pick_device()
        self.net = self.scripted = None
        try:
            self.net, _ = sign_net.load(path, self.device)
        except (ValueError, OSError, RuntimeError, KeyError, TypeError, AttributeError):
            try:
                self.scripted = torch.jit.load(str(path), map_location=self.device)
            except (RuntimeError, ValueError):
                raise StageError(f"{path}: neither SignNet weights nor a TorchScript detector") from None
        self.source = "torchscript" if self.scripted is not None else "signnet"

    def __call__(self, img: np.ndarray, p: SignDetectParams) -> list[dict]:
        if self.scripted is not None:
            return detect_torchscript(self.scripted, img, p, self.device)
        rows = []
        for d in sign_net.detect_image(self.net, img, p.min_score, p.max_height, self.device):
            if min(d["u2"] - d["u1"], d["v2"] - d["v1"]) >= p.min_side_px:
                rows.append({"u1": d["u1"], "v1": d["v1"], "u2": d["u2"], "v2": d["v2"], "cls": d["shape"],
                             "score": d["score"], "category": d["category"], "class_id": d["class_id"]})
        boxes = np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows]).reshape(-1, 4)
        return [rows[i] for i in nms(boxes, np.array([r["score"] for r in rows]), p.nms_iou)]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU (n, m) of boxes [u1 v1 u2 v2]."""
    a, b = np.asarray(a, float).reshape(-1, 4), np.asarray(b, float).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=-1)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=-1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    keep: list[int] = []
    for i in np.argsort(-scores):
        if all(box_iou(boxes[i], boxes[j])[0, 0] <= iou for j in keep):
            keep.append(int(i))
    return keep


def detect_torchscript(model, img: np.ndarray, p: SignDetectParams, device=None) -> list[dict]:
    x = torch.from_numpy(img[..., ::-1].copy()).permute(2, 0, 1).float().to(device or "cpu") / 255.0
    with torch.no_grad():
        out = model([x])
    out = out[1] if isinstance(out, tuple) else out  # scripted torchvision detectors return (losses, dets)
    det = out[0]
    rows = []
    for box, score, label in zip(det["boxes"].tolist(), det["scores"].tolist(), det["labels"].tolist()):
        if score >= p.min_score:
            rows.append({"u1": box[0], "v1": box[1], "u2": box[2], "v2": box[3], "cls": f"label{label}",
                         "score": float(score)})
    return rows


def sign_detect(io: StageIO, params: SignDetectParams) -> None:
    """Detections table (frame,u1,v1,u2,v2,cls,score): passthrough of a given file, else the detector."""
    ds = KittiStereo.open(io.input("stereo"))
    frames = select_frames(ds, params.frames)
    if "detections" in io.inputs:
        rows = [r for r in read_detections(io.input("detections")) if r["frame"] in set(frames)]
        rows = [{c: r[c] for c in ("frame", "u1", "v1", "u2", "v2", "cls", "score")} for r in rows]
        io.metric("source", "file")
    else:
        if "model" not in io.inputs:
            raise StageError("sign_detect: no detector: give detections or a model (the shipped default is "
                             f"{DEFAULT_WEIGHTS})")
        detector = Detector(io.input("model"))
        rows = []
        for frame in frames:
            rows.extend({"frame": frame, **r} for r in detector(ds.image(frame, 2), params))
        io.metric("source", detector.source)
    for frame in frames:
        boxes = [[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows if r["frame"] == frame]
        if boxes:
            io.rec.boxes2d(f"/signs/{frame}/boxes2d/detections", np.array(boxes),
                           labels=[r["cls"] for r in rows if r["frame"] == frame])
    write_detections(io.output("detections", "detections.parquet", kind="table"), rows)
    io.metric("n_detections", len(rows))


STAGE = Stage(name="sign_detect", fn=sign_detect, params=SignDetectParams, inputs=("stereo",),
              outputs=("detections",), optional_inputs=("detections", "model"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
