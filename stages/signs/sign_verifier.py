"""The sign detector of the stereo flow and of `signs detect`: colour proposals + a crop verifier.

Why two stages: GTSDB has 600 photos; a one-stage net trained from scratch on them (SignNet) reaches
AP 0.6 in our CPU budget, while German signs are saturated red, blue or yellow faces (or white plates)
that colour thresholds find almost all of. So proposals are cheap: connected regions of sign colours
(HSV ranges and normalised-colour channels at two thresholds, which keep the dim, hazy red of real
photos), and pairs of touching regions (a face of two colours), found at most `proposal_height` rows
high, and the boxes of a second proposer, SignNet (a one-stage net: it finds the faded, shadowed and
white-on-grey signs colour misses; its weights travel inside this checkpoint). On the GTSDB validation
split colour alone proposes 70% of the signs, SignNet 82%, the two together 90%. Each proposal's 32x32 crop (with context around the box) goes to SignVerifier, a small CNN that
says background or which sign shape, which of GTSDB's 43 classes, and how to move the box onto the
sign; a second look at the moved box and the first give the final score. It is trained on GTSDB photos (their
boxes jittered, and their proposals: the hard negatives), on drawn plates pasted into them (the
rectangular plates GTSDB does not label), on generated stereo scenes (the flow's benchmark of record)
and on sign-free real road photos.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stages.signs import sign_net, sign_plates
from stages.signs.sign_detect import _HSV_RANGES, CLASSES, box_iou, warp_crops

CROP = 32
PAD = 0.3  # the crop covers the box and this fraction of its size on each side
N_CLASSES = len(sign_net.GTSDB_NAMES)
_YELLOW = (2, 8)  # the yellow masks of _colour_masks


@dataclass(frozen=True)
class VerifierParams:
    """How proposals are found and verified (the stereo flow's sign_detect and `signs detect` pass theirs)."""

    min_score: float = 0.5
    nms_iou: float = 0.3
    min_side_px: float = 5.0
    max_side_frac: float = 0.5  # proposals larger than this fraction of the image height are dropped
    white_max_sat: int = 45  # white plate pixels: saturation at most this (OpenCV 0..255) ...
    white_min_val: int = 180  # ... and value at least this
    proposal_height: int = 400  # taller images are proposed at this height (GTSDB's 800 rows: half size)
    net_height: int = 800  # the proposer net (SignNet) sees images at most this tall ...
    net_min_score: float = 0.05  # ... and proposes its boxes scoring at least this


# ---------------------------------------------------------------- proposals


def _colour_masks(img: np.ndarray, p: VerifierParams) -> list[np.ndarray]:
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    hue = [(h >= lo) & (h < hi) & (s >= smin) & (v >= vmin) for lo, hi, smin, vmin in _HSV_RANGES]
    f = img.astype(np.float32)
    f = f * (f.mean() / np.maximum(f.mean((0, 1)), 1.0))  # grey world: a dusk's blue cast leaves the reds red
    b, g, r = f[..., 0], f[..., 1], f[..., 2]
    total = b + g + r + 30.0
    red, blue, yellow = (r - np.maximum(g, b)) / total, (b - np.maximum(r, g)) / total, (np.minimum(r, g) - b) / total
    return [hue[0] | hue[1], hue[2], hue[3], (s <= p.white_max_sat) & (v >= p.white_min_val),
            red > 0.06, red > 0.12, blue > 0.06, blue > 0.12, yellow > 0.06]


def proposals(img: np.ndarray, p: VerifierParams = VerifierParams()) -> np.ndarray:
    """Boxes (n, 4) [u1 v1 u2 v2] in the image's pixels (centres at integers): sign-coloured regions and
    unions of touching pairs, sign-sized and not too hollow, near-duplicates dropped."""
    H = img.shape[0]
    scale = min(1.0, p.proposal_height / H)
    small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else img
    kernel = np.ones((3, 3), np.uint8)
    regions, grow = [], []
    for k, m in enumerate(_colour_masks(small, p)):
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, kernel)
        _, _, st, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        st = st[1:]
        side = np.maximum(st[:, 2], st[:, 3])
        regions.append(st[(side >= 3) & (side <= p.max_side_frac * small.shape[0])])
        grow.append(np.full(len(regions[-1]), k in _YELLOW))
    n_hue = sum(len(r) for r in regions[:4])  # the HSV masks' regions come first
    st = np.concatenate(regions).astype(np.float64)
    reg = np.c_[st[:, 0] - 0.5, st[:, 1] - 0.5, st[:, 0] + st[:, 2] - 0.5, st[:, 1] + st[:, 3] - 0.5]
    area = st[:, 4]
    gap = 1.5
    hue = reg[:n_hue]  # unions of the HSV regions only (two-colour faces: plates, discs)
    touch = ((hue[:, None, 0] - gap <= hue[None, :, 2]) & (hue[None, :, 0] - gap <= hue[:, None, 2])
             & (hue[:, None, 1] - gap <= hue[None, :, 3]) & (hue[None, :, 1] - gap <= hue[:, None, 3]))
    i, j = np.nonzero(np.triu(touch, 1))
    union = np.c_[np.minimum(reg[i, :2], reg[j, :2]), np.maximum(reg[i, 2:], reg[j, 2:])]
    y = np.concatenate(grow)  # a yellow core inside a white border (priority road): its box grown to the border
    c, half = (reg[y, :2] + reg[y, 2:]) / 2, (reg[y, 2:] - reg[y, :2]) * 0.8
    w, h = reg[:, 2] - reg[:, 0], reg[:, 3] - reg[:, 1]
    tall, wide = h > 1.6 * w, w > 1.6 * h  # two signs above one another (or side by side) merged: each one
    top, left = np.c_[reg[tall, :3], reg[tall, 1] + w[tall]], np.c_[reg[wide, :2], reg[wide, 0] + h[wide], reg[wide, 3]]
    bottom = np.c_[reg[tall, 0], reg[tall, 3] - w[tall], reg[tall, 2:]]
    right = np.c_[reg[wide, 2] - h[wide], reg[wide, 1], reg[wide, 2:]]
    boxes = np.concatenate([reg, union, np.c_[c - half, c + half], top, bottom, left, right])
    areas = np.concatenate([area, area[i] + area[j], area[y], area[tall] / 2, area[tall] / 2, area[wide] / 2,
                            area[wide] / 2])
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    ok = ((np.minimum(w, h) >= p.min_side_px * scale) & (np.maximum(w, h) <= p.max_side_frac * small.shape[0])
          & (w <= 6 * h) & (h <= 3 * w) & (areas >= 0.15 * w * h))  # wide street-name plates are up to 6:1
    boxes = (boxes[ok] + 0.5) / scale - 0.5
    # near-duplicates (the same region under several masks): one per cell of a grid 8% of the box size
    cell = np.maximum(2.0, 0.08 * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]))
    _, first = np.unique(np.c_[np.round(boxes / cell[:, None]), np.round(np.log2(cell) * 2)], axis=0,
                         return_index=True)
    return boxes[np.sort(first)]


def net_proposals(proposer: sign_net.SignNet | None, img: np.ndarray, p: VerifierParams) -> np.ndarray:
    """The proposer net's boxes (n, 4), none without one."""
    if proposer is None:
        return np.zeros((0, 4))
    dets = sign_net.detect_image(proposer, img, p.net_min_score, p.net_height)
    return np.array([[d["u1"], d["v1"], d["u2"], d["v2"]] for d in dets], float).reshape(-1, 4)


def all_proposals(img: np.ndarray, p: VerifierParams, proposer: sign_net.SignNet | None) -> np.ndarray:
    return np.concatenate([proposals(img, p), net_proposals(proposer, img, p)])


def greedy_nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best first (vectorised per kept box)."""
    order = np.argsort(-scores, kind="stable")
    boxes = boxes[order]
    alive = np.ones(len(boxes), bool)
    keep = []
    for k in range(len(boxes)):
        if alive[k]:
            keep.append(k)
            alive[k + 1:] &= box_iou(boxes[k], boxes[k + 1:])[0] <= iou
    return order[np.array(keep, dtype=int)]


def crop_u8(img: np.ndarray, boxes: np.ndarray, context: float = 0.0) -> np.ndarray:
    """(n, 32, 32, 3) uint8 crops of the boxes with PAD context on each side; with `context` > 0, (n, 32, 32, 6):
    a second crop with that fraction of the box size on each side beside it (what stands around a sign: its
    pole, the sky or trees behind a plate, the road around an arrow, the car around a rear window)."""
    img = img.astype(np.uint8, copy=False)
    crops = warp_crops(img, boxes, PAD, cv2.INTER_LINEAR)
    if context <= 0:
        return crops
    return np.concatenate([crops, warp_crops(img, boxes, context, cv2.INTER_LINEAR)], axis=3)


def to_input(crops: np.ndarray) -> torch.Tensor:
    """The crops as the verifier's input: centred on 0, channels-last as they are in memory."""
    return torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)


# ---------------------------------------------------------------- the verifier


def _conv(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class SignVerifier(nn.Module):
    """32x32 crop -> shape logits (background + the 5 shapes), GTSDB class logits (43), box deltas (4:
    centre shift over the box size, log size ratio). With `context` (crop_u8's) the wide crop comes in as three
    more channels."""

    def __init__(self, width: int = 16, context: float = 0.0):
        super().__init__()
        w = width
        self.features = nn.Sequential(*_conv(6 if context > 0 else 3, w), nn.MaxPool2d(2), *_conv(w, 2 * w), nn.MaxPool2d(2),
                                      *_conv(2 * w, 4 * w), nn.MaxPool2d(2))
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * 16, 128), nn.ReLU(inplace=True), nn.Dropout(0.2))
        self.shape = nn.Linear(128, len(CLASSES))
        self.cls = nn.Linear(128, N_CLASSES)
        self.box = nn.Linear(128, 4)
        self.width = width
        self.context = context

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = self.fc(self.features(x))
        return self.shape(z), self.cls(z), self.box(z)


def deltas(boxes: np.ndarray, target: np.ndarray) -> np.ndarray:
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    tw, th = target[:, 2] - target[:, 0], target[:, 3] - target[:, 1]
    return np.c_[((target[:, 0] + target[:, 2]) - (boxes[:, 0] + boxes[:, 2])) / (2 * w),
                 ((target[:, 1] + target[:, 3]) - (boxes[:, 1] + boxes[:, 3])) / (2 * h),
                 np.log(tw / w), np.log(th / h)]


def apply_deltas(boxes: np.ndarray, d: np.ndarray) -> np.ndarray:
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2 + d[:, 0] * w, (boxes[:, 1] + boxes[:, 3]) / 2 + d[:, 1] * h
    w, h = w * np.exp(np.clip(d[:, 2], -1, 1)), h * np.exp(np.clip(d[:, 3], -1, 1))
    return np.c_[cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]


def _verify(net: SignVerifier, img: np.ndarray, boxes: np.ndarray, device, batch: int = 64
            ) -> tuple[np.ndarray, ...]:
    """Shape and class probabilities and box deltas of the boxes' crops, `batch` crops at a time (on CPU 64
    crops run 3x faster than 1024: their activations stay in the cache)."""
    shape, cls, box = [], [], []
    with torch.inference_mode():
        for k in range(0, len(boxes), batch):
            s, c, b = net(to_input(crop_u8(img, boxes[k:k + batch], net.context)).to(device))
            shape.append(torch.softmax(s, 1).cpu())
            cls.append(torch.softmax(c, 1).cpu())
            box.append(b.cpu())
    return torch.cat(shape).numpy(), torch.cat(cls).numpy(), torch.cat(box).numpy().astype(np.float64)


def detect(net: SignVerifier, img: np.ndarray, p: VerifierParams = VerifierParams(),
           proposer: sign_net.SignNet | None = None) -> list[dict]:
    """Sign boxes of one BGR image in its own pixels (pixel centres at integers), best first: proposals
    (colour, and the proposer net's) verified, moved by the verifier, verified again at the moved box. The
    score is the geometric mean of the two looks': a box both looks call a sign ranks above one only the
    second look likes (AP +0.008 on photos held out of a training run, with either NMS IoU)."""
    boxes = all_proposals(img, p, proposer)
    if not len(boxes):
        return []
    device = next(net.parameters()).device
    shape, _, d = _verify(net, img, boxes, device)
    first = 1 - shape[:, 0]
    live = first >= max(0.05, p.min_score ** 2)  # below 0.05: background; and the second look scores at most 1
    boxes, first = apply_deltas(boxes[live], d[live]), first[live]
    if not len(boxes):
        return []
    shape, cls, d = _verify(net, img, boxes, device)
    boxes = apply_deltas(boxes, d)
    score = np.sqrt(first * (1 - shape[:, 0]))
    H, W = img.shape[:2]
    boxes = np.c_[np.maximum(boxes[:, :2], -0.5), np.minimum(boxes[:, 2], W - 0.5), np.minimum(boxes[:, 3], H - 0.5)]
    ok = np.flatnonzero((score >= p.min_score) & (np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
                                                   >= p.min_side_px))
    keep = ok[greedy_nms(boxes[ok], score[ok], p.nms_iou)]
    out = []
    for k in keep:
        sh = CLASSES[1 + int(np.argmax(shape[k, 1:]))]
        cid = int(np.argmax(cls[k])) if sh != "rectangle" else -1
        out.append({"u1": float(boxes[k, 0]), "v1": float(boxes[k, 1]), "u2": float(boxes[k, 2]),
                    "v2": float(boxes[k, 3]), "score": float(score[k]), "cls": sh, "class_id": cid,
                    "class_p": float(cls[k, cid]) if cid >= 0 else 0.0,
                    "category": sign_net.gtsdb_category(cid) if cid >= 0 else "other"})
    return out


# ---------------------------------------------------------------- training


@dataclass
class Samples:
    """Training crops: uint8 (n, 32, 32, 3), shape label (0 background, else CLASSES index), GTSDB class
    (-1 unknown), box deltas to the sign (rows of background: 0)."""

    x: np.ndarray
    shape: np.ndarray
    cls: np.ndarray
    delta: np.ndarray

    @staticmethod
    def cat(parts: list[Samples]) -> Samples:
        return Samples(*(np.concatenate([getattr(s, f) for s in parts]) for f in ("x", "shape", "cls", "delta")))


def jitter(boxes: np.ndarray, n: int, rng: np.random.Generator, shift: float = 0.25, log_scale: float = 0.4
           ) -> np.ndarray:
    """n copies of each box, shifted and rescaled as proposals are off."""
    b = np.repeat(boxes, n, 0)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    cx = (b[:, 0] + b[:, 2]) / 2 + rng.uniform(-shift, shift, len(b)) * w
    cy = (b[:, 1] + b[:, 3]) / 2 + rng.uniform(-shift, shift, len(b)) * h
    s = rng.uniform(-log_scale, log_scale, len(b))
    w, h = w * np.exp(s + rng.uniform(-0.1, 0.1, len(b))), h * np.exp(s + rng.uniform(-0.1, 0.1, len(b)))
    return np.c_[cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]


def image_samples(img: np.ndarray, gt: np.ndarray, gt_shape: np.ndarray, gt_cls: np.ndarray,
                  rng: np.random.Generator, p: VerifierParams, n_jitter: int = 10, n_neg: int = 120,
                  n_random: int = 20, proposer: sign_net.SignNet | None = None,
                  skip: np.ndarray | None = None, context: float = 0.0) -> Samples:
    """Crops of one photo: its signs jittered, its proposals (near a sign: that sign; far from all: the
    hard negatives, at most n_neg), and random boxes. Nothing near a `skip` box is background: a real
    sign the labels leave out, or one we cannot tell."""
    props = all_proposals(img, p, proposer)
    H, W = img.shape[:2]
    side = np.exp(rng.uniform(np.log(10), np.log(100), (n_random, 1)))
    corner = rng.uniform([0, 0], [W - 10, H - 10], (n_random, 2))
    cand = np.concatenate([props, np.hstack([corner, corner + side * [1, rng.uniform(0.7, 1.4)]])])
    if len(gt):
        iou = box_iou(cand, gt)
        best, arg = iou.max(1), iou.argmax(1)
    else:
        best, arg = np.zeros(len(cand)), np.zeros(len(cand), int)
    near_skip = box_iou(cand, skip).max(1) >= 0.25 if skip is not None and len(skip) else np.zeros(len(cand), bool)
    neg = np.flatnonzero((best < 0.25) & ~near_skip)
    if len(neg) > n_neg:
        neg = rng.choice(neg, n_neg, replace=False)
    pos = np.flatnonzero(best >= 0.45)
    jit = jitter(gt, n_jitter, rng).reshape(-1, 4)
    jit_of = np.repeat(np.arange(len(gt)), n_jitter)
    boxes = np.concatenate([jit, cand[pos], cand[neg]])
    of = np.concatenate([jit_of, arg[pos]])
    n_pos = len(of)
    shape = np.zeros(len(boxes), np.int64)
    cls = np.full(len(boxes), -1, np.int64)
    delta = np.zeros((len(boxes), 4))
    if n_pos:
        shape[:n_pos], cls[:n_pos] = gt_shape[of], gt_cls[of]
        delta[:n_pos] = deltas(boxes[:n_pos], gt[of])
    return Samples(crop_u8(img, boxes, context), shape, cls, delta.astype(np.float32))


def gtsdb_truth(boxes: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gt = np.array([b[:4] for b in boxes], float).reshape(-1, 4)
    cls = np.array([b[4] for b in boxes], np.int64)
    shape = np.array([CLASSES.index(sign_net.gtsdb_shape(int(c))) for c in cls], np.int64)
    return gt, shape, cls


def pasted_samples(img: np.ndarray, rng: np.random.Generator, p: VerifierParams, n_plates: int = 3,
                   info_plates: int = 0, plates: sign_plates.PlateParams = sign_plates.PlateParams(),
                   skip: np.ndarray | None = None, context: float = 0.0) -> Samples:
    """Drawn plates pasted into a copy of a photo: n_plates of the five shapes (mostly rectangles: direction,
    street-name and bus-stop plates), then info_plates information plates (sign_plates: direction,
    street-name, blue and yellow plates, which GTSDB never labels) as rectangles; their jittered crops,
    class unknown. With `skip` (the photo's own signs) no plate covers them and they are not background."""
    img = img.copy()
    skip = np.zeros((0, 4)) if skip is None else skip
    boxes, shapes = [], []
    for _ in range(n_plates):
        shape = sign_net.SHAPES[int(rng.choice(5, p=[0.7, 0.05, 0.05, 0.1, 0.1]))]
        b = sign_net.paste(img, rng, shape, math.exp(rng.uniform(np.log(9), np.log(70))))
        if b is not None and not any(sign_net._overlap(b, o) for o in [*boxes, *skip]):
            boxes.append(b)
            shapes.append(CLASSES.index(shape))
    for _ in range(info_plates):
        copy = img.copy()
        b = sign_plates.paste_plate(copy, rng, plates)
        if b is not None and not any(sign_net._overlap(b, o) for o in [*boxes, *skip]):
            img = copy
            boxes.append(b)
            shapes.append(CLASSES.index("rectangle"))
    gt = np.array(boxes, float).reshape(-1, 4)
    return image_samples(img, gt, np.array(shapes, np.int64), np.full(len(gt), -1, np.int64), rng, p,
                         n_jitter=6, n_neg=20, n_random=0, skip=skip, context=context)


def unlabelled_truth(rows: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Our labels of one photo's unlabelled signs (sign_net.read_unlabelled_signs): the boxes and shapes
    of the signs, and the boxes we were unsure of."""
    sure = [r for r in rows if r[4] != "unsure"]
    return (np.array([r[:4] for r in sure], float).reshape(-1, 4),
            np.array([CLASSES.index(r[4]) for r in sure], np.int64),
            np.array([r[:4] for r in rows if r[4] == "unsure"], float).reshape(-1, 4))


def scene_samples(scene_dir: Path, rng: np.random.Generator, p: VerifierParams,
                  proposer: sign_net.SignNet | None = None, context: float = 0.0) -> Samples:
    """Crops of a generated stereo scene folder's left frames (truth: signs_truth.parquet)."""
    from storage.kitti import KittiStereo
    from storage.tables import read_rows

    ds = KittiStereo.open(scene_dir)
    truth = read_rows(scene_dir / "signs_truth.parquet")
    parts = []
    for frame in ds.frames():
        rows = [r for r in truth if r["frame"] == frame]
        gt = np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows], float).reshape(-1, 4)
        shape = np.array([CLASSES.index(r["cls"]) for r in rows], np.int64)
        parts.append(image_samples(ds.image(frame, 2), gt, shape, np.full(len(gt), -1, np.int64), rng, p,
                                   n_jitter=4, n_neg=60, proposer=proposer, context=context))
    return Samples.cat(parts)


def negative_samples(paths: list[Path], rng: np.random.Generator, p: VerifierParams,
                     proposer: sign_net.SignNet | None = None, context: float = 0.0) -> Samples:
    """Every crop of sign-free photos is background (their proposals: walls, cars, lights)."""
    parts = []
    for path in paths:
        img = cv2.imread(str(path))
        if img is None:
            raise ValueError(f"{path}: not an image")
        parts.append(image_samples(img, np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0, np.int64), rng, p,
                                   n_neg=400, n_random=40, proposer=proposer, context=context))
    return Samples.cat(parts)


def blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Each crop of a batch blurred by its own Gaussian (sigma in crop pixels; 0: unchanged)."""
    n, c, h, w = x.shape
    t = torch.arange(-3, 4, dtype=x.dtype)
    k = torch.exp(-t[None] ** 2 / (2 * sigma.clamp(min=1e-3)[:, None] ** 2))
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (n*c, 7)
    y = F.conv2d(F.pad(x.reshape(1, n * c, h, w), (3, 3, 0, 0), mode="replicate"), k[:, None, None, :], groups=n * c)
    y = F.conv2d(F.pad(y, (0, 0, 3, 3), mode="replicate"), k[:, None, :, None], groups=n * c)
    return y.reshape(n, c, h, w)


def augment(x: torch.Tensor, gen: torch.Generator, blur_p: float = 0.0) -> torch.Tensor:
    """Photometric jitter of a batch (already centred on 0): contrast, brightness, colour gains, noise; and
    in a blur_p share of the crops a blur of up to 1.2 px (a blurrier camera than GTSDB's: KITTI's, a dash
    cam's)."""
    n = len(x)
    if blur_p > 0:
        sigma = torch.rand(n, generator=gen) * 1.2 * (torch.rand(n, generator=gen) < blur_p)
        x = blur(x, sigma)
    u = lambda lo, hi, *shape: torch.rand(n, *shape, generator=gen) * (hi - lo) + lo  # noqa: E731
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.6, 1.4, 1, 1, 1) + mean * u(0.5, 1.5, 1, 1, 1) + u(-0.15, 0.15, 1, 1, 1)
    x = x * u(0.85, 1.15, 3, 1, 1).repeat(1, x.shape[1] // 3, 1, 1) + torch.randn(x.shape, generator=gen) * u(0, 0.04, 1, 1, 1)
    return x.clamp(-0.5, 0.5)


def fit(net: SignVerifier, data: Samples, epochs: int, batch: int, lr: float, seed: int, neg_ratio: float = 2.0,
        blur_p: float = 0.0, log=print) -> list[dict]:
    """AdamW, one-cycle schedule. Each epoch: every sign crop and neg_ratio times as many background crops,
    drawn with weights that follow their last score (hard negatives come back more often)."""
    device = next(net.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    pos, neg = np.flatnonzero(data.shape > 0), np.flatnonzero(data.shape == 0)
    n_neg = min(len(neg), int(neg_ratio * len(pos)))
    hardness = np.ones(len(neg))
    per_epoch = (len(pos) + n_neg + batch - 1) // batch
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * per_epoch, pct_start=0.15)
    x_all = torch.from_numpy(data.x)
    shape_t, cls_t, delta_t = (torch.from_numpy(a) for a in (data.shape, data.cls, data.delta))
    neg_slot = np.full(len(data.shape), -1)
    neg_slot[neg] = np.arange(len(neg))
    rows, t0, step = [], time.perf_counter(), 0
    for epoch in range(epochs):
        w = hardness + 0.05
        chosen = rng.choice(neg, n_neg, replace=False, p=w / w.sum())
        order = rng.permutation(np.concatenate([pos, chosen]))
        net.train()
        for k in range(0, len(order), batch):
            idx = torch.from_numpy(order[k:k + batch])
            x = augment(x_all[idx].permute(0, 3, 1, 2).float() / 255.0 - 0.5, gen, blur_p).to(device)
            s_t, c_t, d_t = shape_t[idx].to(device), cls_t[idx].to(device), delta_t[idx].to(device)
            s, c, d = net(x)
            ls = F.cross_entropy(s, s_t)
            known = c_t >= 0
            lc = F.cross_entropy(c[known], c_t[known]) if known.any() else s.sum() * 0
            sign = s_t > 0
            lb = F.smooth_l1_loss(d[sign], d_t[sign], beta=0.1) * 4 if sign.any() else s.sum() * 0
            loss = ls + 0.5 * lc + lb
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            bg = (~sign).cpu().numpy()
            slots = neg_slot[idx.numpy()[bg]]
            hardness[slots] = 1 - torch.softmax(s.detach(), 1)[:, 0].cpu().numpy()[bg]
            rows.append({"step": step, "loss": float(loss.detach()), "shape": float(ls.detach()),
                         "class": float(lc.detach()), "box": float(lb.detach()), "seconds": time.perf_counter() - t0})
            step += 1
        log(f"epoch {epoch + 1}/{epochs}: loss {np.mean([r['loss'] for r in rows[-per_epoch:]]):.3f} "
            f"({time.perf_counter() - t0:.0f} s)")
    net.eval()
    return rows


def save(net: SignVerifier, path: Path, meta: dict, proposer: sign_net.SignNet | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {"proposer": {"width": proposer.width, "model": sign_net.half_state(proposer)}} if proposer is not None else {}
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"kind": "SignVerifier", "width": net.width, "context": net.context, "model": sign_net.half_state(net), **extra, **meta}, tmp)
    tmp.replace(path)


def load(path: Path, device: torch.device | None = None
         ) -> tuple[SignVerifier, dict, sign_net.SignNet | None]:
    """The verifier, its checkpoint and its proposer net (None when it was trained without one)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "SignVerifier":
        raise ValueError(f"{path}: not SignVerifier weights")
    net = sign_net.from_half(SignVerifier(int(ckpt["width"]), float(ckpt.get("context", 0.0))), ckpt["model"], device)
    proposer = sign_net.from_half(sign_net.SignNet(int(ckpt["proposer"]["width"])), ckpt["proposer"]["model"],
                                  device) if "proposer" in ckpt else None
    return net, ckpt, proposer


def evaluate(detector, paths: list[Path], truth: dict[str, np.ndarray],
             ignore: dict[str, np.ndarray] | None = None) -> dict:
    """Class-agnostic AP at IoU 0.5 over full-size photos, the PR curve and the seconds per photo;
    `detector(img)` gives the boxes (down to a low score: the curve ends there). With `ignore` (real signs
    the truth leaves unlabelled) the curve leaves out the boxes on them, and `ap50_truth_only` is the AP
    that counts them as false, as the truth alone does."""
    dets, t0 = [], time.perf_counter()
    for path in paths:
        for d in detector(cv2.imread(str(path))):
            dets.append((path.stem, d["score"], np.array([d["u1"], d["v1"], d["u2"], d["v2"]])))
    seconds = (time.perf_counter() - t0) / max(len(paths), 1)
    ap, precision, recall, scores = sign_net.average_precision(dets, truth, ignore=ignore)
    return {"ap50": ap, "precision": precision, "recall": recall, "scores": scores, "seconds_per_image": seconds,
            "n_images": len(paths), "n_boxes": int(sum(len(v) for v in truth.values())),
            "ap50_truth_only": sign_net.average_precision(dets, truth)[0] if ignore else ap}


def train_and_report(gtsdb: Path, out: Path, scene_dirs: list[Path], negatives: list[Path], epochs: int = 20,
                     batch: int = 128, seed: int = 0, n_val: int = 120, width: int = 16, lr: float = 3e-3,
                     proposer_path: Path | None = None, info_plates: int = 0, unlabelled: Path | None = None,
                     blur_p: float = 0.0, context: float = 0.0, command: str = "", log=print) -> dict:
    """Build the crops, train, measure on the GTSDB validation split; write the weights (with their
    command and figures, and the proposer net's weights when one is given: SignNet, trained on the same
    split, so it has not seen the validation photos either), a metrics json and the loss and PR curves.
    info_plates: drawn information plates pasted into each training photo's copy (sign_plates).
    unlabelled: our labels of the real signs GTSDB leaves unlabelled (sign_net.read_unlabelled_signs): in
    training they are signs (shape known, class not), the unsure ones neither sign nor background, and no
    sign of a photo is background in its pasted copy; in validation both are ignored (the AP counting them
    as false is recorded beside it). context: the verifier also sees a crop this wide (crop_u8). Without
    these the crops are drawn as the shipped weights' were."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    p = VerifierParams()
    t0, c0 = time.perf_counter(), time.process_time()
    images, boxes = sign_net.read_gtsdb(gtsdb)
    by_stem = {q.stem: q for q in images}
    train_stems, val_stems = sign_net.split_gtsdb(sorted(by_stem), seed, n_val)
    extra = sign_net.read_unlabelled_signs(unlabelled) if unlabelled is not None else {}
    proposer = None
    if proposer_path is not None:
        proposer, pckpt = sign_net.load(proposer_path)
        if pckpt.get("val_stems") and set(pckpt["val_stems"]) != set(val_stems):
            raise ValueError(f"{proposer_path}: its validation split is not this one (seed {seed}, {n_val} photos): "
                             "it has seen photos we measure on")
    parts = []
    for s in train_stems:
        img = cv2.imread(str(by_stem[s]))
        (gt, shape, cls), (more, more_shape, unsure) = gtsdb_truth(boxes[s]), unlabelled_truth(extra.get(s, []))
        parts.append(image_samples(img, np.r_[gt, more], np.r_[shape, more_shape],
                                   np.r_[cls, np.full(len(more), -1)], rng, p, proposer=proposer, skip=unsure,
                                   context=context))
        parts.append(pasted_samples(img, rng, p, info_plates=info_plates,
                                    skip=np.r_[gt, more, unsure] if unlabelled is not None else None, context=context))
    parts += [scene_samples(d, rng, p, proposer, context) for d in scene_dirs]
    if negatives:
        parts.append(negative_samples(negatives, rng, p, proposer, context))
    data = Samples.cat(parts)
    crops_s = time.perf_counter() - t0
    log(f"{len(data.shape)} crops ({int((data.shape > 0).sum())} of signs) in {crops_s:.0f} s")
    net = SignVerifier(width, context).to(sign_net.pick_device())
    rows = fit(net, data, epochs, batch, lr, seed, blur_p=blur_p, log=log)
    train_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    truth = {s: gtsdb_truth(boxes[s])[0] for s in val_stems}
    ignore = sign_net.unlabelled_boxes(extra, val_stems)
    low = VerifierParams(min_score=0.05)
    ev = evaluate(lambda img: detect(net, img, low, proposer), [by_stem[s] for s in val_stems], truth,
                  ignore or None)
    op = sign_net.operating_point(ev, 0.9)
    figures = {"command": command, "seed": seed, "epochs": epochs, "batch": batch, "width": width, "lr": lr,
               "info_plates": info_plates, "blur_p": blur_p, "context": context, "device": str(sign_net.pick_device()), "threads": torch.get_num_threads(),
               "train_seconds": train_s, "train_cpu_seconds": cpu_s, "crop_seconds": crops_s,
               "n_crops": len(data.shape), "n_sign_crops": int((data.shape > 0).sum()),
               "n_train_images": len(train_stems), "n_scene_dirs": len(scene_dirs),
               "negatives": [q.name for q in negatives],
               "proposer": proposer_path.name if proposer_path is not None else None, "n_val_images": len(val_stems), "val_boxes": ev["n_boxes"],
               "val_ap50": ev["ap50_truth_only"], "val_ap50_unlabelled_ignored": ev["ap50"],
               "unlabelled": unlabelled.name if unlabelled is not None else None,
               "n_unlabelled_train": sum(len(extra.get(s, [])) for s in train_stems),
               "n_unlabelled_val": sum(len(v) for v in ignore.values()), "val_max_recall": float(ev["recall"][-1]) if len(ev["recall"]) else 0.0,
               "val_seconds_per_image": ev["seconds_per_image"], "score_at_precision_0.9": op["threshold"],
               "val_recall_at_precision_0.9": op["recall"],
               "loss_first": float(np.mean([r["loss"] for r in rows[:20]])),
               "loss_last": float(np.mean([r["loss"] for r in rows[-50:]]))}
    save(net, out, {"figures": figures, "val_stems": val_stems}, proposer)
    loss_png, pr_png = sign_net.plot_curves(rows, ev, out.parent, out.stem,
                                            title="sign verifier training (GTSDB, pasted plates, generated scenes)")
    figures.update({"weights": str(out), "bytes": out.stat().st_size, "loss_png": str(loss_png), "pr_png": str(pr_png)})
    tmp = sign_net.metrics_json(out).with_suffix(".tmp")
    tmp.write_text(json.dumps({**figures, "val_stems": val_stems}, indent=1))
    tmp.replace(sign_net.metrics_json(out))
    return figures
