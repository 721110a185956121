"""The Reprojection Loss Network: a small CNN that corrects a sign's 3D box so its reprojection fits the 2D truth.

Input: image + depth + validity crops around each box's reprojection, plus the box's image
geometry. Output: bounded corrections of the box's centre (x, y), size (w, h) and yaw; depth z is
kept, since a box's reprojection cannot tell its distance. Trained with the GIoU loss (our own,
torchvision is not available) on the reprojected box, plus the edge error that sign_eval scores, with Adam.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import map_coordinates
from torch import nn

from stages.signs.sign_geometry import box_columns, boxes_of, reproject_box
from stages.signs.stereo_depth import load_depth
from storage.kitti import KittiStereo
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table

CROP = 40  # default crop side in pixels; the box spans its central INNER_FRACTION
INNER_FRACTION = 0.6
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "rln.pt"
_LIMITS = torch.tensor([0.25, 0.25, 0.2, 0.2, 0.6])  # max |dx/w|, |dy/h|, |dlog w|, |dlog h|, |dyaw| (rad)


@dataclass(frozen=True)
class RlnParams:
    frames: str = ""
    passes: int = 0  # refinement passes; 0 = as many as the checkpoint was trained for


class ReprojectionLossNet(nn.Module):
    """Crops (5, crop, crop) + box features (6) -> bounded corrections (dx/w, dy/h, dlog w, dlog h, dyaw)."""

    def __init__(self, width: int = 16, crop: int = CROP):
        super().__init__()
        self.crop = crop
        self.conv = nn.Sequential(
            nn.Conv2d(5, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, 2 * width, 3, padding=1, stride=2), nn.ReLU(),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1, stride=2), nn.ReLU(),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1, stride=2), nn.ReLU(),
            nn.Flatten(), nn.Linear(2 * width * (crop // 8) ** 2, 128), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(128 + 6, 64), nn.ReLU(), nn.Linear(64, 5))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, crops: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(torch.cat([self.conv(crops), feats], 1))) * _LIMITS


def apply_corrections(boxes: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Boxes (n, 7) corrected by the net's output (n, 5)."""
    x, y, z, w, h, t, yaw = boxes.unbind(1)
    return torch.stack([x + delta[:, 0] * w, y + delta[:, 1] * h, z, w * torch.exp(delta[:, 2]),
                        h * torch.exp(delta[:, 3]), t, yaw + delta[:, 4]], 1)


def reproject_torch(P: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Differentiable 2D box (n, 4) of the projected corners of boxes (n, 7) under per-box P (n, 3, 4)."""
    x, y, z, w, h, t, yaw = boxes.unbind(1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    signs = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=boxes.dtype) / 2
    lx, ly, lz = (signs[None, :, 0] * w[:, None], signs[None, :, 1] * h[:, None], signs[None, :, 2] * t[:, None])
    px = x[:, None] + lx * c[:, None] + lz * s[:, None]
    py = y[:, None] + ly
    pz = z[:, None] - lx * s[:, None] + lz * c[:, None]
    pts = torch.stack([px, py, pz, torch.ones_like(px)], -1)  # (n, 8, 4)
    uvw = torch.einsum("nij,nkj->nki", P, pts)
    uv = uvw[..., :2] / uvw[..., 2:3]
    return torch.cat([uv.min(1).values, uv.max(1).values], 1)


def giou_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """1 - generalised IoU (Rezatofighi et al. 2019) per pair of boxes [u1 v1 u2 v2]."""
    area = lambda b: (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)  # noqa: E731
    lt, rb = torch.maximum(pred[:, :2], gt[:, :2]), torch.minimum(pred[:, 2:], gt[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    union = area(pred) + area(gt) - inter
    iou = inter / union.clamp(min=1e-9)
    hull = (torch.maximum(pred[:, 2:], gt[:, 2:]) - torch.minimum(pred[:, :2], gt[:, :2])).clamp(min=0).prod(1)
    return 1 - (iou - (hull - union) / hull.clamp(min=1e-9))


def edge_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """sign_eval's reprojection error as a fraction (not %), per box, so training minimises the score."""
    w = (gt[:, 2] - gt[:, 0]).clamp(min=1e-6)
    h = (gt[:, 3] - gt[:, 1]).clamp(min=1e-6)
    return ((pred - gt).abs() / torch.stack([w, h, w, h], 1)).mean(1)


def crop_frame(rbox: torch.Tensor, crop: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Image position of crop pixel (0, 0) and the image pixels per crop pixel (n, 2) each, of the crops
    make_inputs cuts around reprojected boxes (n, 4): the box spans the central INNER_FRACTION, its
    centre at the crop's centre."""
    inner = INNER_FRACTION * crop
    scale = (rbox[:, 2:] - rbox[:, :2]).clamp(min=1.0) / inner
    return rbox[:, :2] - ((crop - inner) / 2 - 0.5) * scale, scale


def make_inputs(img: np.ndarray, depth: np.ndarray, valid: np.ndarray, rboxes: np.ndarray, z: np.ndarray,
                crop: int = CROP) -> tuple[np.ndarray, np.ndarray]:
    """Crops (n, 5, crop, crop) around reprojected boxes (n, 4) at depths z (n) and their feature vectors
    (n, 6). The crops are colour, depth relative to the box's, and validity, sampled at exact float
    positions (OpenCV's warps round them to 1/32 pixel, a third of the precision small signs need) and
    symmetric about each box's centre, so the mirrored image gives the mirrored crop."""
    rboxes = np.asarray(rboxes, np.float64).reshape(-1, 4)
    z = np.asarray(z, np.float64).reshape(-1)
    origin, scale = (t.numpy() for t in crop_frame(torch.from_numpy(rboxes), crop))
    steps = np.arange(crop)
    vv = np.broadcast_to((origin[:, 1, None] + steps * scale[:, 1, None])[:, :, None], (len(origin), crop, crop))
    uu = np.broadcast_to((origin[:, 0, None] + steps * scale[:, 0, None])[:, None, :], (len(origin), crop, crop))
    at = lambda a, order: map_coordinates(a, [vv, uu], order=order, mode="nearest")  # noqa: E731
    rgb = np.stack([at(img[..., c].astype(np.float32), 1) for c in range(3)], 1) / 255.0 - 0.5
    d = at(depth, 0)
    rel = np.clip(np.where(d > 0, d / np.maximum(z, 1e-3)[:, None, None] - 1.0, 1.0), -1, 1)
    crops = np.concatenate([rgb, rel[:, None], at(valid.astype(np.float32), 0)[:, None]], 1).astype(np.float32)
    h, w = img.shape[:2]
    u1, v1, u2, v2 = rboxes.T
    feats = np.stack([u1 / w, v1 / h, u2 / w, v2 / h, np.log(np.maximum(u2 - u1, 1.0) / 50.0),
                      np.log(np.maximum(z, 0.1) / 20.0)], 1).astype(np.float32)
    return crops, feats


def mirror_camera(P: np.ndarray, width: int) -> np.ndarray:
    """The projection matrix of the horizontally flipped image (u -> width - 1 - u) of the scene mirrored
    in x: a box with x and yaw negated projects under it to the flipped image of the box."""
    return np.array([[-1.0, 0, width - 1], [0, 1, 0], [0, 0, 1]]) @ P @ np.diag([-1.0, 1, 1, 1])


def mirror_boxes(boxes: np.ndarray) -> np.ndarray:
    """Boxes (n, 7) of the x-mirrored scene (see mirror_camera)."""
    out = np.array(boxes, np.float64).reshape(-1, 7)
    out[:, 0] *= -1
    out[:, 6] *= -1
    return out


def mirror_edges(edges, width: int):
    """2D boxes (n, 4) [u1 v1 u2 v2] in the horizontally flipped image (and back)."""
    return edges[:, [2, 1, 0, 3]] * np.array([-1.0, 1, -1, 1]) + np.array([width - 1.0, 0, width - 1, 0])


def build_inputs(ds: KittiStereo, depth_path: Path, rows: list[dict], boxes: np.ndarray, crop: int = CROP,
                 mirror: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Crops, features, boxes (n, 7) and projection matrices (n, 3, 4) for 3D boxes of table rows' frames;
    with `mirror`, of the flipped images, boxes given in the mirrored scene (training augmentation)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    crops = np.zeros((len(boxes), 5, crop, crop), np.float32)
    feats = np.zeros((len(boxes), 6), np.float32)
    mats = np.zeros((len(boxes), 3, 4))
    frames = np.array([r["frame"] for r in rows])
    for frame in dict.fromkeys(frames):
        sel = np.flatnonzero(frames == frame)
        calib = ds.calib(frame)
        img, depth, valid, P = ds.image(frame, 2), *load_depth(depth_path, frame, calib), calib.P2
        if mirror:
            img, depth, valid = (np.ascontiguousarray(a[:, ::-1]) for a in (img, depth, valid))
            P = mirror_camera(P, img.shape[1])
        crops[sel], feats[sel] = make_inputs(img, depth, valid, reproject_box(P, boxes[sel]), boxes[sel, 2], crop)
        mats[sel] = P
    return torch.from_numpy(crops), torch.from_numpy(feats), torch.from_numpy(boxes), torch.from_numpy(mats)


def perturb(boxes: np.ndarray, rng: np.random.Generator, copies: int, scale: float = 0.06) -> np.ndarray:
    """Training augmentation: each box plus `copies` shifted and resized variants, as loose boxes are."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = [boxes]
    for _ in range(copies):
        b = boxes.copy()
        b[:, 0] += rng.normal(0, scale, len(b)) * b[:, 3]
        b[:, 1] += rng.normal(0, scale, len(b)) * b[:, 4]
        b[:, 3] *= np.exp(rng.normal(0, scale, len(b)))
        b[:, 4] *= np.exp(rng.normal(0, scale, len(b)))
        out.append(b)
    return np.concatenate(out)


_MIRROR_SIGN = torch.tensor([-1.0, 1, 1, 1, -1])  # corrections in the mirrored scene -> in the scene


@dataclass
class Rln:
    """A loaded checkpoint: the net, its refinement passes and whether it averages each correction with
    the one it predicts on the mirrored image (flip test-time augmentation)."""

    model: ReprojectionLossNet
    passes: int = 1
    flip: bool = False


def load_rln(path: Path) -> Rln:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model = ReprojectionLossNet(state["width"], state.get("crop", CROP))
        model.load_state_dict(state["model"])
    except (OSError, RuntimeError, KeyError, TypeError, AttributeError) as exc:
        raise StageError(f"{path}: not a ReprojectionLossNet checkpoint ({type(exc).__name__})") from None
    return Rln(model.eval(), int(state.get("passes", 1)), bool(state.get("flip", False)))


def predict(net: Rln, ds: KittiStereo, depth_path: Path, rows: list[dict], boxes: np.ndarray) -> np.ndarray:
    """One correction of boxes (n, 7) by the net on crops around their reprojection; with `net.flip`,
    the mean of that and the net's correction on the mirrored image, mapped back to the scene."""
    crops, feats, b, _ = build_inputs(ds, depth_path, rows, boxes, net.model.crop)
    with torch.no_grad():
        delta = net.model(crops, feats)
        if net.flip:
            mcrops, mfeats, _, _ = build_inputs(ds, depth_path, rows, mirror_boxes(boxes), net.model.crop, mirror=True)
            delta = (delta + net.model(mcrops, mfeats) * _MIRROR_SIGN) / 2
    return apply_corrections(b, delta.double()).numpy()


def refine_boxes(net: Rln, ds: KittiStereo, depth_path: Path, rows: list[dict], boxes: np.ndarray,
                 passes: int = 0) -> np.ndarray:
    """`passes` (default: the checkpoint's) corrections in turn, each on crops taken around the previous
    pass's reprojection."""
    for _ in range(passes or net.passes):
        boxes = predict(net, ds, depth_path, rows, boxes)
    return boxes


def rln(io: StageIO, params: RlnParams) -> None:
    """Corrected boxes (sign_boxes_rln.parquet): `rln_*` columns; without a model they equal `init_*`."""
    ds = KittiStereo.open(io.input("stereo"))
    rows = read_rows(io.input("boxes"))
    if params.frames:
        wanted = set(params.frames.split(","))
        rows = [r for r in rows if r["frame"] in wanted]
    if "model" in io.inputs and rows:
        new = refine_boxes(load_rln(io.input("model")), ds, io.input("depth"), rows, boxes_of(rows, "init_"),
                           params.passes)
    else:
        new = boxes_of(rows, "init_")
        if rows:
            io.warn("no RLN model given; rln boxes equal the initial boxes")
    out = []
    for r, b in zip(rows, new):
        row = dict(r)
        P = ds.calib(r["frame"]).P2
        row.update({k: float(v[0]) for k, v in box_columns("rln_", b[None], P).items()})
        row.update({k: float(v[0]) for k, v in box_columns("", b[None], P).items()})
        out.append(row)
    write_table(io.output("boxes", "sign_boxes_rln.parquet", kind="table"), out)
    io.metric("n_boxes", len(out))


def _finite(data: list[torch.Tensor]) -> list[torch.Tensor]:
    """The samples whose every tensor is finite: one NaN box makes every weight NaN after a step."""
    keep = torch.stack([torch.isfinite(t.reshape(len(t), -1)).all(1) for t in data]).all(0)
    return [t[keep] for t in data]


def train_rln(samples: list[tuple], out_dir: Path, epochs: int = 40, lr: float = 1e-3, test_groups: int = 1,
              seed: int = 0, device: str | None = None, passes: int = 1, flip: bool = True, width: int = 16) -> dict:
    """Train on (crops, feats, boxes, P, gt_boxes) sample tensors; writes rln.pt, loss_curve.png, metrics.
    `passes` and `flip` go into the checkpoint: how many refinement passes inference runs, and whether
    it averages with the mirrored image's corrections.

    The split is by sample groups (one per scene folder): the first `test_groups` are held out, so
    test signs come from unseen scenes.
    """
    torch.manual_seed(seed)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cat = lambda group, k: torch.cat([g[k] for g in group]) if group else torch.zeros(0)  # noqa: E731
    train_g, test_g = samples[test_groups:], samples[:test_groups]
    if not train_g or not len(cat(train_g, 0)):
        raise StageError("train-rln: no training signs (did the detector find any matched to the truth?)")
    tr = _finite([cat(train_g, k).to(dev) for k in range(5)])
    te = _finite([cat(test_g, k).to(dev) for k in range(5)]) if test_g else None
    model = ReprojectionLossNet(width, crop=tr[0].shape[-1]).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    curve = {"train": [], "test": []}

    def loss_of(data, train: bool):
        crops, feats, boxes, P, gt = data
        delta = model(crops, feats).double()
        pred = reproject_torch(P, apply_corrections(boxes, delta))
        loss = giou_loss(pred, gt) + edge_error(pred, gt)
        if train:
            loss = loss + 1e-3 * (delta ** 2).sum(1)
        return loss.mean(), pred

    t0 = time.perf_counter()
    n = len(tr[0])
    for _ in range(epochs):
        model.train()
        total = 0.0
        for idx in torch.randperm(n, device=dev).split(64):
            opt.zero_grad()
            loss, _ = loss_of([a[idx] for a in tr], True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        curve["train"].append(total / n)
        if te is not None:
            model.eval()
            with torch.no_grad():
                curve["test"].append(float(loss_of(te, False)[0]))
    model.eval()
    figures = {"epochs": epochs, "n_train": n, "n_test": len(te[0]) if te else 0,
               "train_seconds": time.perf_counter() - t0, "device": str(dev)}
    with torch.no_grad():
        for name, data in (("train", tr), ("test", te)):
            if data is None:
                continue
            before = reproject_torch(data[3], data[2])
            _, after = loss_of(data, False)
            figures[f"{name}_reproj_error_init_pct"] = float(edge_error(before, data[4]).mean() * 100)
            figures[f"{name}_reproj_error_rln_pct"] = float(edge_error(after, data[4]).mean() * 100)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.cpu().state_dict(), "width": model.conv[0].out_channels, "crop": model.crop,
                "passes": passes, "flip": flip, "figures": figures},
               out_dir / "rln.pt")
    _plot_curve(curve, out_dir / "loss_curve.png")
    (out_dir / "rln_metrics.json").write_text(json.dumps(figures, indent=2))
    return figures


def _plot_curve(curve: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(curve["train"], label="train")
    if curve["test"]:
        ax.plot(curve["test"], label="test")
    ax.set_xlabel("epoch")
    ax.set_ylabel("GIoU loss + edge error")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@dataclass(frozen=True)
class RlnTrainParams:
    epochs: int = 50
    lr: float = 2e-3
    test_groups: int = 1
    seed: int = 100
    device: str = ""  # empty = CUDA when available, else CPU
    passes: int = 1  # refinement passes inference runs (stored in the checkpoint)
    flip: bool = True  # inference averages with the mirrored image's corrections (stored in the checkpoint)
    width: int = 16  # channels of the net's first layer


def rln_train(io: StageIO, params: RlnTrainParams) -> None:
    """Train the RLN on a samples file (list of per-scene tensor groups); the checkpoint is the artifact."""
    try:
        samples = torch.load(io.input("samples"), map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as exc:
        raise StageError(f"{io.input('samples')}: not an RLN samples file ({type(exc).__name__})") from None
    for name, filename in (("model", "rln.pt"), ("curve", "loss_curve.png"), ("metrics", "rln_metrics.json")):
        io.output(name, filename, kind="model" if name == "model" else name)
    figures = train_rln([tuple(g) for g in samples], io.outdir, epochs=params.epochs, lr=params.lr,
                        test_groups=params.test_groups, seed=params.seed, device=params.device or None,
                        passes=params.passes, flip=params.flip, width=params.width)
    for k, v in figures.items():
        io.metric(k, v)


TRAIN_STAGE = Stage(name="rln_train", fn=rln_train, params=RlnTrainParams, inputs=("samples",),
                    outputs=("model", "curve", "metrics"))

STAGE = Stage(name="rln", fn=rln, params=RlnParams, inputs=("stereo", "depth", "boxes"), outputs=("boxes",),
              optional_inputs=("model",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
