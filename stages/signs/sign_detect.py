"""2D sign detections per frame: an external detector's file, or one of our three detectors.

`detector="verifier"` (the default): colour proposals verified, classified and moved onto the sign by
a small crop CNN trained on real photos (GTSDB) and generated scenes (stages/signs/sign_verifier.py;
`roadhealth signs train-detector --gtsdb DIR`); weights stages/signs/weights/sign_verifier.pt, also
the `detect` pipeline's default, so plain photos and the stereo flow share one detector.

`detector="proposals"`: the older colour proposals scored by a tiny CNN (`SignClassifier`) trained on
generated scenes only (`roadhealth signs train-detector` without --gtsdb); weights sign_detector.pt.
It misses most real signs (KITTI labels: precision/recall 0.47/0.17).

`detector="net"`: SignNet (stages/signs/sign_net.py), a small one-stage net trained on GTSDB
(`train-detector --gtsdb DIR --kind net`); weights sign_net.pt.

The learned detectors (verifier, net) take the `net_*` params and `max_height`. The optional `model`
input is the chosen detector's checkpoint (without it, that detector's shipped weights); under any
detector it may instead be a user's TorchScript detector (image tensor in, list of {boxes, scores,
labels} out, as torchvision detectors return).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from stages.signs import sign_net
from stages.signs.stereo_depth import select_frames
from storage.kitti import KittiStereo, read_detections, write_detections
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main

CLASSES = ("background", "rectangle", "triangle", "circle", "octagon", "diamond")
CROP = 32
VERIFIER_WEIGHTS = Path(__file__).parent / "weights" / "sign_verifier.pt"  # the default detector's
CLASSIFIER_WEIGHTS = Path(__file__).parent / "weights" / "sign_detector.pt"  # detector=proposals
NET_WEIGHTS = Path(__file__).parent / "weights" / "sign_net.pt"  # SignNet
DEFAULT_WEIGHTS = VERIFIER_WEIGHTS
WEIGHTS = {"verifier": VERIFIER_WEIGHTS, "proposals": CLASSIFIER_WEIGHTS, "net": NET_WEIGHTS}
DETECTORS = tuple(WEIGHTS)
_HSV_RANGES = (  # (h_lo, h_hi, s_min, v_min) for the sign colour families in OpenCV's 0..180 hue
    (0, 10, 90, 60), (170, 180, 90, 60), (100, 130, 120, 50), (18, 35, 120, 100))


@dataclass(frozen=True)
class SignDetectParams:
    min_score: float = 0.9  # detector=proposals: best F1 on generated validation scenes (seeds 950-952)
    min_side_px: int = 5
    max_side_frac: float = 0.5  # proposals larger than this fraction of the image height are dropped
    nms_iou: float = 0.3
    white_max_sat: int = 45  # white plate pixels: saturation at most this (OpenCV 0..255) ...
    white_min_val: int = 180  # ... and value at least this
    frames: str = ""
    detector: str = "verifier"  # "verifier" (proposals + SignVerifier), "proposals" (+ SignClassifier), "net" (SignNet)
    net_min_score: float = -1.0  # the learned detectors' (verifier, net) params; -1: the detector's own (NetParams)
    net_nms_iou: float = -1.0
    net_min_side_px: float = -1.0
    max_height: int = 400  # SignNet: images taller than this are scaled down to it first

    def __post_init__(self):
        if self.detector not in DETECTORS:
            raise StageError(f"sign_detect: detector must be one of {', '.join(DETECTORS)}; got {self.detector!r}")


@dataclass(frozen=True)
class NetParams:
    """The learned detectors' params (the stereo flow's `net_*`, and detect_images's). -1: the detector's
    own, the values its weights were measured with (SignVerifier's NMS IoU 0.3 and sides >= 5 px differ from
    SignNet's 0.5 and 4 px; giving the verifier SignNet's cost 0.009 AP on the GTSDB validation split)."""

    # -1: the weights' own operating point: a SignVerifier checkpoint's score at precision 0.9 on its GTSDB
    # validation split (sign_verifier.pt: 0.971, recall 0.89 there), SignNet's 0.5 (precision 0.57, recall 0.65)
    min_score: float = -1.0
    max_height: int = 400  # images taller than this are scaled down to it first (GTSDB's 800 rows: half size)
    nms_iou: float = -1.0
    min_side_px: float = -1.0

    @classmethod
    def of(cls, p: SignDetectParams) -> NetParams:
        return cls(min_score=p.net_min_score, max_height=p.max_height, nms_iou=p.net_nms_iou,
                   min_side_px=p.net_min_side_px)


class SignClassifier(nn.Module):
    """Tiny CNN: a 32x32 crop around a proposal -> background or one of the sign shapes."""

    def __init__(self, n_classes: int = len(CLASSES)):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 4 * 4, 64), nn.ReLU(), nn.Linear(64, n_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def colour_proposals(img: np.ndarray, p: SignDetectParams) -> np.ndarray:
    """Boxes (n, 4) [u1 v1 u2 v2] of connected regions in sign colours, and of touching pairs of them.

    White counts as a sign colour (direction, street and bus-stop plates are white faces with a coloured
    strip, disc or border): only unsaturated and bright, so a blue sky (saturated) stays out. A face of
    two colours is two regions, hence the unions of regions whose boxes touch."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    masks = [(h >= lo) & (h < hi) & (s >= smin) & (v >= vmin) for lo, hi, smin, vmin in _HSV_RANGES]
    white = (s <= p.white_max_sat) & (v >= p.white_min_val)
    regions = []
    for m in (masks[0] | masks[1], masks[2], masks[3], white):
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        regions.extend([x - 0.5, y - 0.5, x + w - 0.5, y + hh - 0.5, area] for x, y, w, hh, area in stats[1:]
                       if max(w, hh) >= 3 and max(w, hh) <= p.max_side_frac * img.shape[0])
    reg = np.array(regions, dtype=np.float64).reshape(-1, 5)
    boxes = [r for r in reg if _plausible(r[:4], r[4], p, img.shape[0])]
    gap = 1.5
    for i in range(len(reg)):
        for j in range(i + 1, len(reg)):
            a, b = reg[i], reg[j]
            if a[0] - gap <= b[2] and b[0] - gap <= a[2] and a[1] - gap <= b[3] and b[1] - gap <= a[3]:
                union = np.r_[np.minimum(a[:2], b[:2]), np.maximum(a[2:4], b[2:4])]
                if _plausible(union, a[4] + b[4], p, img.shape[0]):
                    boxes.append(np.r_[union, a[4] + b[4]])
    return np.array([b[:4] for b in boxes], dtype=np.float64).reshape(-1, 4)


def _plausible(box: np.ndarray, area: float, p: SignDetectParams, img_h: int) -> bool:
    """A sign-sized, sign-shaped region: sides within limits, aspect 1:3 to 3:1, and not too hollow."""
    w, h = box[2] - box[0], box[3] - box[1]
    return bool(min(w, h) >= p.min_side_px and max(w, h) <= p.max_side_frac * img_h and 0.33 <= w / h <= 3.0
                and area >= 0.2 * w * h)


def warp_crops(img: np.ndarray, boxes: np.ndarray, pad: float, flags: int = cv2.INTER_AREA) -> np.ndarray:
    """(n, CROP, CROP, 3) crops (the image's dtype) of the boxes, padded by `pad` of their size on each side."""
    out = np.zeros((len(boxes), CROP, CROP, 3), img.dtype)
    dst = np.float32([[0, 0], [CROP, 0], [0, CROP]])
    for i, (u1, v1, u2, v2) in enumerate(boxes):
        du, dv = (u2 - u1) * pad, (v2 - v1) * pad
        src = np.float32([[u1 - du, v1 - dv], [u2 + du, v1 - dv], [u1 - du, v2 + dv]])
        out[i] = cv2.warpAffine(img, cv2.getAffineTransform(src, dst), (CROP, CROP), flags=flags,
                                borderMode=cv2.BORDER_REPLICATE)
    return out


def crops(img: np.ndarray, boxes: np.ndarray, pad: float = 0.15) -> torch.Tensor:
    """Normalised (n, 3, 32, 32) crops of the boxes, padded by a fraction of their size."""
    out = warp_crops(img, boxes, pad).astype(np.float32)
    return torch.from_numpy(out / 255.0 - 0.5).permute(0, 3, 1, 2).contiguous()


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


def _inside(inner: np.ndarray, outer: np.ndarray, frac: float = 0.7) -> bool:
    """Whether most of `inner` lies within a larger `outer` box: a sign's own symbol or coloured disc,
    found as a region of its own inside the plate."""
    lt, rb = np.maximum(inner[:2], outer[:2]), np.minimum(inner[2:], outer[2:])
    area = lambda b: max((b[2] - b[0]) * (b[3] - b[1]), 1e-9)  # noqa: E731
    return area(outer) > area(inner) and np.prod(np.clip(rb - lt, 0, None)) >= frac * area(inner)


def load_classifier(path: Path) -> SignClassifier:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model = SignClassifier()
        model.load_state_dict(state["model"] if "model" in state else state)
    except (OSError, RuntimeError, KeyError, TypeError) as exc:
        raise StageError(f"{path}: not SignClassifier weights ({type(exc).__name__})") from None
    return model.eval()


def detect_builtin(model: SignClassifier, img: np.ndarray, p: SignDetectParams) -> list[dict]:
    boxes = colour_proposals(img, p)
    if not len(boxes):
        return []
    with torch.no_grad():
        prob = torch.softmax(model(crops(img, boxes)), 1).numpy()
    score = 1.0 - prob[:, 0]
    ok = np.flatnonzero(score >= p.min_score)
    keep = [ok[i] for i in nms(boxes[ok], score[ok], p.nms_iou)]
    keep = [i for i in keep if not any(j != i and _inside(boxes[i], boxes[j]) for j in keep)]
    return [{"u1": boxes[i, 0], "v1": boxes[i, 1], "u2": boxes[i, 2], "v2": boxes[i, 3],
             "cls": CLASSES[1 + int(np.argmax(prob[i, 1:]))], "score": float(score[i])} for i in keep]


class Detector:
    """SignVerifier, SignNet or a TorchScript detector, loaded once from a checkpoint file; called with
    NetParams."""

    def __init__(self, path: Path):
        path = Path(path)
        if not path.is_file():
            raise StageError(f"{path}: no detector weights; train them with "
                             "`roadhealth signs train-detector --gtsdb DIR`")
        from stages.signs import sign_verifier

        self.device = sign_net.pick_device()
        self.net = self.scripted = self.verifier = self.proposer = None
        self.operating_score = 0.5
        errors = (ValueError, OSError, RuntimeError, KeyError, TypeError, AttributeError)
        try:
            self.verifier, ckpt, self.proposer = sign_verifier.load(path, self.device)
            # the verifier's scores pile up near 1 (KITTI at 0.5: 498 false positives in 20 frames; at its
            # precision-0.9 point on GTSDB: 3)
            self.operating_score = float(ckpt.get("figures", {}).get("score_at_precision_0.9", 0.5))
        except errors:
            try:
                self.net, _ = sign_net.load(path, self.device)
            except errors:
                try:
                    self.scripted = torch.jit.load(str(path), map_location=self.device)
                except (RuntimeError, ValueError):
                    raise StageError(f"{path}: neither SignVerifier nor SignNet weights nor a TorchScript detector "
                                     "(the proposals' classifier weights go with detector=proposals)") from None
        self.source = "torchscript" if self.scripted is not None else "signnet" if self.net is not None else "verifier"
        for net in (self.verifier, self.proposer, self.net):  # channels-last weights, as their inputs are
            if net is not None:
                sign_net.fold_batchnorm(net).to(memory_format=torch.channels_last)

    def resolve(self, p: NetParams) -> NetParams:
        """`p` with its -1s replaced by this detector's own values."""
        if self.verifier is not None:
            from stages.signs.sign_verifier import VerifierParams

            own = NetParams(self.operating_score, p.max_height, VerifierParams.nms_iou, VerifierParams.min_side_px)
        else:
            own = NetParams(self.operating_score, p.max_height, 0.5, 4.0)  # SignNet's (TorchScript: min_score only)
        return replace(p, **{f: getattr(own, f) for f in ("min_score", "nms_iou", "min_side_px") if getattr(p, f) < 0})

    def __call__(self, img: np.ndarray, p: NetParams) -> list[dict]:
        p = self.resolve(p)
        if self.scripted is not None:
            return detect_torchscript(self.scripted, img, p, self.device)
        if self.verifier is not None:
            from stages.signs import sign_verifier

            return sign_verifier.detect(self.verifier, img, sign_verifier.VerifierParams(
                min_score=p.min_score, nms_iou=p.nms_iou, min_side_px=p.min_side_px, proposal_height=p.max_height),
                self.proposer)
        rows = []
        for d in sign_net.detect_image(self.net, img, p.min_score, p.max_height, self.device):
            if min(d["u2"] - d["u1"], d["v2"] - d["v1"]) >= p.min_side_px:
                rows.append({"u1": d["u1"], "v1": d["v1"], "u2": d["u2"], "v2": d["v2"], "cls": d["shape"],
                             "score": d["score"], "category": d["category"], "class_id": d["class_id"]})
        boxes = np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows]).reshape(-1, 4)
        return [rows[i] for i in nms(boxes, np.array([r["score"] for r in rows]), p.nms_iou)]


def detect_torchscript(model, img: np.ndarray, p, device=None) -> list[dict]:
    """A TorchScript detector's boxes scoring at least `p.min_score`."""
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
    """Detections table (frame,u1,v1,u2,v2,cls,score): passthrough of a given file, else the chosen detector
    (`detector`: proposals, the default, or net) with the `model` input as its checkpoint."""
    ds = KittiStereo.open(io.input("stereo"))
    frames = select_frames(ds, params.frames)
    if "detections" in io.inputs:
        rows = [r for r in read_detections(io.input("detections")) if r["frame"] in set(frames)]
        rows = [{c: r[c] for c in ("frame", "u1", "v1", "u2", "v2", "cls", "score")} for r in rows]
        io.metric("source", "file")
    elif params.detector != "proposals":
        detector = Detector(io.input("model") if "model" in io.inputs else WEIGHTS[params.detector])
        net_params = NetParams.of(params)
        rows = []
        for frame in frames:
            rows.extend({"frame": frame, **r} for r in detector(ds.image(frame, 2), net_params))
        io.metric("source", detector.source)
    else:
        path = Path(io.input("model")) if "model" in io.inputs else CLASSIFIER_WEIGHTS
        if not path.is_file():
            raise StageError(f"{path}: no detector weights; train them with `roadhealth signs train-detector`")
        scripted = model = None
        try:
            model = load_classifier(path)
        except StageError:
            try:
                scripted = torch.jit.load(str(path), map_location="cpu")
            except (RuntimeError, ValueError):
                raise StageError(f"{path}: neither SignClassifier weights nor a TorchScript detector (SignVerifier "
                                 "and SignNet weights go with detector=verifier or net)") from None
        rows = []
        for frame in frames:
            img = ds.image(frame, 2)
            found = detect_torchscript(scripted, img, params) if scripted else detect_builtin(model, img, params)
            rows.extend({"frame": frame, **r} for r in found)
        io.metric("source", "torchscript" if scripted else "builtin")
    for frame in frames:
        boxes = [[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows if r["frame"] == frame]
        io.rec.set_frame(frame)
        io.rec.boxes2d("/signs/camera/image/detections", np.array(boxes).reshape(-1, 4),
                       labels=[r["cls"] for r in rows if r["frame"] == frame], colors=[(255, 200, 0)])
    write_detections(io.output("detections", "detections.parquet", kind="table"), rows)
    io.metric("n_detections", len(rows))


def detector_samples(scene_dir: Path, rng: np.random.Generator, p: SignDetectParams) -> tuple[torch.Tensor, np.ndarray]:
    """Labelled crops from a generated scene folder: proposals, jittered truth boxes, random background."""
    from storage.tables import read_rows

    ds = KittiStereo.open(scene_dir)
    truth = read_rows(scene_dir / "signs_truth.parquet")
    xs, ys = [], []
    for frame in ds.frames():
        img = ds.image(frame, 2)
        gt = [r for r in truth if r["frame"] == frame]
        gt_boxes = np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in gt]).reshape(-1, 4)
        gt_cls = np.array([CLASSES.index(r["cls"]) for r in gt], dtype=int)
        props = colour_proposals(img, p)
        hgt, wid = img.shape[:2]
        sides = rng.uniform(8, 60, (6, 1))
        corner = rng.uniform([0, 0], [wid - 60, hgt - 60], (6, 2))
        jitter = np.repeat(gt_boxes, 3, 0)
        size = np.tile(jitter[:, 2:] - jitter[:, :2], 2)
        jitter = jitter + rng.uniform(-0.12, 0.12, jitter.shape) * size
        boxes = np.concatenate([props, jitter, np.hstack([corner, corner + sides])])
        iou = box_iou(boxes, gt_boxes) if len(gt_boxes) else np.zeros((len(boxes), 0))
        best = iou.max(1) if iou.shape[1] else np.zeros(len(boxes))
        label = np.where(best >= 0.5, gt_cls[iou.argmax(1)] if iou.shape[1] else 0, 0)
        keep = (best >= 0.5) | (best < 0.3)
        xs.append(crops(img, boxes[keep]))
        ys.append(label[keep])
    return torch.cat(xs), np.concatenate(ys)


def negative_samples(images: list[Path], rng: np.random.Generator, p: SignDetectParams, n_random: int = 40
                     ) -> tuple[torch.Tensor, np.ndarray]:
    """Background crops from real photos that hold no signs: every colour proposal (the hard negatives:
    blue walls, sky between leaves, white markings and cars) and random boxes."""
    xs = []
    for path in images:
        img = cv2.imread(str(path))
        if img is None:
            raise StageError(f"{path}: not an image")
        hgt, wid = img.shape[:2]
        sides = rng.uniform(8, 60, (n_random, 1))
        corner = rng.uniform([0, 0], [wid - 60, hgt - 60], (n_random, 2))
        xs.append(crops(img, np.concatenate([colour_proposals(img, p), np.hstack([corner, corner + sides])])))
    x = torch.cat(xs) if xs else torch.zeros((0, 3, CROP, CROP))
    return x, np.zeros(len(x), dtype=int)


def train_detector(scene_dirs: list[Path], out: Path, epochs: int = 12, seed: int = 0,
                   negatives: list[Path] = ()) -> dict:
    """Train the built-in detector's classifier on generated scenes (and background crops of sign-free
    real photos, `negatives`); writes weights and returns figures."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    p = SignDetectParams()
    parts = [detector_samples(d, rng, p) for d in scene_dirs] + ([negative_samples(list(negatives), rng, p)]
                                                                 if negatives else [])
    x, y = torch.cat([a for a, _ in parts]), torch.from_numpy(np.concatenate([b for _, b in parts]))
    perm = torch.randperm(len(x))
    n_test = max(1, len(x) // 5)
    test, train = perm[:n_test], perm[n_test:]
    model = SignClassifier()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    counts = torch.bincount(y[train], minlength=len(CLASSES)).float().clamp(min=1)
    loss_fn = nn.CrossEntropyLoss(weight=(counts.sum() / counts) ** 0.5)
    for _ in range(epochs):
        model.train()
        for idx in train[torch.randperm(len(train))].split(64):
            xb = x[idx]
            if torch.rand(1).item() < 0.5:  # brightness jitter
                xb = (xb + 0.5) * torch.empty(len(xb), 1, 1, 1).uniform_(0.6, 1.3) - 0.5
            opt.zero_grad()
            loss = loss_fn(model(xb), y[idx])
            loss.backward()
            opt.step()
    model.eval()
    with torch.no_grad():
        pred = model(x[test]).argmax(1)
    acc = float((pred == y[test]).float().mean())
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.state_dict(), "classes": CLASSES, "seed": seed, "epochs": epochs,
                "negatives": [Path(n).name for n in negatives]}, out)
    return {"n_samples": len(x), "n_negatives": int(len(parts[-1][1])) if negatives else 0, "test_accuracy": acc,
            "weights": str(out), "bytes": out.stat().st_size}


STAGE = Stage(name="sign_detect", fn=sign_detect, params=SignDetectParams, inputs=("stereo",),
              outputs=("detections",), optional_inputs=("detections", "model"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
