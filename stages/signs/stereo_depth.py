"""Dense depth for the left colour camera of each stereo frame: SGBM by default, a learned net on request.

SGBM (OpenCV) gives sub-pixel disparity; a left-right consistency check drops occluded and
mismatched pixels, and holes are filled row-wise from the farther neighbour so later stages can
still sample every pixel while knowing which ones were measured (`valid`). Depth = fx*B/disparity
with fx and B from P2/P3. A `CostVolumeDepthNet` checkpoint (optional input `model`) replaces SGBM when given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.kitti import KittiStereo, StereoCalib
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main


@dataclass(frozen=True)
class StereoDepthParams:
    num_disparities: int = 128  # multiple of 16; min depth = fx*B/num_disparities
    block_size: int = 5
    uniqueness: int = 10
    lr_max_diff: float = 1.0  # left-right check tolerance in pixels
    fill_holes: bool = True
    frames: str = ""  # comma-separated frame names; empty = all


def select_frames(ds: KittiStereo, frames: str) -> list[str]:
    """The frames a sign stage works on: all, or the listed ones (each must exist)."""
    have = ds.frames()
    if not frames:
        return have
    wanted = [f.strip() for f in frames.split(",") if f.strip()]
    missing = [f for f in wanted if f not in have]
    if missing:
        raise StageError(f"frames not in {ds.root}: {', '.join(missing[:5])}")
    return wanted


def sgbm_disparity(left: np.ndarray, right: np.ndarray, p: StereoDepthParams) -> tuple[np.ndarray, np.ndarray]:
    """Left-image disparity (float32, px) and the mask of pixels that pass the left-right check."""
    if p.num_disparities % 16 or p.num_disparities <= 0:
        raise StageError(f"num_disparities must be a positive multiple of 16, got {p.num_disparities}")
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im for im in (left, right))
    bs = p.block_size
    sgbm = cv2.StereoSGBM.create(minDisparity=0, numDisparities=p.num_disparities, blockSize=bs,
                                 P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=-1, uniquenessRatio=p.uniqueness,
                                 speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    # pad so pixels near the image edges get the full disparity range (SGBM leaves the first
    # num_disparities columns empty otherwise); the pad is cut off again
    pad = p.num_disparities
    padded = [cv2.copyMakeBorder(g, 0, 0, pad, 0, cv2.BORDER_REPLICATE) for g in (gl, gr)]
    disp_l = sgbm.compute(*padded)[:, pad:].astype(np.float32) / 16.0
    flipped = [cv2.copyMakeBorder(g[:, ::-1], 0, 0, pad, 0, cv2.BORDER_REPLICATE) for g in (gr, gl)]
    disp_r = sgbm.compute(*flipped)[:, pad:][:, ::-1].astype(np.float32) / 16.0
    h, w = disp_l.shape
    cols = np.arange(w)[None, :] - np.round(disp_l).astype(int)
    inside = (cols >= 0) & (disp_l > 0)
    back = np.take_along_axis(disp_r, np.clip(cols, 0, w - 1), axis=1)
    valid = inside & (np.abs(disp_l - back) <= p.lr_max_diff)
    return disp_l, valid


def fill_holes(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels with the smaller (farther) of the nearest valid disparities left and right."""
    h, w = disp.shape
    idx = np.where(valid, np.arange(w)[None, :], -1)
    left = np.maximum.accumulate(idx, axis=1)
    right = w - 1 - np.maximum.accumulate(np.where(valid, w - 1 - np.arange(w)[None, :], -1)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    dl = np.where(left >= 0, disp[rows, np.clip(left, 0, w - 1)], np.inf)
    dr = np.where(right <= w - 1, disp[rows, np.clip(right, 0, w - 1)], np.inf)
    fill = np.minimum(dl, dr)
    out = np.where(valid, disp, np.where(np.isfinite(fill), fill, 0.0))
    return out.astype(np.float32)


@dataclass(frozen=True)
class DisparityPlane:
    """d(u, v) = a (u - uc) + b (v - vc) + c over a patch, with the standard errors of a, b, c."""

    a: float
    b: float
    c: float
    uc: float
    vc: float
    sigma: tuple[float, float, float]
    n_pixels: int


def fit_disparity_plane(left: np.ndarray, right: np.ndarray, u: np.ndarray, v: np.ndarray,
                        init: tuple[float, float, float], iters: int = 15, blur_px: float = 0.8,
                        max_step_px: float = 1.0, fit_b: bool = True) -> DisparityPlane | None:
    """The disparity plane over pixels (u, v) of the left image that best matches the right image.

    A planar patch (a sign plate) has disparity a u + b v + c exactly, so instead of per-pixel matches
    (SGBM's disparities are noisy at the 0.1-0.3 px level, and a far sign's slope is a fraction of a
    pixel) the three parameters are fitted to all the patch's pixels at once: Gauss-Newton on the
    photometric error left(u, v) - (g right(u - d(u, v), v) + o) with a gain g and per-channel offsets o
    for exposure, Huber-weighted so pixels of another surface inside the patch count little. Both images
    are blurred a little, which widens the convergence basin around `init` (a, b, c about the patch's
    centre). Standard errors come from the normal equations with the residuals' spread, inflated for
    the blur's correlation between neighbouring pixels. None when the fit leaves the image or diverges.
    """
    from scipy.ndimage import map_coordinates, spline_filter

    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    if u.size < 8:
        return None
    L, R = (cv2.GaussianBlur(np.atleast_3d(im).astype(np.float32), (0, 0), blur_px).reshape(im.shape[0], im.shape[1], -1)
            for im in (left, right))
    nc = L.shape[2]
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    il = L[vi, ui].astype(np.float64)  # (n, nc)
    uc, vc = float(u.mean()), float(v.mean())
    du, dv = u - uc, v - vc
    # cubic splines of the right image's crop: linear interpolation's error is periodic in the sub-pixel
    # position, which drifts across a slanted patch, and biases the slope by tens of percent
    span = abs(init[0]) * np.ptp(u) + abs(init[1]) * np.ptp(v) + 8
    x0, x1 = int(np.floor(u.min() - init[2] - span)), int(np.ceil(u.max() - init[2] + span))
    y0, y1 = int(v.min()) - 2, int(v.max()) + 3
    if x0 < 0 or x1 > R.shape[1] or y0 < 0 or y1 > R.shape[0]:
        return None
    coeffs = [spline_filter(R[y0:y1, x0:x1, k].astype(np.float64), order=3) for k in range(nc)]

    def sample(x: np.ndarray) -> np.ndarray:
        return np.stack([map_coordinates(ck, [v - y0, x - x0], order=3, prefilter=False, mode="nearest")
                         for ck in coeffs], -1)

    theta = np.array([*init, 1.0, *np.zeros(nc)])  # a, b, c, gain, offsets
    for _ in range(iters):
        x = u - (theta[0] * du + theta[1] * dv + theta[2])
        if x.min() < x0 + 1 or x.max() > x1 - 2:
            return None
        ir = sample(x)
        g = (sample(x + 0.5) - sample(x - 0.5))
        res = il - (theta[3] * ir + theta[4:])
        scale = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-6
        k_huber = 1.5 * scale
        w = np.where(np.abs(res) <= k_huber, 1.0, k_huber / np.maximum(np.abs(res), 1e-9))
        gg = theta[3] * g
        J = np.concatenate([np.stack([gg * du[:, None], gg * dv[:, None], gg, -ir], -1),
                            -np.broadcast_to(np.eye(nc), (len(u), nc, nc))], -1).reshape(-1, 4 + nc)
        wr, r = w.reshape(-1), res.reshape(-1)
        if not fit_b:  # b stays at its start (an upright plane seen by a level camera: b = 0)
            J[:, 1] = 0.0
        H = J.T @ (J * wr[:, None]) + np.diag(np.r_[0.0, 0.0 if fit_b else 1.0, np.zeros(len(theta) - 2)])
        try:
            step = -np.linalg.solve(H, J.T @ (wr * r))
        except np.linalg.LinAlgError:
            return None
        step *= min(1.0, max_step_px / max(abs(step[2]), 1e-12))
        theta = theta + step
        if abs(step[2]) < 1e-4 and abs(step[0]) * np.ptp(u) < 1e-4:
            break
    if not np.all(np.isfinite(theta)) or abs(theta[2] - init[2]) > 3.0:
        return None
    dof = max(wr.sum() - len(theta), 1.0)
    sigma2 = float((wr * r * r).sum() / dof)
    cov = np.linalg.inv(H) * sigma2 * (4 * np.pi * blur_px ** 2 + 1)  # blurred residuals: ~that many pixels per sample
    sig = np.sqrt(np.abs(np.diag(cov)[:3]))
    return DisparityPlane(float(theta[0]), float(theta[1]), float(theta[2]), uc, vc,
                          (float(sig[0]), float(sig[1]), float(sig[2])), int(u.size))


def disparity_to_depth(disp: np.ndarray, calib: StereoCalib) -> np.ndarray:
    """Depth (m) of the left colour camera; 0 where there is no disparity."""
    with np.errstate(divide="ignore"):
        return np.where(disp > 0, calib.fx * calib.baseline / np.maximum(disp, 1e-6), 0.0).astype(np.float32)


def load_depth(path: Path, frame: str, calib: StereoCalib) -> tuple[np.ndarray, np.ndarray]:
    """(depth, valid) of one frame from a stereo_depth artifact."""
    with np.load(path) as z:
        if f"disp_{frame}" not in z:
            raise StageError(f"{path}: no depth for frame {frame}")
        return disparity_to_depth(z[f"disp_{frame}"], calib), z[f"valid_{frame}"]


def stereo_depth(io: StageIO, params: StereoDepthParams) -> None:
    """Dense left-camera disparity for every selected frame (SGBM + LR check + hole filling, or a net)."""
    ds = KittiStereo.open(io.input("stereo"))
    net = None
    if "model" in io.inputs:  # a learned CostVolumeDepthNet checkpoint instead of SGBM
        from stages.signs.depth_net import load_depth_net

        net = load_depth_net(io.input("model"))
    arrays: dict[str, np.ndarray] = {}
    valid_frac = []
    for frame in select_frames(ds, params.frames):
        left, right, calib = ds.image(frame, 2), ds.image(frame, 3), ds.calib(frame)
        if left.shape != right.shape:
            raise StageError(f"frame {frame}: left and right images differ in size")
        if net is not None:
            from stages.signs.depth_net import predict_disparity

            disp = predict_disparity(net, left, right, calib)
            valid = disp > 0
        else:
            disp, valid = sgbm_disparity(left, right, params)
            if params.fill_holes:
                disp = fill_holes(disp, valid)
            else:
                disp = np.where(valid, disp, 0.0).astype(np.float32)
        arrays[f"disp_{frame}"] = disp.astype(np.float32)
        arrays[f"valid_{frame}"] = valid
        valid_frac.append(float(valid.mean()))
        io.rec.set_frame(frame)
        io.rec.camera("/signs/camera", calib.K, (np.eye(3), calib.t2), image=left[..., ::-1],
                      depth=disparity_to_depth(disp, calib))
    np.savez_compressed(io.output("depth", "depth.npz", kind="depth"), **arrays)
    io.metric("n_frames", len(valid_frac))
    io.metric("valid_fraction", float(np.mean(valid_frac)) if valid_frac else 0.0)


STAGE = Stage(name="stereo_depth", fn=stereo_depth, params=StereoDepthParams, inputs=("stereo",), outputs=("depth",),
              optional_inputs=("model",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
