"""Match the potholes of two surveys of one route, so growth can be tracked across months.

Two drives are reconstructed in unrelated frames (monocular SfM has its own origin, heading and,
before scaling, its own scale), so positions cannot be compared directly. The potholes themselves
are the landmarks: their constellation is rigid between surveys except for the few that were
repaired or are new. We find the rigid transform from triplets whose pairwise distances agree
(a RANSAC over geometrically consistent correspondences), refine it on all inliers, and then
assign matches one-to-one (Hungarian) within a gate.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.optimize import linear_sum_assignment

from stages.geometry.transform import apply
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table


@dataclass(frozen=True)
class MatchParams:
    align: str = "auto"  # auto: find the rigid transform between frames | none: frames are shared (e.g. GNSS)
    distance_tolerance_m: float = 0.35  # pairwise-distance agreement for a correspondence
    match_radius_m: float = 0.6  # gate for a final match after alignment
    min_inliers: int = 3
    max_landmarks: int = 25  # deepest potholes used to find the transform


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 rigid transform T minimising |T(src) - dst| (no scale)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def _inliers(T: np.ndarray, cur: np.ndarray, prev: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    moved = apply(T, cur)
    d = np.linalg.norm(moved[:, None, :] - prev[None, :, :], axis=2)
    j = d.argmin(axis=1)
    ok = d[np.arange(len(cur)), j] < radius
    return np.flatnonzero(ok), j[ok]


def find_alignment(cur: np.ndarray, prev: np.ndarray, params: MatchParams) -> tuple[np.ndarray, int]:
    """Rigid transform taking current-survey coordinates into the previous survey's frame."""
    tol = params.distance_tolerance_m
    dc = np.linalg.norm(cur[:, None] - cur[None], axis=2)
    dp = np.linalg.norm(prev[:, None] - prev[None], axis=2)
    best_T, best_n, best_err = np.eye(4), 0, np.inf
    pairs_c = list(combinations(range(len(cur)), 2))
    pairs_p = [(i, j) for i, j in combinations(range(len(prev)), 2)] + [(j, i) for i, j in combinations(range(len(prev)), 2)]
    pp = np.array(pairs_p)
    for a, b in pairs_c:
        if dc[a, b] < 2 * tol:  # too short a baseline to fix a rotation
            continue
        cand = pp[np.abs(dp[pp[:, 0], pp[:, 1]] - dc[a, b]) < tol]
        for i, j in cand:
            # third correspondences consistent with both ends of the pair
            thirds_c = [c for c in range(len(cur)) if c not in (a, b)]
            thirds_p = [k for k in range(len(prev)) if k not in (i, j)]
            if not thirds_c or not thirds_p:
                continue
            tc, tp = np.array(thirds_c), np.array(thirds_p)
            ok = (np.abs(dc[a, tc][:, None] - dp[i, tp][None]) < tol) & (np.abs(dc[b, tc][:, None] - dp[j, tp][None]) < tol)
            for ci, pi in zip(*np.nonzero(ok)):
                src = cur[[a, b, tc[ci]]]
                if np.linalg.matrix_rank(src - src.mean(axis=0), tol=0.05) < 2:
                    continue
                T = kabsch(src, prev[[i, j, tp[pi]]])
                inl_c, inl_p = _inliers(T, cur, prev, params.match_radius_m)
                if len(inl_c) < max(3, best_n):
                    continue
                T = kabsch(cur[inl_c], prev[inl_p])
                inl_c, inl_p = _inliers(T, cur, prev, params.match_radius_m)
                if len(inl_c) < 3:
                    continue
                err = float(np.linalg.norm(apply(T, cur[inl_c]) - prev[inl_p], axis=1).mean())
                if len(inl_c) > best_n or (len(inl_c) == best_n and err < best_err):
                    best_T, best_n, best_err = T, len(inl_c), err
                if best_n == min(len(cur), len(prev)) and best_err < tol / 4:
                    return best_T, best_n  # every landmark explained: nothing better to find
    return best_T, best_n


def match_potholes(io: StageIO, params: MatchParams) -> None:
    """Align the current survey to the previous one and pair their potholes one to one."""
    if params.align not in ("auto", "none"):
        raise StageError(f"align must be auto or none, got {params.align!r}")
    prev_rows = read_rows(io.input("previous"))
    cur_rows = read_rows(io.input("current"))
    prev = np.array([[r["x"], r["y"], r["z"]] for r in prev_rows], dtype=np.float64).reshape(-1, 3)
    cur = np.array([[r["x"], r["y"], r["z"]] for r in cur_rows], dtype=np.float64).reshape(-1, 3)
    T, n_inliers = np.eye(4), 0
    if params.align == "auto" and min(len(prev), len(cur)) > 0:
        if min(len(prev), len(cur)) < params.min_inliers:
            raise StageError(f"cannot align surveys with {len(prev)} and {len(cur)} potholes; "
                             f"need {params.min_inliers} in each (or align=none for shared frames)")
        key = [r.get("max_depth_m") or 0.0 for r in cur_rows]
        keep_c = np.argsort(key)[::-1][: params.max_landmarks]
        keep_p = np.argsort([r.get("max_depth_m") or 0.0 for r in prev_rows])[::-1][: params.max_landmarks]
        T, n_inliers = find_alignment(cur[keep_c], prev[keep_p], params)
        if n_inliers < params.min_inliers:
            raise StageError(f"no consistent alignment between the surveys ({n_inliers} landmark matches, "
                             f"need {params.min_inliers})")
    moved = apply(T, cur) if len(cur) else cur
    pairs: dict[int, tuple[int, float]] = {}
    if len(cur) and len(prev):
        d = np.linalg.norm(moved[:, None] - prev[None], axis=2)
        # gated cost: beyond the radius every pairing costs the same, so outliers cannot displace matches
        rows, cols = linear_sum_assignment(np.where(d < params.match_radius_m, d, 1e6))
        pairs = {int(r): (int(c), float(d[r, c])) for r, c in zip(rows, cols) if d[r, c] < params.match_radius_m}
    out = []
    for i, row in enumerate(cur_rows):
        j, dist = pairs.get(i, (None, None))
        out.append({"pothole_id": row["pothole_id"], "previous_pothole_id": None if j is None else prev_rows[j]["pothole_id"],
                    "status": "matched" if j is not None else "new", "distance_m": dist,
                    "x_prev_frame": float(moved[i, 0]), "y_prev_frame": float(moved[i, 1]),
                    "z_prev_frame": float(moved[i, 2])})
    matched_prev = {j for j, _ in pairs.values()}
    for j, row in enumerate(prev_rows):
        if j not in matched_prev:
            out.append({"pothole_id": None, "previous_pothole_id": row["pothole_id"], "status": "gone",
                        "distance_m": None, "x_prev_frame": float(prev[j, 0]), "y_prev_frame": float(prev[j, 1]),
                        "z_prev_frame": float(prev[j, 2])})
    write_table(io.output("matches", "matches.parquet", kind="pothole_matches"), out,
                meta={"current_to_previous": T.tolist()})
    counts = {s: sum(1 for r in out if r["status"] == s) for s in ("matched", "new", "gone")}
    for status, n in counts.items():
        io.metric(f"n_{status}", n)
    io.metric("n_landmark_inliers", n_inliers)
    io.metric("current_to_previous", T.round(6).tolist())
    if len(cur):
        io.rec.points("tracks/current_in_previous_frame", moved, labels=[r["pothole_id"] for r in cur_rows])


STAGE = Stage(name="pothole_match", fn=match_potholes, params=MatchParams, inputs=("previous", "current"),
              outputs=("matches",), doc="Match potholes between two surveys of a route.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
