"""Level a road cloud: rotate the dominant (road) plane to z = 0 and the road's long axis to +x.

Tiling along the road and "depth below the plane" both need this frame. The dominant plane comes
from our MSAC on a subsample with a generous threshold (crown, grade and clutter are outliers),
refined to a Tukey M-estimate by graduated non-convexity (from 16 to 2 times the threshold), so the
frame does not flip between the lanes' cross slopes with the seed, the point order or the
coordinates' rounding;
the long axis from the camera path when the optional `cameras` input is given (the metric
cameras.parquet of the survey's scale stage, centres `cx, cy` in the input cloud's frame), else
from the principal axis of the plane's inliers. Only the transform is written; clouds stay in the
input frame so every output can be given back in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.msac import fit_plane, refine_plane, tukey_weights
from stages.geometry.transform import apply
from stages.potholes.road_grid import write_transform
from storage.pointcloud import read_cloud
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows


@dataclass(frozen=True)
class LevelParams:
    max_distance_m: float = 0.05
    sample: int = 200_000
    seed: int = 0
    min_inlier_ratio: float = 0.2


def rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector `normal` to +z (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(normal, z)
    s, c = np.linalg.norm(v), float(normal @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def long_axis_angle(xy: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Heading of the (weighted) principal axis of `xy`, signed to point along the points' original +x."""
    w = np.ones(len(xy)) if weights is None else weights
    centred = xy - (w @ xy) / w.sum()
    _, vecs = np.linalg.eigh((centred * w[:, None]).T @ centred)
    axis = vecs[:, 1]
    if axis[0] < 0 or (abs(axis[0]) < 1e-9 and axis[1] < 0):
        axis = -axis
    return float(np.arctan2(axis[1], axis[0]))


def level_transform(xyz: np.ndarray, params: LevelParams, trajectory: np.ndarray | None = None
                    ) -> tuple[np.ndarray, dict]:
    rng = np.random.default_rng(params.seed)
    sample = xyz if len(xyz) <= params.sample else xyz[rng.choice(len(xyz), params.sample, replace=False)]
    fit = fit_plane(sample, params.max_distance_m, seed=params.seed)
    # converged on the subsample, then on every point: which points the subsample holds (and so
    # 0.1 mm of rounding, which reorders them) must not move the frame
    normal, d = refine_plane(sample, fit.normal, fit.d, 2 * params.max_distance_m, graduated=3)
    if len(sample) < len(xyz):
        # to 1e-7 in the normal (5 um at 50 m) and d: 1e-9 takes 100 more passes over every point for
        # a micrometre
        normal, d = refine_plane(xyz, normal, d, 2 * params.max_distance_m, tol=1e-7)
    inliers = np.abs(xyz @ normal + d) <= params.max_distance_m
    ratio = float(inliers.mean())
    if ratio < params.min_inlier_ratio:
        raise StageError(f"level: no dominant road plane (best plane holds {ratio:.0%} of the points)")
    rot = rotation_to_z(normal)
    inl = xyz[inliers] @ rot.T
    if trajectory is not None and len(trajectory) >= 2:
        traj = np.asarray(trajectory, dtype=np.float64)
        traj = np.column_stack([traj[:, :2], traj[:, 2] if traj.shape[1] > 2 else np.zeros(len(traj))]) @ rot.T
        delta = traj[-1, :2] - traj[0, :2]
        heading = float(np.arctan2(delta[1], delta[0]))
        axis_source = "trajectory"
    else:
        # weighted as the plane was: a hard inlier band would let the points at its edge, which
        # rounding moves in or out, turn the axis
        w = tukey_weights(xyz @ normal + d, 2 * params.max_distance_m)
        heading = long_axis_angle(xyz[w > 0] @ rot[:2].T, w[w > 0])
        axis_source = "cloud"
    c, s = np.cos(-heading), np.sin(-heading)
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r = yaw @ rot
    matrix = np.eye(4)
    matrix[:3, :3] = r
    moved = inl @ yaw.T
    # origin: start of the road at x = 0, its median line at y = 0, the plane at z = 0
    matrix[:3, 3] = [-moved[:, 0].min(), -np.median(moved[:, 1]), -np.median(moved[:, 2])]
    tilt = float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))
    info = {"input_to_level": matrix.tolist(), "plane": [*map(float, normal), d], "inlier_ratio": ratio,
            "tilt_deg": tilt, "heading_deg": float(np.degrees(heading)), "axis_source": axis_source}
    return matrix, info


def level(io: StageIO, params: LevelParams) -> None:
    """Find the road plane and long axis; write the input-to-level transform."""
    cloud = read_cloud(io.input("cloud"))
    if len(cloud) < 3:
        raise StageError(f"level: only {len(cloud)} points")
    cameras = io.inputs.get("cameras")
    traj = None if cameras is None else np.array([[r["cx"], r["cy"]] for r in read_rows(cameras)], dtype=float)
    matrix, info = level_transform(cloud.xyz, params, traj)
    write_transform(io.output("transform", "level.json", kind="transform"), info)
    levelled = apply(matrix, cloud.xyz)
    length = float(np.ptp(levelled[:, 0]))
    io.metric("tilt_deg", info["tilt_deg"])
    io.metric("heading_deg", info["heading_deg"])
    io.metric("inlier_ratio", info["inlier_ratio"])
    io.metric("road_length_m", length)
    if info["tilt_deg"] > 10:
        io.warn(f"level: the cloud's road plane was tilted {info['tilt_deg']:.1f} deg from horizontal; levelled it")


STAGE = Stage(name="level", fn=level, params=LevelParams, inputs=("cloud",), outputs=("transform",),
              optional_inputs=("cameras",),
              doc="Road plane to z=0 and long axis to +x; writes the transform.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
