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
from storage.stage import Stage, StageError, StageIO, stage_main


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
        from stages.depth_net import load_depth_net

        net = load_depth_net(io.input("model"))
    arrays: dict[str, np.ndarray] = {}
    valid_frac = []
    for frame in select_frames(ds, params.frames):
        left, right, calib = ds.image(frame, 2), ds.image(frame, 3), ds.calib(frame)
        if left.shape != right.shape:
            raise StageError(f"frame {frame}: left and right images differ in size")
        if net is not None:
            from stages.depth_net import predict_disparity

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
        io.rec.depth(f"/signs/{frame}/depth", disparity_to_depth(disp, calib), meter=1.0)
    np.savez_compressed(io.output("depth", "depth.npz", kind="depth"), **arrays)
    io.metric("n_frames", len(valid_frac))
    io.metric("valid_fraction", float(np.mean(valid_frac)) if valid_frac else 0.0)


STAGE = Stage(name="stereo_depth", fn=stereo_depth, params=StereoDepthParams, inputs=("stereo",), outputs=("depth",),
              optional_inputs=("model",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
