"""First 3D box of each sign: its depth from the masked pixels only, and the tight 2D box lifted to it.

Depth is the interquartile mean of the measured depths inside the mask (dropping the lower and
upper quartiles holds off background bleeding through the edges and the pole);
the box corners go to 3D by x = (u - cx) z / fx, y = (v - cy) z / fy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.signs.sign_geometry import box_columns, box_from_2d
from stages.signs.sign_mask import load_masks
from stages.signs.stereo_depth import load_depth
from storage.kitti import KittiStereo
from storage.stage import Stage, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table


@dataclass(frozen=True)
class SignProjectParams:
    thickness_m: float = 0.02
    min_pixels: int = 5  # fewer measured pixels than this -> use hole-filled depth inside the mask
    max_depth_m: float = 120.0


def interquartile_mean(values: np.ndarray) -> tuple[float, float]:
    """Mean of the values between the first and third quartiles, and the interquartile range.

    With two values both lie outside the interpolated quartiles; their median stands in (it was NaN,
    and one such sign in a training set turned every RLN weight into NaN).
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    q1, q3 = np.percentile(v, [25, 75])
    mid = v[(v >= q1) & (v <= q3)]
    return float(mid.mean() if mid.size else np.median(v)), float(q3 - q1)


def mask_depths(depth: np.ndarray, valid: np.ndarray, mask: np.ndarray, origin: tuple[int, int],
                min_pixels: int, max_depth: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Depths and pixel (u, v) of the mask's measured pixels, or of all its pixels if too few were measured."""
    x0, y0 = origin
    ys, xs = np.nonzero(mask)
    u, v = xs + x0, ys + y0
    z = depth[v, u]
    ok = valid[v, u] & (z > 0) & (z < max_depth)
    measured = ok.sum() >= min_pixels
    if not measured:
        ok = (z > 0) & (z < max_depth)
    return z[ok], np.stack([u[ok], v[ok]], -1), bool(measured)


def sign_project(io: StageIO, params: SignProjectParams) -> None:
    """Initial 3D boxes (sign_boxes_init.parquet) from masks and depth."""
    ds = KittiStereo.open(io.input("stereo"))
    table, masks = load_masks(io.input("masks"))
    rows, skipped, unmeasured = [], 0, 0
    depth_cache: dict[str, tuple] = {}
    counters: dict[str, int] = {}
    for i, frame in enumerate(table["frame"]):
        frame = str(frame)
        calib = ds.calib(frame)
        if frame not in depth_cache:
            depth_cache = {frame: load_depth(io.input("depth"), frame, calib)}
        depth, valid = depth_cache[frame]
        z, _, measured = mask_depths(depth, valid, *masks[i], params.min_pixels, params.max_depth_m)
        if not z.size:
            skipped += 1
            continue
        unmeasured += not measured
        z_iqm, spread = interquartile_mean(z)
        box = box_from_2d(calib, table["box"][i], z_iqm, params.thickness_m)
        k = counters.get(frame, 0)
        counters[frame] = k + 1
        u1, v1, u2, v2 = table["box"][i]
        du1, dv1, du2, dv2 = table["det_box"][i]
        rows.append({"frame": frame, "sign_id": str(k), "det_index": i, "cls": str(table["cls"][i]),
                     "score": float(table["score"][i]), "u1": u1, "v1": v1, "u2": u2, "v2": v2,
                     "det_u1": du1, "det_v1": dv1, "det_u2": du2, "det_v2": dv2,
                     "depth_m": z_iqm, "depth_spread_m": spread, "n_depth_px": int(z.size),
                     "depth_measured": measured,
                     **{k2: float(v[0]) for k2, v in box_columns("init_", box[None], calib.P2).items()}})
    write_table(io.output("boxes", "sign_boxes_init.parquet", kind="table"), rows)
    io.metric("n_boxes", len(rows))
    io.metric("n_without_depth", skipped)
    if skipped:
        io.warn(f"{skipped} sign(s) had no usable depth inside their mask and were dropped")
    if unmeasured:
        io.warn(f"{unmeasured} sign(s) used hole-filled depth (too few measured pixels)")


STAGE = Stage(name="sign_project", fn=sign_project, params=SignProjectParams,
              inputs=("stereo", "depth", "masks"), outputs=("boxes",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
