"""A small one-stage sign detector (CenterNet-style), trained from scratch on real street photos.

The image is scaled so that its height is at most `max_height` px (GTSDB's 1360x800 to 680x400, KITTI's
375 rows stay as they are); a fully convolutional net with a light top-down path gives, on a grid of
stride 4, a sign-centre heatmap, the box size (log w, log h), the centre's sub-cell offset, the sign's
shape (the project's classes: rectangle, triangle, circle, octagon, diamond) and its GTSDB class
(43, from which the four GTSDB categories follow). Detections are the heatmap's local maxima.

Training data: GTSDB photos (their 43 classes have no plain rectangles), with rendered plates of every
shape pasted into some crops (rectangular direction and bus-stop plates, octagons, diamonds) so the
rectangles of KITTI streets and of our generated scenes are signs too.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

SHAPES = ("rectangle", "triangle", "circle", "octagon", "diamond")
CATEGORIES = ("prohibitory", "danger", "mandatory", "other")
GTSDB_NAMES = (
    "speed limit 20", "speed limit 30", "speed limit 50", "speed limit 60", "speed limit 70", "speed limit 80",
    "restriction ends 80", "speed limit 100", "speed limit 120", "no overtaking", "no overtaking (trucks)",
    "priority at next intersection", "priority road", "give way", "stop", "no traffic both ways", "no trucks",
    "no entry", "danger", "bend left", "bend right", "bend", "uneven road", "slippery road", "road narrows",
    "construction", "traffic signal", "pedestrian crossing", "school crossing", "cycles crossing", "snow",
    "animals", "restriction ends", "go right", "go left", "go straight", "go right or straight",
    "go left or straight", "keep right", "keep left", "roundabout", "restriction ends (overtaking)",
    "restriction ends (overtaking (trucks))")
_PROHIBITORY = {0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 15, 16}
_DANGER = {11, *range(18, 32)}
_MANDATORY = set(range(33, 41))
STRIDE = 4


def gtsdb_category(class_id: int) -> str:
    if class_id in _PROHIBITORY:
        return "prohibitory"
    if class_id in _DANGER:
        return "danger"
    return "mandatory" if class_id in _MANDATORY else "other"


def gtsdb_shape(class_id: int) -> str:
    if class_id in _DANGER or class_id == 13:
        return "triangle"
    return {12: "diamond", 14: "octagon"}.get(class_id, "circle")


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SignNet(nn.Module):
    """Backbone to stride 16, top-down to stride 4; heads: heatmap 1, size 2, offset 2, shape 5, class 43."""

    def __init__(self, width: int = 16):
        super().__init__()
        w = width
        self.s4 = nn.Sequential(_block(3, w, 2), _block(w, w, 2), _block(w, w))
        self.s8 = nn.Sequential(_block(w, 2 * w, 2), _block(2 * w, 2 * w))
        self.s16 = nn.Sequential(_block(2 * w, 4 * w, 2), _block(4 * w, 4 * w), _block(4 * w, 4 * w))
        self.lat16, self.lat8, self.lat4 = nn.Conv2d(4 * w, 2 * w, 1), nn.Conv2d(2 * w, 2 * w, 1), nn.Conv2d(w, w, 1)
        self.up8 = nn.Conv2d(2 * w, w, 1)
        self.neck = _block(w, w)
        self.heat = nn.Conv2d(w, 1, 1)
        self.box = nn.Conv2d(w, 4, 1)
        self.cls = nn.Conv2d(w, len(SHAPES) + len(GTSDB_NAMES), 1)
        nn.init.constant_(self.heat.bias, -4.0)
        self.width = width

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f4 = self.s4(x)
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        t8 = self.lat8(f8) + F.interpolate(self.lat16(f16), size=f8.shape[-2:], mode="nearest")
        t4 = self.lat4(f4) + F.interpolate(self.up8(t8), size=f4.shape[-2:], mode="nearest")
        z = self.neck(t4)
        return self.heat(z), self.box(z), self.cls(z)


def to_tensor(img_bgr: np.ndarray) -> torch.Tensor:
    """(..., 3, H, W) float tensor of (..., H, W, 3) BGR images: RGB, centred on 0, in the images' own
    channels-last memory (a batch of one in it: SignNet runs twice as fast on CPU as on planar channels)."""
    rgb = cv2.cvtColor(img_bgr.reshape(-1, img_bgr.shape[-2], 3), cv2.COLOR_BGR2RGB).reshape(img_bgr.shape)
    return torch.from_numpy(rgb).movedim(-1, -3).float().div_(255.0).sub_(0.5)


def pick_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def decode(heat: torch.Tensor, box: torch.Tensor, cls: torch.Tensor, min_score: float, top_k: int = 100
           ) -> list[dict]:
    """Detections of one image (net outputs without the batch axis) in the net's input pixels (pixel
    centres at integers)."""
    prob = torch.sigmoid(heat[0])
    peak = (prob == F.max_pool2d(prob[None, None], 3, 1, 1)[0, 0]) & (prob >= min_score)
    ys, xs = torch.nonzero(peak, as_tuple=True)
    if len(ys) > top_k:
        order = torch.argsort(prob[ys, xs], descending=True)[:top_k]
        ys, xs = ys[order], xs[order]
    out = []
    shapes = torch.softmax(cls[: len(SHAPES), ys, xs], 0)
    classes = torch.softmax(cls[len(SHAPES):, ys, xs], 0)
    for k, (y, x) in enumerate(zip(ys.tolist(), xs.tolist())):
        cx = (x + 0.5 + float(box[2, y, x])) * STRIDE - 0.5
        cy = (y + 0.5 + float(box[3, y, x])) * STRIDE - 0.5
        w = math.exp(min(float(box[0, y, x]), 6.0)) * STRIDE
        h = math.exp(min(float(box[1, y, x]), 6.0)) * STRIDE
        cid = int(torch.argmax(classes[:, k]))
        out.append({"u1": cx - w / 2, "v1": cy - h / 2, "u2": cx + w / 2, "v2": cy + h / 2,
                    "score": float(prob[y, x]), "shape": SHAPES[int(torch.argmax(shapes[:, k]))],
                    "class_id": cid, "class_p": float(classes[cid, k])})
    return out


def detect_image(net: SignNet, img_bgr: np.ndarray, min_score: float = 0.3, max_height: int = 400,
                 device: torch.device | None = None) -> list[dict]:
    """Sign boxes of one BGR image in its own pixels (pixel centres at integers), best first."""
    h, w = img_bgr.shape[:2]
    scale = min(1.0, max_height / h)
    small = cv2.resize(img_bgr, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA) \
        if scale < 1.0 else img_bgr
    ph, pw = -small.shape[0] % 16, -small.shape[1] % 16
    if ph or pw:
        small = cv2.copyMakeBorder(small, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    device = device or next(net.parameters()).device
    with torch.inference_mode():
        heat, box, cls = net(to_tensor(small[None]).to(device))
    dets = decode(heat[0].cpu(), box[0].cpu(), cls[0].cpu(), min_score)
    sx, sy = w / round(w * scale), h / round(h * scale)
    for d in dets:
        d["u1"], d["u2"] = (d["u1"] + 0.5) * sx - 0.5, (d["u2"] + 0.5) * sx - 0.5
        d["v1"], d["v2"] = (d["v1"] + 0.5) * sy - 0.5, (d["v2"] + 0.5) * sy - 0.5
        d["u1"], d["v1"] = max(d["u1"], -0.5), max(d["v1"], -0.5)
        d["u2"], d["v2"] = min(d["u2"], w - 0.5), min(d["v2"], h - 0.5)
        d["category"] = gtsdb_category(d["class_id"]) if d["shape"] != "rectangle" else "other"
    return sorted(dets, key=lambda d: -d["score"])


# ---------------------------------------------------------------- training data


def read_gtsdb(root: Path) -> tuple[list[Path], dict[str, list[tuple]]]:
    """Image paths and boxes (u1 v1 u2 v2 in pixel-centre coordinates, class id) by image stem."""
    images = sorted((root / "images").glob("*.jpg")) or sorted(root.glob("*.jpg")) or sorted(root.glob("*.ppm"))
    boxes: dict[str, list[tuple]] = {p.stem: [] for p in images}
    for line in (root / "gt.txt").read_text().split():
        name, x1, y1, x2, y2, c = line.split(";")
        boxes.setdefault(Path(name).stem, []).append(
            (int(x1) - 0.5, int(y1) - 0.5, int(x2) + 0.5, int(y2) + 0.5, int(c)))
    return images, boxes


def read_unlabelled_signs(path: Path) -> dict[str, list[tuple]]:
    """Our labels of the real signs GTSDB leaves unlabelled in its photos (information plates, signs under
    16 px, signs outside its 43 classes), by image stem: (u1 v1 u2 v2 in pixel-centre coordinates, shape or
    "unsure"). CSV: image,u1,v1,u2,v2,shape."""
    import csv

    out: dict[str, list[tuple]] = {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    if rows and not {"image", "u1", "v1", "u2", "v2", "shape"} <= set(rows[0]):
        raise ValueError(f"{path}: needs the columns image,u1,v1,u2,v2,shape")
    for r in rows:
        if r["shape"] not in (*SHAPES, "unsure"):
            raise ValueError(f"{path}: shape {r['shape']!r} is none of {', '.join(SHAPES)}, unsure")
        out.setdefault(Path(r["image"]).stem, []).append(
            (float(r["u1"]), float(r["v1"]), float(r["u2"]), float(r["v2"]), r["shape"]))
    return out


def unlabelled_boxes(labels: dict[str, list[tuple]], stems: list[str]) -> dict[str, np.ndarray]:
    """The boxes of our labels (signs and unsure alike) in these photos: what their validation ignores."""
    return {s: np.array([b[:4] for b in labels[s]], float) for s in stems if labels.get(s)}


def split_gtsdb(stems: list[str], seed: int, n_val: int) -> tuple[list[str], list[str]]:
    order = np.random.default_rng(seed).permutation(len(stems))
    val = sorted(stems[i] for i in order[:n_val])
    return sorted(set(stems) - set(val)), val


def render_plate(shape: str, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A drawn sign face (BGR, alpha mask) of one shape, `size` px tall, with glyph-like strokes."""
    aspect = rng.uniform(0.5, 1.6) if shape == "rectangle" else 1.0
    s = max(6, int(size)) * 4  # drawn 4x larger, then shrunk (anti-aliased)
    w = max(6, int(s * aspect))
    img = np.zeros((s, w, 3), np.uint8)
    mask = np.zeros((s, w), np.uint8)
    red, blue, yellow, white, black = (30, 30, 200), (150, 70, 10), (20, 190, 235), (235, 235, 235), (25, 25, 25)
    jit = lambda c: tuple(int(np.clip(v + rng.normal(0, 18), 0, 255)) for v in c)  # noqa: E731
    t = max(2, int(0.09 * min(s, w)))

    def strokes(colour, box, n):
        x1, y1, x2, y2 = box
        for _ in range(n):
            a, b = rng.uniform([x1, y1], [x2, y2]), rng.uniform([x1, y1], [x2, y2])
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), colour, max(1, t // 2))

    if shape == "rectangle":
        kind = rng.integers(0, 5)
        face, edge, ink = [(blue, white, white), (white, black, black), (yellow, black, black),
                           ((60, 120, 20), white, white), (white, red, black)][kind]
        cv2.rectangle(mask, (0, 0), (w - 1, s - 1), 255, -1)
        cv2.rectangle(img, (0, 0), (w - 1, s - 1), jit(edge), -1)
        cv2.rectangle(img, (t, t), (w - 1 - t, s - 1 - t), jit(face), -1)
        if rng.random() < 0.3:  # bus stop: a yellow disc with a green letter
            r = int(0.3 * min(s, w))
            cv2.circle(img, (w // 2, s // 2), r, jit(yellow), -1)
            cv2.line(img, (w // 2 - r // 2, s // 2), (w // 2 + r // 2, s // 2), (40, 120, 20), max(1, t))
        else:
            strokes(jit(ink), (2 * t, 2 * t, w - 2 * t, s - 2 * t), int(rng.integers(2, 9)))
    elif shape == "diamond":
        pts = np.int32([[w // 2, 0], [w - 1, s // 2], [w // 2, s - 1], [0, s // 2]])
        inner = np.int32([[w // 2, 2 * t], [w - 1 - 2 * t, s // 2], [w // 2, s - 1 - 2 * t], [2 * t, s // 2]])
        cv2.fillConvexPoly(mask, pts, 255)
        cv2.fillConvexPoly(img, pts, jit(white))
        cv2.fillConvexPoly(img, inner, jit(yellow))
    elif shape == "octagon":
        k = (math.sqrt(2) - 1) / 2 + 0.5
        q = np.array([[1 - k, 0], [k, 0], [1, 1 - k], [1, k], [k, 1], [1 - k, 1], [0, k], [0, 1 - k]])
        pts = np.int32(q * [w - 1, s - 1])
        cv2.fillConvexPoly(mask, pts, 255)
        cv2.fillConvexPoly(img, pts, jit(white))
        cv2.fillConvexPoly(img, np.int32((q - 0.5) * 0.88 * [w - 1, s - 1] + [w / 2, s / 2]), jit(red))
        strokes(jit(white), (w * 0.2, s * 0.45, w * 0.8, s * 0.55), 3)
    elif shape == "triangle":
        up = rng.random() < 0.8
        pts = np.int32([[w // 2, 0], [w - 1, s - 1], [0, s - 1]] if up else [[0, 0], [w - 1, 0], [w // 2, s - 1]])
        cv2.fillConvexPoly(mask, pts, 255)
        cv2.fillConvexPoly(img, pts, jit(red))
        c = pts.mean(0)
        cv2.fillConvexPoly(img, np.int32((pts - c) * 0.62 + c), jit(white))
        if up:
            strokes(jit(black), (w * 0.4, s * 0.45, w * 0.6, s * 0.8), 2)
    else:
        cv2.circle(mask, (w // 2, s // 2), s // 2 - 1, 255, -1)
        if rng.random() < 0.5:
            cv2.circle(img, (w // 2, s // 2), s // 2 - 1, jit(red), -1)
            cv2.circle(img, (w // 2, s // 2), int(s * 0.36), jit(white), -1)
            strokes(jit(black), (w * 0.35, s * 0.35, w * 0.65, s * 0.65), 2)
        else:
            cv2.circle(img, (w // 2, s // 2), s // 2 - 1, jit(blue), -1)
            strokes(jit(white), (w * 0.3, s * 0.3, w * 0.7, s * 0.7), 2)
    out = (max(3, w // 4), max(3, s // 4))
    return cv2.resize(img, out, interpolation=cv2.INTER_AREA), cv2.resize(mask, out, interpolation=cv2.INTER_AREA)


def paste(crop: np.ndarray, rng: np.random.Generator, shape: str, size: float) -> tuple | None:
    """Paste a rendered plate (on a thin grey pole, sometimes) into `crop`; its box or None."""
    face, alpha = render_plate(shape, size, rng)
    fh, fw = alpha.shape
    H, W = crop.shape[:2]
    if fh >= H - 2 or fw >= W - 2:
        return None
    x, y = int(rng.integers(0, W - fw)), int(rng.integers(0, H - fh))
    region = crop[y:y + fh, x:x + fw].astype(np.float32)
    gain = rng.uniform(0.55, 1.15) * np.clip(region.mean() / 120.0, 0.6, 1.3)
    face = np.clip(face.astype(np.float32) * gain + rng.normal(0, 4, face.shape), 0, 255)
    a = alpha.astype(np.float32)[..., None] / 255.0
    if rng.random() < 0.5:
        sigma = rng.uniform(0.3, 1.0)
        face, a = cv2.GaussianBlur(face, (0, 0), sigma), cv2.GaussianBlur(a, (0, 0), sigma)[..., None]
    if rng.random() < 0.6 and y + fh < H:
        pw = max(1, fw // 12)
        cv2.rectangle(crop, (x + fw // 2 - pw // 2, y + fh), (x + fw // 2 + pw // 2, H - 1),
                      tuple(int(v) for v in rng.uniform(90, 170, 3)), -1)
    crop[y:y + fh, x:x + fw] = (region * (1 - a) + face * a).astype(np.uint8)
    return (x - 0.5, y - 0.5, x + fw - 0.5, y + fh - 0.5)


def photometric(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = crop.astype(np.float32)
    x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean() * rng.uniform(0.6, 1.4)
    grey = x.mean(2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)
    x = x * rng.uniform(0.9, 1.1, 3)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.4, 1.2))
    x = x + rng.normal(0, rng.uniform(0, 6), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


@dataclass
class CropSampler:
    images: list[np.ndarray]  # half-size GTSDB photos
    boxes: list[np.ndarray]  # (n, 6): u1 v1 u2 v2 in the half-size pixels, SHAPES index, class (-1: unknown)
    size: int = 160
    paste_p: float = 0.6
    paste_px: tuple[float, float] = (7.0, 60.0)  # heights of the pasted plates, log-uniform
    scale: tuple[float, float] = (0.5, 1.7)  # crop scale factors, log-uniform

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, list[tuple]]:
        i = int(rng.integers(len(self.images)))
        img, gt = self.images[i], self.boxes[i]
        f = math.exp(rng.uniform(*np.log(self.scale)))
        side = self.size / f
        H, W = img.shape[:2]
        if len(gt) and rng.random() < 0.6:
            b = gt[int(rng.integers(len(gt)))]
            cx, cy = (b[0] + b[2]) / 2 + rng.uniform(-0.4, 0.4) * side, (b[1] + b[3]) / 2 + rng.uniform(-0.4, 0.4) * side
        else:
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        x0, y0 = cx - side / 2, cy - side / 2
        M = np.float32([[f, 0, -x0 * f], [0, f, -y0 * f]])
        crop = cv2.warpAffine(img, M, (self.size, self.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out = []
        for u1, v1, u2, v2, sh, c in gt:
            a = ((u1 + 0.5 - x0) * f - 0.5, (v1 + 0.5 - y0) * f - 0.5, (u2 + 0.5 - x0) * f - 0.5, (v2 + 0.5 - y0) * f - 0.5)
            cu, cv_ = (a[0] + a[2]) / 2, (a[1] + a[3]) / 2
            if 0 <= cu < self.size and 0 <= cv_ < self.size:
                out.append((*a, SHAPES[int(sh)], int(c)))
        if rng.random() < self.paste_p:
            for _ in range(int(rng.integers(1, 4))):
                shape = SHAPES[int(rng.choice(5, p=[0.55, 0.1, 0.1, 0.12, 0.13]))]
                b = paste(crop, rng, shape, math.exp(rng.uniform(*np.log(self.paste_px))))
                if b is not None and not any(_overlap(b, o[:4]) for o in out):
                    out.append((*b, shape, -1))
        return photometric(crop, rng), out


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def targets(boxes: list[tuple], size: int) -> tuple[np.ndarray, ...]:
    """Heatmap (1, g, g), box targets (4, g, g), shape and class ids (g, g; -1 = none), weight mask (g, g)."""
    g = size // STRIDE
    heat = np.zeros((g, g), np.float32)
    box = np.zeros((4, g, g), np.float32)
    shape = np.full((g, g), -1, np.int64)
    cls = np.full((g, g), -1, np.int64)
    mask = np.zeros((g, g), np.float32)
    yy, xx = np.mgrid[0:g, 0:g]
    for u1, v1, u2, v2, sh, c in boxes:
        w, h = (u2 - u1) / STRIDE, (v2 - v1) / STRIDE
        cx, cy = ((u1 + u2) / 2 + 0.5) / STRIDE, ((v1 + v2) / 2 + 0.5) / STRIDE
        ix, iy = min(int(cx), g - 1), min(int(cy), g - 1)
        sx, sy = max(w / 6, 0.5), max(h / 6, 0.5)
        heat = np.maximum(heat, np.exp(-((xx - ix) ** 2 / (2 * sx * sx) + (yy - iy) ** 2 / (2 * sy * sy))))
        heat[iy, ix] = 1.0
        box[:, iy, ix] = (math.log(max(w, 0.25)), math.log(max(h, 0.25)), cx - ix - 0.5, cy - iy - 0.5)
        shape[iy, ix] = SHAPES.index(sh)
        cls[iy, ix] = c
        mask[iy, ix] = 1.0
    return heat[None], box, shape, cls, mask


def focal_loss(logit: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = heat.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def losses(net: SignNet, x: torch.Tensor, t: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, dict]:
    heat_t, box_t, shape_t, cls_t, mask = t
    heat, box, cls = net(x)
    lh = focal_loss(heat, heat_t)
    n = mask.sum().clamp(min=1)
    lb = (F.smooth_l1_loss(box, box_t, reduction="none", beta=0.1).sum(1) * mask).sum() / n
    logits = cls.permute(0, 2, 3, 1)
    ls = F.cross_entropy(logits[..., : len(SHAPES)].reshape(-1, len(SHAPES)), shape_t.reshape(-1), ignore_index=-1) \
        if (shape_t >= 0).any() else heat.sum() * 0
    lc = F.cross_entropy(logits[..., len(SHAPES):].reshape(-1, len(GTSDB_NAMES)), cls_t.reshape(-1), ignore_index=-1) \
        if (cls_t >= 0).any() else heat.sum() * 0
    total = lh + lb + 0.5 * ls + 0.3 * lc
    return total, {k: float(v.detach()) for k, v in (("heat", lh), ("box", lb), ("shape", ls), ("class", lc))}


def load_half(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_2)
    if img is None:
        raise ValueError(f"{path}: not an image")
    return img


def fit(net: SignNet, sampler: CropSampler, steps: int, batch: int, lr: float, rng: np.random.Generator,
        log=print) -> list[dict]:
    """AdamW with a one-cycle schedule over `steps` batches of sampled crops; the loss log."""
    device = next(net.parameters()).device
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    log_rows = []
    t0 = time.perf_counter()
    net.train()
    for step in range(steps):
        xs, ts = [], []
        for _ in range(batch):
            c, b = sampler.sample(rng)
            xs.append(to_tensor(c))
            ts.append(targets(b, sampler.size))
        x = torch.stack(xs).to(device)
        t = tuple(torch.from_numpy(np.stack(a)).to(device) for a in zip(*ts))
        loss, parts = losses(net, x, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        log_rows.append({"step": step, "loss": float(loss.detach()), **parts, "seconds": time.perf_counter() - t0})
        if step % 50 == 0 or step == steps - 1:
            log(f"step {step:5d}/{steps} loss {log_rows[-1]['loss']:.3f} (heat {parts['heat']:.3f} box "
                f"{parts['box']:.3f} shape {parts['shape']:.3f} class {parts['class']:.3f}) "
                f"{time.perf_counter() - t0:.0f} s")
    net.eval()
    return log_rows


def train(gtsdb: Path, steps: int, batch: int, seed: int, n_val: int, width: int = 16, crop: int = 160,
          lr: float = 3e-3, log=print, init: Path | None = None, unlabelled: Path | None = None
          ) -> tuple[SignNet, dict, list[dict]]:
    """Train on GTSDB's photos minus a seeded validation split (from `init`'s weights when given), with
    our labels of the signs its truth leaves out (`unlabelled`: read_unlabelled_signs; the unsure ones are
    left as they were, background); returns the net, the split and the loss log."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    device = pick_device()
    images, boxes = read_gtsdb(gtsdb)
    by_stem = {p.stem: p for p in images}
    train_stems, val_stems = split_gtsdb(sorted(by_stem), seed, n_val)
    imgs = [load_half(by_stem[s]) for s in train_stems]
    extra = read_unlabelled_signs(unlabelled) if unlabelled is not None else {}
    half = lambda b: [(v + 0.5) / 2 - 0.5 for v in b[:4]]  # noqa: E731
    gts = [np.array([[*half(b), SHAPES.index(gtsdb_shape(b[4])), b[4]] for b in boxes[s]]
                    + [[*half(b), SHAPES.index(b[4]), -1] for b in extra.get(s, []) if b[4] != "unsure"]
                    ).reshape(-1, 6) for s in train_stems]
    sampler = CropSampler(imgs, gts, size=crop)
    if init is not None:
        net, ckpt = load(init, device)
        if ckpt.get("val_stems") != val_stems:
            raise ValueError(f"{init}: trained with another validation split (seed or --val differ)")
    else:
        net = SignNet(width).to(device)
    log_rows = fit(net, sampler, steps, batch, lr, rng, log) if steps else []
    net.eval()
    return net, {"train": train_stems, "val": val_stems}, log_rows


def average_precision(dets: list[tuple[str, float, np.ndarray]], truth: dict[str, np.ndarray], iou: float = 0.5,
                      ignore: dict[str, np.ndarray] | None = None) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Class-agnostic AP (all points, VOC 2010+), with the precision/recall curve and its score thresholds.
    A detection that finds no truth but lies on an `ignore` box (a real sign the truth does not label:
    PASCAL's "difficult", KITTI's DontCare) is left out of the curve, neither found nor false."""
    from stages.signs.sign_detect import box_iou

    n_gt = sum(len(v) for v in truth.values())
    used = {k: np.zeros(len(v), bool) for k, v in truth.items()}
    dets = sorted(dets, key=lambda d: -d[1])
    tp = np.zeros(len(dets))
    counted = np.ones(len(dets), bool)
    for k, (frame, _, b) in enumerate(dets):
        g = truth.get(frame, np.zeros((0, 4)))
        if len(g):
            ious = box_iou(b, g)[0]
            j = int(np.argmax(ious))
            if ious[j] >= iou and not used[frame][j]:
                used[frame][j] = True
                tp[k] = 1
                continue
        skip = ignore.get(frame, np.zeros((0, 4))) if ignore else np.zeros((0, 4))
        counted[k] = not (len(skip) and box_iou(b, skip)[0].max() >= iou)
    dets, tp = [d for d, c in zip(dets, counted) if c], tp[counted]
    ctp = np.cumsum(tp)
    recall = ctp / max(n_gt, 1)
    precision = ctp / np.arange(1, len(dets) + 1)
    mpre = np.concatenate([[0], precision, [0]])
    mrec = np.concatenate([[0], recall, [recall[-1] if len(recall) else 0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    ap = float(np.sum((mrec[1:] - mrec[:-1]) * mpre[1:]))
    return ap, precision, recall, np.array([d[1] for d in dets])


def half_state(net: nn.Module) -> dict:
    """The net's weights in half precision: the shipped files at half their size."""
    return {k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()}


def from_half(net: nn.Module, state: dict, device: torch.device | None = None) -> nn.Module:
    """`net` with a `half_state` loaded back in full precision, in eval mode on `device`."""
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return net.eval().to(device or pick_device())


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """`net` (in eval mode, for inference only) with each Conv2d + BatchNorm2d pair of its Sequentials merged
    into one conv: the same outputs (to float rounding) in a fifth less CPU time."""
    for seq in [m for m in net.modules() if isinstance(m, nn.Sequential)]:
        for k in range(len(seq) - 1):
            if isinstance(seq[k], nn.Conv2d) and isinstance(seq[k + 1], nn.BatchNorm2d):
                seq[k], seq[k + 1] = fuse_conv_bn_eval(seq[k], seq[k + 1]), nn.Identity()
    return net


def save(net: SignNet, path: Path, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": "SignNet", "width": net.width, "model": half_state(net), **meta}, path)


def load(path: Path, device: torch.device | None = None) -> tuple[SignNet, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "SignNet":
        raise ValueError(f"{path}: not SignNet weights")
    return from_half(SignNet(int(ckpt["width"])), ckpt["model"], device), ckpt


def evaluate(net: SignNet, paths: list[Path], truth: dict[str, np.ndarray], max_height: int = 400,
             min_score: float = 0.05) -> dict:
    """Class-agnostic AP at IoU 0.5 over full-size images, the PR curve, and the seconds per image."""
    dets, t0 = [], time.perf_counter()
    for p in paths:
        img = cv2.imread(str(p))
        for d in detect_image(net, img, min_score, max_height):
            dets.append((p.stem, d["score"], np.array([d["u1"], d["v1"], d["u2"], d["v2"]])))
    seconds = (time.perf_counter() - t0) / max(len(paths), 1)
    ap, precision, recall, scores = average_precision(dets, truth)
    return {"ap50": ap, "precision": precision, "recall": recall, "scores": scores, "seconds_per_image": seconds,
            "n_images": len(paths), "n_boxes": int(sum(len(v) for v in truth.values()))}


def operating_point(ev: dict, min_precision: float = 0.9) -> dict:
    """The lowest score threshold whose precision is still >= min_precision (the most recall there)."""
    p, r, s = ev["precision"], ev["recall"], ev["scores"]
    ok = np.flatnonzero(p >= min_precision)
    if not len(ok):
        return {"threshold": 0.5, "precision": float("nan"), "recall": float("nan")}
    k = ok[np.argmax(r[ok])]
    return {"threshold": float(s[k]), "precision": float(p[k]), "recall": float(r[k])}


def plot_curves(log_rows: list[dict], ev: dict, out_dir: Path, stem: str = "sign_net",
                title: str = "sign detector training on GTSDB") -> tuple[Path, Path]:
    """The loss and PR curves as out_dir/<stem>_loss.png and <stem>_pr.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    steps = np.array([r["step"] for r in log_rows])
    fig, ax = plt.subplots(figsize=(6, 4))
    for key in [k for k in log_rows[0] if k not in ("step", "seconds")]:
        v = np.array([r[key] for r in log_rows])
        k = max(1, len(v) // 50)
        smooth = np.convolve(v, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (running mean)")
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    loss_png = out_dir / f"{stem}_loss.png"
    fig.savefig(loss_png, dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ev["recall"], ev["precision"])
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(f"GTSDB validation split ({ev['n_images']} photos, {ev['n_boxes']} signs): AP@0.5 {ev['ap50']:.3f}",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    pr_png = out_dir / f"{stem}_pr.png"
    fig.savefig(pr_png, dpi=100)
    plt.close(fig)
    return loss_png, pr_png


def metrics_json(weights: Path) -> Path:
    """The metrics json beside a weights file: sign_net.pt -> sign_net_metrics.json."""
    return Path(weights).with_name(f"{Path(weights).stem}_metrics.json")


def train_and_report(gtsdb: Path, out: Path, steps: int = 2000, batch: int = 16, seed: int = 0, n_val: int = 120,
                     width: int = 16, crop: int = 160, command: str = "", log=print, lr: float = 3e-3,
                     init: Path | None = None, unlabelled: Path | None = None) -> dict:
    """Train, measure on the validation split, write the weights (with their command and figures), a
    metrics json and the loss and PR curves beside them."""
    import json

    t0 = time.perf_counter()
    before = torch.load(init, map_location="cpu", weights_only=True).get("figures", {}) if init else {}
    net, split, log_rows = train(gtsdb, steps, batch, seed, n_val, width, crop, lr=lr, log=log, init=init,
                                 unlabelled=unlabelled)
    train_s = time.perf_counter() - t0
    images, boxes = read_gtsdb(gtsdb)
    by_stem = {p.stem: p for p in images}
    truth = {s: np.array([b[:4] for b in boxes[s]]).reshape(-1, 4) for s in split["val"]}
    ev = evaluate(net, [by_stem[s] for s in split["val"]], truth)
    op = operating_point(ev)
    figures = {"command": command, "seed": seed, "steps": steps, "batch": batch, "crop": crop, "width": width,
               "device": str(pick_device()), "train_seconds": train_s, "n_train_images": len(split["train"]),
               "n_val_images": len(split["val"]), "val_boxes": ev["n_boxes"], "val_ap50": ev["ap50"],
               "val_seconds_per_image": ev["seconds_per_image"], "min_score": op["threshold"],
               "val_precision_at_min_score": op["precision"], "val_recall_at_min_score": op["recall"],
               "loss_first": float(np.mean([r["loss"] for r in log_rows[:20]])),
               "loss_last": float(np.mean([r["loss"] for r in log_rows[-50:]])), "lr": lr,
               "unlabelled": unlabelled.name if unlabelled is not None else None}
    if before:
        figures["init"] = before  # how the starting weights were made
        figures["total_train_seconds"] = train_s + before.get("total_train_seconds", before.get("train_seconds", 0.0))
    save(net, out, {"figures": figures, "val_stems": split["val"]})
    loss_png, pr_png = plot_curves(log_rows, ev, out.parent, out.stem)
    figures.update({"weights": str(out), "bytes": out.stat().st_size, "loss_png": str(loss_png), "pr_png": str(pr_png)})
    metrics_json(out).write_text(json.dumps({**figures, "val_stems": split["val"]}, indent=1))
    return figures
