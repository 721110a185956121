"""A sign inventory: the per-frame 3D boxes of one physical sign fused into one sign, with camera poses.

Poses are a KITTI odometry poses file (one line a frame, in frame order: the 3x4 row-major pose of the
camera in the world, optionally after a timestamp column). A box is a measurement of its sign's centre
with very unequal errors: its bearing (where the box sits in the image) is good to a pixel or so, its
stereo depth is good to sigma_d * z^2 / (f * B) (0.5 px of disparity is 10 m at 88 m on KITTI). So each
sign's world position is the point that best explains all its views' bearings and depths, each
residual divided by its own uncertainty (a robust least-squares fit; driving past a sign gives the
bearings tens of pixels of parallax, far more than the stereo baseline's few), and its covariance is
that fit's. Frames are associated in order: a box joins the sign whose predicted measurement it is
within a chi-square gate of (covariance of the sign propagated into the view plus the view's own; a
box of another shape class must sit well inside it), one box per sign per frame (Hungarian on the
gated distances); a box that joins none starts a sign. Fragments (a sign lost for longer than the gap,
or first seen at a range too far to gate well) are merged afterwards when their fits agree within
the same gate and they never share a frame.

With `crs` (a projected CRS, e.g. EPSG:32632) the poses' world frame is that CRS's east, north and up
(GNSS/INS poses) and every sign gets its WGS 84 lat/lon; else (KITTI's camera frame of the first
frame, y down) lat/lon are NULL.

Outputs: `signs` (one row per physical sign: world position and its 1-sigma uncertainty, size, facing,
shape, first and last frame, number of views, how far the views' own positions scatter) and `views`
(which box of which frame is behind each sign, its world position and residual).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from scipy.optimize import least_squares, linear_sum_assignment

from stages.signs.sign_geometry import box_corners
from storage.kitti import KittiStereo
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table

_TEXT = ("sign_id", "cls", "category", "first_frame", "last_frame", "frame", "box_sign_id")
SIGN_COLUMNS = ("sign_id", "cls", "category", "x", "y", "z", "lat", "lon", "width_m", "height_m", "thickness_m",
                "facing_deg", "yaw", "first_frame", "last_frame", "n_views", "position_std_m", "std_x", "std_y",
                "std_z", "position_std_pct_range", "view_spread_m", "view_spread_pct_range", "reproj_rms_px",
                "range_min_m", "range_max_m", "score")
VIEW_COLUMNS = ("sign_id", "frame", "box_sign_id", "cls", "u1", "v1", "u2", "v2", "score", "range_m", "wx", "wy", "wz",
                "deviation_m", "reproj_px", "depth_sigma_m")


def schema(columns: tuple[str, ...]) -> pa.Schema:
    """Typed columns, so an empty inventory (or one whose lat/lon are all NULL) has its table's types."""
    return pa.schema([(c, pa.string() if c in _TEXT else pa.int64() if c == "n_views" else pa.float64())
                      for c in columns])


@dataclass(frozen=True)
class SignInventoryParams:
    bearing_px: float = 1.5  # 1-sigma error of a box's centre in the image (px) ...
    bearing_frac: float = 0.08  # ... plus this fraction of the box's side (masks and boxes miss edges)
    disparity_px: float = 0.5  # 1-sigma stereo disparity error (depth sigma = disparity_px * z^2 / (f * B))
    gate_chi2: float = 13.8  # a view joins a sign whose predicted bearing it is within this (chi2, 2 dof, 99.9 %)
    other_class_factor: float = 0.25  # a box of another shape class must be within this fraction of the gate
    size_ratio: float = 1.5  # ... and whose predicted size (px) it is within this factor of
    max_gap_frames: int = 10  # a sign not seen for this many frames takes no new box (fragments merge later)
    min_views: int = 1  # signs with fewer views are left out of the table
    crs: str = ""  # the poses' world frame is this projected CRS (x east, y north, z up): signs get lat/lon


def read_poses(path) -> np.ndarray:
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


@dataclass
class _View:
    """One box as a measurement: bearing (fx*x/z, fy*y/z) and disparity f*B/z, their sigmas, and its pose."""

    row: int
    frame: int
    cls: str
    meas: np.ndarray  # (3,) u, v (px from the principal point), disparity (px)
    sigma: np.ndarray  # (3,) px
    R: np.ndarray  # camera-to-world rotation
    t: np.ndarray  # camera centre in the world
    f: tuple[float, float, float]  # fx, fy, fx * baseline
    side: float  # the box's geometric mean side (px)

    def world(self) -> np.ndarray:
        """The view's own (stereo) position of the sign in the world."""
        u, v, d = self.meas
        z = self.f[2] / d
        return self.R @ np.array([u * z / self.f[0], v * z / self.f[1], z]) + self.t

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measurement a sign at world X would give, and its Jacobian with respect to X."""
        c = self.R.T @ (X - self.t)
        z = max(float(c[2]), 1e-3)
        fx, fy, fb = self.f
        h = np.array([fx * c[0] / z, fy * c[1] / z, fb / z])
        dh = np.array([[fx / z, 0, -fx * c[0] / z ** 2], [0, fy / z, -fy * c[1] / z ** 2], [0, 0, -fb / z ** 2]])
        return h, dh @ self.R.T


def make_views(rows: list[dict], poses: np.ndarray, calib, p: SignInventoryParams) -> list[_View]:
    """Measurements of the boxes; `calib(frame)` gives the frame's StereoCalib."""
    views = []
    for i, r in enumerate(rows):
        f = _frame_index(r["frame"])
        if not 0 <= f < len(poses):
            raise StageError(f"frame {r['frame']}: no pose (the poses file has {len(poses)} lines)")
        c = calib(r["frame"])
        z = float(r["z"])
        if not z > 0:
            raise StageError(f"frame {r['frame']}: box {r.get('sign_id')} has depth {z}; boxes must be in front")
        side = np.array([r["u2"] - r["u1"], r["v2"] - r["v1"]], dtype=np.float64)
        sig_uv = np.hypot(p.bearing_px, p.bearing_frac * side)
        fb = c.fx * abs(c.baseline)
        views.append(_View(i, f, str(r["cls"]), np.array([c.fx * r["x"] / z, c.fy * r["y"] / z, fb / z]),
                           np.array([*sig_uv, p.disparity_px]), poses[f][:, :3], poses[f][:, 3], (c.fx, c.fy, fb),
                           float(np.sqrt(max(side[0] * side[1], 1.0)))))
    return views


def fit(views: list[_View], start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World position explaining the views' measurements (robust least squares) and its covariance."""
    own = np.array([v.world() for v in views])
    w = np.array([v.meas[2] ** 4 for v in views])  # 1 / depth variance
    # the robust cost has a minimum near each consistent subset of views: start from the weighted mean, the
    # previous fit and each view's own position, keep the lowest
    starts = [(own * w[:, None]).sum(0) / w.sum(), *([] if start is None else [start]), *own]

    def residuals(X):
        return np.concatenate([(v.predict(X)[0] - v.meas) / v.sigma for v in views])

    def jac(X):
        return np.concatenate([v.predict(X)[1] / v.sigma[:, None] for v in views])

    sol = min((least_squares(residuals, x0, jac=jac, loss="cauchy", f_scale=1.5, x_scale="jac", method="trf")
               for x0 in starts), key=lambda s: s.cost)
    J = jac(sol.x)
    dof = J.shape[0] - 3
    # where the views scatter more than their sigmas say, the position is that much less certain
    inflate = max(1.0, float(residuals(sol.x) @ residuals(sol.x)) / dof) if dof > 0 else 1.0
    return sol.x, inflate * np.linalg.pinv(J.T @ J)


def _gate(track: dict, view: _View) -> tuple[float, float]:
    """Squared Mahalanobis distances of a view's bearing (2 dof) and disparity (1 dof) from the sign's
    predicted ones (the sign's covariance propagated into the view, plus the view's own)."""
    h, H = view.predict(track["X"])
    S = H @ track["P"] @ H.T + np.diag(view.sigma ** 2)
    r = view.meas - h
    return float(r[:2] @ np.linalg.solve(S[:2, :2], r[:2])), float(r[2] ** 2 / S[2, 2])


def _size_ratio(views: list[_View], X: np.ndarray, view: _View) -> float:
    """How many times larger (or smaller) the view's box is than a sign at X of the views' angular size
    times range would look: stereo-free, so a box with a bad depth still matches by size."""
    size_m = np.median([v.side * float((v.R.T @ (X - v.t))[2]) / v.f[0] for v in views])
    pred = size_m * view.f[0] / max(float((view.R.T @ (X - view.t))[2]), 1e-3)
    return float(np.exp(abs(np.log(view.side / pred))))


def _allowed(track: dict, view: _View, p: SignInventoryParams) -> float | None:
    """The cost of adding the view to the sign (None: outside the gate). The bearing and the box's size
    decide; a disparity far off (the background's, through a thin plate) costs but does not veto, since
    the robust fit will set it aside."""
    bearing, disparity = _gate(track, view)
    limit = p.gate_chi2 * (1.0 if view.cls == _majority(track) else p.other_class_factor)
    if bearing >= limit or _size_ratio(track["views"], track["X"], view) > p.size_ratio:
        return None
    return bearing + min(disparity, p.gate_chi2)


def _majority(track: dict) -> str:
    return Counter(v.cls for v in track["views"]).most_common(1)[0][0]


def _refit(track: dict) -> dict:
    track["X"], track["P"] = fit(track["views"], track.get("X"))
    return track


def associate(views: list[_View], p: SignInventoryParams) -> list[dict]:
    """Tracks (views, X, P) from views in frame order, fragments merged."""
    tracks: list[dict] = []
    by_frame: dict[int, list[_View]] = {}
    for v in views:
        by_frame.setdefault(v.frame, []).append(v)
    for f in sorted(by_frame):
        fresh = by_frame[f]
        live = [k for k, tr in enumerate(tracks) if f - tr["views"][-1].frame <= p.max_gap_frames]
        pairs = {}
        if live:
            cost = np.full((len(fresh), len(live)), 1e9)
            for a, v in enumerate(fresh):
                for b, k in enumerate(live):
                    c = _allowed(tracks[k], v, p)
                    cost[a, b] = 1e9 if c is None else c
            for a, b in zip(*linear_sum_assignment(cost)):
                if cost[a, b] < 1e9:
                    pairs[a] = live[b]
        for a, v in enumerate(fresh):
            if a in pairs:
                tracks[pairs[a]]["views"].append(v)
                _refit(tracks[pairs[a]])
            else:
                tracks.append(_refit({"views": [v]}))
    return merge_fragments(tracks, p)


def _fits_together(track: dict, p: SignInventoryParams) -> bool:
    """Every view's bearing and size agree with the fitted sign, and most views' disparities do."""
    X, vs = track["X"], track["views"]
    res = np.array([(v.predict(X)[0] - v.meas) / v.sigma for v in vs])
    return bool(((res[:, :2] ** 2).sum(1) < p.gate_chi2).all() and (res[:, 2] ** 2 < p.gate_chi2).mean() >= 0.5
                and all(_size_ratio(vs, X, v) <= p.size_ratio for v in vs))


def merge_fragments(tracks: list[dict], p: SignInventoryParams) -> list[dict]:
    """Merge pairs of tracks that never share a frame and that one sign explains (`_fits_together`), the
    pair whose positions are closest (in their uncertainties) first."""
    rejected: set[tuple[int, int]] = set()
    while True:
        cands = []
        for i in range(len(tracks)):
            for j in range(i + 1, len(tracks)):
                a, b = tracks[i], tracks[j]
                if (id(a), id(b)) in rejected or {v.frame for v in a["views"]} & {v.frame for v in b["views"]}:
                    continue
                if _majority(a) != _majority(b) and min(len(a["views"]), len(b["views"])) > 1:
                    continue  # two established signs of different shapes
                d = a["X"] - b["X"]
                cands.append((float(d @ np.linalg.solve(a["P"] + b["P"], d)), i, j))
        for _, i, j in sorted(cands):
            a, b = tracks[i], tracks[j]
            big = a if len(a["views"]) >= len(b["views"]) else b
            merged = _refit({"views": sorted(a["views"] + b["views"], key=lambda v: v.frame), "X": big["X"]})
            if _fits_together(merged, p):
                tracks = [t for k, t in enumerate(tracks) if k not in (i, j)] + [merged]
                break
            rejected.add((id(a), id(b)))
        else:
            return tracks


def fuse(rows: list[dict], poses: np.ndarray, calib, p: SignInventoryParams) -> tuple[list[dict], list[dict]]:
    """Signs and views from per-frame boxes (camera frame: x y z w h t yaw, pixels u1 v1 u2 v2),
    camera-to-world poses and `calib(frame)` -> StereoCalib."""
    tracks = associate(make_views(rows, poses, calib, p), p)
    kept = [tr for tr in tracks if len(tr["views"]) >= p.min_views]
    kept.sort(key=lambda tr: (tr["views"][0].frame, float(tr["X"][0])))
    up = np.array([0.0, 0.0, 1.0]) if p.crs else np.array([0.0, -1.0, 0.0])
    signs, out_views = [], []
    for n, tr in enumerate(kept):
        vs, X, P = tr["views"], tr["X"], tr["P"]
        rs = [rows[v.row] for v in vs]
        own = np.array([v.world() for v in vs])
        ranges = np.array([np.linalg.norm(v.R.T @ (X - v.t)) for v in vs])
        dev = np.linalg.norm(own - X, axis=1)
        reproj = np.array([np.linalg.norm(v.predict(X)[0][:2] - v.meas[:2]) for v in vs])
        facing = _facing(rs, vs, up)
        std = np.sqrt(np.clip(np.diag(P), 0, None))
        pos_std = float(np.sqrt(std @ std))
        sid = f"sign{n:04d}"
        cats = [r.get("category") for r in rs if r.get("category")]
        signs.append({
            "sign_id": sid, "cls": _majority(tr), "category": Counter(cats).most_common(1)[0][0] if cats else None,
            "x": float(X[0]), "y": float(X[1]), "z": float(X[2]), "lat": None, "lon": None,
            "width_m": float(np.median([r["w"] for r in rs])), "height_m": float(np.median([r["h"] for r in rs])),
            "thickness_m": float(np.median([r["t"] for r in rs])),
            "facing_deg": float(np.degrees(math.atan2(facing[0], facing[2] if not p.crs else facing[1])) % 360),
            "yaw": _yaw(facing, p),
            "first_frame": rs[0]["frame"], "last_frame": rs[-1]["frame"], "n_views": len(vs),
            "position_std_m": pos_std, "std_x": float(std[0]), "std_y": float(std[1]), "std_z": float(std[2]),
            "position_std_pct_range": float(100 * pos_std / np.median(ranges)),
            "view_spread_m": float(np.sqrt(np.mean(dev ** 2))),
            "view_spread_pct_range": float(100 * np.sqrt(np.mean((dev / ranges) ** 2))),
            "reproj_rms_px": float(np.sqrt(np.mean(reproj ** 2))),
            "range_min_m": float(ranges.min()), "range_max_m": float(ranges.max()),
            "score": float(np.mean([r.get("score", 1.0) for r in rs]))})
        for v, r, d, e, rng in zip(vs, rs, dev, reproj, ranges):
            wx, wy, wz = v.world()
            out_views.append({"sign_id": sid, "frame": r["frame"], "box_sign_id": str(r["sign_id"]), "cls": r["cls"],
                              "u1": r["u1"], "v1": r["v1"], "u2": r["u2"], "v2": r["v2"], "score": r.get("score", 1.0),
                              "range_m": float(rng), "wx": float(wx), "wy": float(wy), "wz": float(wz),
                              "deviation_m": float(d), "reproj_px": float(e), "depth_sigma_m": float(v.sigma[2] * rng ** 2 / v.f[2])})
    if p.crs and signs:
        from stages.geometry.geo import lonlat

        lon, lat = lonlat(p.crs, [s["x"] for s in signs], [s["y"] for s in signs])
        for s, a, b in zip(signs, lat, lon):
            s["lat"], s["lon"] = float(a), float(b)
    return signs, out_views


def _facing(rs: list[dict], vs: list[_View], up: np.ndarray) -> np.ndarray:
    """The direction the plate faces (towards its viewers) in the world, horizontal, unit: the views'
    facings (KITTI yaw about camera y) averaged with weights 1 / yaw sigma^2 (sigma 10 deg when unknown)."""
    acc = np.zeros(3)
    for r, v in zip(rs, vs):
        yaw = float(r["yaw"])
        sigma = float(r.get("yaw_sigma_deg") or float("nan"))
        w = 1.0 / max(sigma if math.isfinite(sigma) else 10.0, 1.0) ** 2
        acc += w * (v.R @ -np.array([math.sin(yaw), 0.0, math.cos(yaw)]))
    acc -= (acc @ up) * up
    n = np.linalg.norm(acc)
    return acc / n if n > 0 else -vs[0].R[:, 2]


def _yaw(facing: np.ndarray, p: SignInventoryParams) -> float:
    """KITTI yaw (about the world's y axis) of a plate facing `facing`; NaN in an east-north-up world."""
    return float("nan") if p.crs else math.atan2(-facing[0], -facing[2])


def sign_inventory(io: StageIO, params: SignInventoryParams) -> None:
    rows = read_rows(io.input("boxes"))
    poses = read_poses(io.input("poses"))
    ds = KittiStereo.open(io.input("stereo"))
    signs, views = fuse(rows, poses, ds.calib, params)
    write_table(io.output("signs", "signs.parquet", kind="signs"), signs, meta={"crs": params.crs} if params.crs else None,
                schema=schema(SIGN_COLUMNS))
    write_table(io.output("views", "sign_views.parquet", kind="sign_views"), views, schema=schema(VIEW_COLUMNS))
    if signs and not params.crs:
        boxes = np.array([[s[k] for k in ("x", "y", "z", "width_m", "height_m", "thickness_m", "yaw")] for s in signs])
        corners = box_corners(boxes)
        quats = np.stack([np.zeros(len(boxes)), np.sin(boxes[:, 6] / 2), np.zeros(len(boxes)), np.cos(boxes[:, 6] / 2)], 1)
        io.rec.boxes3d("/signs/inventory", corners.mean(1), boxes[:, 3:6] / 2, quaternions_xyzw=quats,
                       labels=[f"{s['sign_id']} {s['cls']} ({s['n_views']} views)" for s in signs])
    if views:
        io.rec.points("/signs/inventory_views", np.array([[v["wx"], v["wy"], v["wz"]] for v in views]),
                      labels=[f"{v['sign_id']} {v['frame']}" for v in views])
    io.metric("n_signs", len(signs))
    io.metric("n_signs_3_views", sum(s["n_views"] >= 3 for s in signs))


STAGE = Stage(name="sign_inventory", fn=sign_inventory, params=SignInventoryParams,
              inputs=("boxes", "poses", "stereo"), outputs=("signs", "views"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
