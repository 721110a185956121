"""A sign inventory: the per-frame 3D boxes of one physical sign fused into one sign, with camera poses.

Poses are a KITTI odometry poses file (one line a frame, in frame order: the 3x4 row-major pose of the
camera in the world, optionally after a timestamp column). Each frame's boxes are put in the world
frame and matched to the signs seen so far (same shape, nearest centre within a gate that grows
with range, at most one box per sign per frame); a box that matches none starts a new sign. A sign's
position is the mean of its views weighted by 1/range^2 (stereo depth error grows with range^2), its
uncertainty the weighted spread of the views (and the standard error of that mean).

Outputs: `signs` (one row per physical sign: world position, size, facing, shape, first and last
frame, number of views, position std) and `views` (which box of which frame is behind each sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.signs.sign_geometry import box_corners
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table


@dataclass(frozen=True)
class SignInventoryParams:
    gate_m: float = 1.5  # a view joins a sign whose centre is within max(gate_m, gate_frac * range) ...
    gate_frac: float = 0.06
    max_gap_frames: int = 5  # ... and that was last seen at most this many frames before
    min_views: int = 1  # signs with fewer views are left out of the table


def read_poses(path: Path) -> np.ndarray:
    """(n, 3, 4) camera-to-world poses of a KITTI poses file (12 or 13 numbers a line)."""
    try:
        vals = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise StageError(f"{path}: not a KITTI poses file ({type(exc).__name__})") from None
    if vals.shape[1] not in (12, 13):
        raise StageError(f"{path}: {vals.shape[1]} numbers a line; a KITTI poses file has 12 (or 13 with a time)")
    return vals[:, -12:].reshape(-1, 3, 4)


def _frame_index(frame: str) -> int:
    try:
        return int(frame)
    except ValueError:
        raise StageError(f"frame {frame!r}: poses are by frame number; frames must be numbers") from None


def fuse(rows: list[dict], poses: np.ndarray, p: SignInventoryParams) -> tuple[list[dict], list[dict]]:
    """Signs and views from per-frame boxes (camera frame: x y z w h t yaw) and camera-to-world poses."""
    tracks: list[dict] = []
    order = sorted(range(len(rows)), key=lambda i: (_frame_index(rows[i]["frame"]), rows[i]["z"]))
    by_frame: dict[int, list[int]] = {}
    for i in order:
        by_frame.setdefault(_frame_index(rows[i]["frame"]), []).append(i)
    world = {}
    for f, idx in sorted(by_frame.items()):
        if f >= len(poses):
            raise StageError(f"frame {rows[idx[0]]['frame']}: no pose (the poses file has {len(poses)} lines)")
        T = poses[f]
        for i in idx:
            r = rows[i]
            world[i] = T[:, :3] @ np.array([r["x"], r["y"], r["z"]]) + T[:, 3]
        pairs = []
        for i in idx:
            rng = float(np.linalg.norm([rows[i]["x"], rows[i]["y"], rows[i]["z"]]))
            gate = max(p.gate_m, p.gate_frac * rng)
            for k, tr in enumerate(tracks):
                if tr["cls"] != rows[i]["cls"] or f - tr["last"] > p.max_gap_frames or tr["last"] == f:
                    continue
                d = float(np.linalg.norm(_mean(tr, world) - world[i]))
                if d < gate:
                    pairs.append((d, i, k))
        used_rows, used_tracks = set(), set()
        for _d, i, k in sorted(pairs):
            if i in used_rows or k in used_tracks:
                continue
            used_rows.add(i)
            used_tracks.add(k)
            tracks[k]["views"].append(i)
            tracks[k]["last"] = f
        for i in idx:
            if i not in used_rows:
                tracks.append({"cls": rows[i]["cls"], "views": [i], "first": f, "last": f})
    signs, views = [], []
    kept = [tr for tr in tracks if len(tr["views"]) >= p.min_views]
    kept.sort(key=lambda tr: (tr["first"], float(_mean(tr, world)[0])))
    for n, tr in enumerate(kept):
        v = tr["views"]
        pts = np.array([world[i] for i in v])
        ranges = np.array([np.linalg.norm([rows[i]["x"], rows[i]["y"], rows[i]["z"]]) for i in v])
        w = 1.0 / np.maximum(ranges, 1.0) ** 2
        mean = (pts * w[:, None]).sum(0) / w.sum()
        std = np.sqrt((w[:, None] * (pts - mean) ** 2).sum(0) / w.sum())
        spread = float(np.sqrt((std ** 2).sum()))
        yaws = np.array([rows[i]["yaw"] + _pose_yaw(poses[_frame_index(rows[i]["frame"])]) for i in v])
        facing = math.atan2(float((w * np.sin(yaws)).sum()), float((w * np.cos(yaws)).sum()))
        sid = f"sign{n:04d}"
        signs.append({"sign_id": sid, "cls": tr["cls"], "x": float(mean[0]), "y": float(mean[1]), "z": float(mean[2]),
                      "w": float(np.median([rows[i]["w"] for i in v])), "h": float(np.median([rows[i]["h"] for i in v])),
                      "t": float(np.median([rows[i]["t"] for i in v])), "yaw": facing,
                      "first_frame": rows[v[0]]["frame"], "last_frame": rows[v[-1]]["frame"], "n_views": len(v),
                      "std_x": float(std[0]), "std_y": float(std[1]), "std_z": float(std[2]), "pos_std_m": spread,
                      "pos_sem_m": spread / math.sqrt(len(v)), "range_min_m": float(ranges.min()),
                      "range_max_m": float(ranges.max()),
                      "pos_std_pct_range": float(100 * spread / np.average(ranges, weights=w)),
                      "score": float(np.mean([rows[i].get("score", 1.0) for i in v]))})
        for i in v:
            views.append({"sign_id": sid, "frame": rows[i]["frame"], "box_sign_id": str(rows[i]["sign_id"]),
                          "u1": rows[i]["u1"], "v1": rows[i]["v1"], "u2": rows[i]["u2"], "v2": rows[i]["v2"],
                          "range_m": float(np.linalg.norm([rows[i]["x"], rows[i]["y"], rows[i]["z"]])),
                          "wx": float(world[i][0]), "wy": float(world[i][1]), "wz": float(world[i][2])})
    return signs, views


def _mean(track: dict, world: dict) -> np.ndarray:
    return np.mean([world[i] for i in track["views"]], axis=0)


def _pose_yaw(T: np.ndarray) -> float:
    """The pose's rotation about the vertical (camera y) axis."""
    return math.atan2(float(T[0, 2]), float(T[0, 0]))


def sign_inventory(io: StageIO, params: SignInventoryParams) -> None:
    rows = read_rows(io.input("boxes"))
    poses = read_poses(io.input("poses"))
    signs, views = fuse(rows, poses, params)
    write_table(io.output("signs", "signs.parquet", kind="signs"), signs)
    write_table(io.output("views", "sign_views.parquet", kind="table"), views)
    if signs:
        boxes = np.array([[s[k] for k in ("x", "y", "z", "w", "h", "t", "yaw")] for s in signs])
        corners = box_corners(boxes)
        quats = np.stack([np.zeros(len(boxes)), np.sin(boxes[:, 6] / 2), np.zeros(len(boxes)), np.cos(boxes[:, 6] / 2)], 1)
        io.rec.boxes3d("/signs/inventory", corners.mean(1), boxes[:, 3:6] / 2, quaternions_xyzw=quats,
                       labels=[f"{s['sign_id']} {s['cls']} ({s['n_views']} views)" for s in signs])
    io.metric("n_signs", len(signs))
    io.metric("n_signs_3_views", sum(s["n_views"] >= 3 for s in signs))


STAGE = Stage(name="sign_inventory", fn=sign_inventory, params=SignInventoryParams, inputs=("boxes", "poses"),
              outputs=("signs", "views"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
