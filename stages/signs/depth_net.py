"""A learned stereo depth option: a small depth-cost-volume network in the spirit of Pseudo-LiDAR++'s SDN.

Features of both views at 1/4 resolution; for each of `n_bins` depth hypotheses the right features
are shifted by that depth's disparity (fx*B/z) and correlated with the left ones; a 3D convolution
regularises the volume, a soft-argmin over the depth bins gives depth, trained with smooth-L1 on
depth (SDN's point: the loss and the bins live in depth, not disparity). Trainable on our
generated scenes (`depth_2/` truth) with `roadhealth signs train-depth`; stereo_depth loads it.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from storage.kitti import KittiStereo, StereoCalib
from storage.stage import StageError


class CostVolumeDepthNet(nn.Module):
    def __init__(self, n_bins: int = 48, min_depth: float = 2.0, max_depth: float = 80.0, feat: int = 16):
        super().__init__()
        self.n_bins, self.min_depth, self.max_depth, self.feat = n_bins, min_depth, max_depth, feat
        self.features = nn.Sequential(
            nn.Conv2d(3, feat, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(feat, feat, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(feat, feat, 3, padding=1))
        self.regularise = nn.Sequential(
            nn.Conv3d(1, 8, 3, padding=1), nn.ReLU(), nn.Conv3d(8, 8, 3, padding=1), nn.ReLU(),
            nn.Conv3d(8, 1, 3, padding=1))

    def bins(self, device) -> torch.Tensor:
        return torch.linspace(self.min_depth, self.max_depth, self.n_bins, device=device)

    def forward(self, left: torch.Tensor, right: torch.Tensor, focal_baseline: torch.Tensor) -> torch.Tensor:
        """left, right (B, 3, H, W) in [-0.5, 0.5]; focal_baseline (B,) = fx*B in px*m -> depth (B, H, W)."""
        fl, fr = self.features(left), self.features(right)
        b, c, h, w = fl.shape
        z = self.bins(left.device)
        disp = focal_baseline[:, None] / z[None, :] / (left.shape[-1] / w)  # (B, D) at feature scale
        xs = torch.arange(w, device=left.device, dtype=fl.dtype)
        gx = (xs[None, None, :] - disp[:, :, None]) / (w - 1) * 2 - 1  # (B, D, W)
        gy = torch.linspace(-1, 1, h, device=left.device, dtype=fl.dtype)
        grid = torch.stack([gx[:, :, None, :].expand(b, self.n_bins, h, w),
                            gy[None, None, :, None].expand(b, self.n_bins, h, w)], -1)
        warped = F.grid_sample(fr, grid.reshape(b, self.n_bins * h, w, 2), align_corners=True)
        warped = warped.reshape(b, c, self.n_bins, h, w)
        cost = (fl[:, :, None] * warped).mean(1, keepdim=True)  # (B, 1, D, h, w)
        prob = torch.softmax(self.regularise(cost)[:, 0], 1)
        depth = (prob * z[None, :, None, None]).sum(1, keepdim=True)
        return F.interpolate(depth, size=left.shape[-2:], mode="bilinear", align_corners=False)[:, 0]


def _tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img[..., ::-1].astype(np.float32) / 255.0 - 0.5).permute(2, 0, 1)[None]


def load_depth_net(path: Path) -> CostVolumeDepthNet:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        net = CostVolumeDepthNet(**state["config"])
        net.load_state_dict(state["model"])
    except (OSError, RuntimeError, KeyError, TypeError) as exc:
        raise StageError(f"{path}: not a CostVolumeDepthNet checkpoint ({type(exc).__name__})") from None
    return net.eval()


def predict_disparity(net: CostVolumeDepthNet, left: np.ndarray, right: np.ndarray, calib: StereoCalib) -> np.ndarray:
    """Left-image disparity (px) from the net's depth, so it slots in where SGBM's disparity goes."""
    h, w = left.shape[:2]
    ph, pw = (-h) % 8, (-w) % 8
    pad = lambda im: cv2.copyMakeBorder(im, 0, ph, 0, pw, cv2.BORDER_REPLICATE)  # noqa: E731
    fb = calib.fx * calib.baseline
    with torch.no_grad():
        depth = net(_tensor(pad(left)), _tensor(pad(right)), torch.tensor([fb]))[0, :h, :w].numpy()
    return (fb / np.maximum(depth, 1e-3)).astype(np.float32)


def read_depth_truth(root: Path, frame: str) -> np.ndarray:
    """Generated depth truth (uint16 PNG, metres x 256; 0 = none)."""
    raw = cv2.imread(str(root / "depth_2" / f"{frame}.png"), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise StageError(f"{root}: no depth_2/{frame}.png truth (generate scenes with `roadhealth signs synth`)")
    return raw.astype(np.float32) / 256.0


def train_depth_net(scene_dirs: list[Path], out: Path, epochs: int = 20, lr: float = 3e-3, seed: int = 0,
                    crop: tuple[int, int] = (128, 320)) -> dict:
    """Train on random crops of generated stereo frames; smooth-L1 depth loss on pixels with truth."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    frames = []
    for d in scene_dirs:
        ds = KittiStereo.open(d)
        for f in ds.frames():
            c = ds.calib(f)
            frames.append((_tensor(ds.image(f, 2)), _tensor(ds.image(f, 3)),
                           torch.from_numpy(read_depth_truth(d, f))[None], c.fx * c.baseline))
    net = CostVolumeDepthNet()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    curve = []
    t0 = time.perf_counter()
    for _ in range(epochs):
        total = 0.0
        for i in rng.permutation(len(frames)):
            left, right, depth, fb = frames[i]
            h, w = left.shape[-2:]
            ch, cw = min(crop[0], h - h % 8), min(crop[1], w - w % 8)
            y0 = int(rng.integers(0, h - ch + 1))
            # the crop keeps full rows' columns [x0, x0 + cw) in both views: disparity is unchanged
            x0 = int(rng.integers(0, w - cw + 1))
            sl = (..., slice(y0, y0 + ch), slice(x0, x0 + cw))
            pred = net(left[sl], right[sl], torch.tensor([fb]))
            gt = depth[sl]
            ok = (gt > 0) & (gt < net.max_depth)
            if not ok.any():
                continue
            loss = F.smooth_l1_loss(pred[ok], gt[ok])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
        curve.append(total / max(len(frames), 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    config = {"n_bins": net.n_bins, "min_depth": net.min_depth, "max_depth": net.max_depth, "feat": net.feat}
    torch.save({"model": net.state_dict(), "config": config, "curve": curve}, out)
    return {"n_frames": len(frames), "epochs": epochs, "loss_first": curve[0] if curve else float("nan"),
            "loss_last": curve[-1] if curve else float("nan"), "seconds": time.perf_counter() - t0}
