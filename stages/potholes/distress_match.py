"""Match the distresses of two surveys of one route, kind by kind, so a rut deepening is tracked like a pothole.

The frames are aligned already: `pothole_match` found the rigid transform between the two reconstructions
from the potholes' constellation (its table's meta `current_to_previous`), and its pairs are the pairs of
the `pothole` distresses (each names its pothole), so a pothole has one history in both tables. Every other
kind is paired one to one (Hungarian) within its kind: lids with lids, ruts with ruts. A compact distress
matches within `match_radius_m` of its centre; a rut or a depression whose extent changed moves its centre
along itself, so it also matches when each centre lies within `match_radius_m / 2` of the other's outline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from stages.geometry.transform import apply
from stages.potholes.distresses import parse_wkt
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table


@dataclass(frozen=True)
class DistressMatchParams:
    match_radius_m: float = 0.6  # centres closer than this (after alignment) may pair


def outline_distance(xy: np.ndarray, ring: np.ndarray) -> float:
    """Distance from a point to a polygon (0 inside it); inf without a polygon."""
    if len(ring) < 3:
        return float("inf")
    from matplotlib.path import Path as MplPath

    if MplPath(ring).contains_point(xy):
        return 0.0
    a, b = ring, np.roll(ring, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    return float(np.min(np.hypot(*(a + t[:, None] * ab - xy).T)))


def pair_within_kind(prev: list[dict], cur: list[dict], T: np.ndarray, radius: float) -> dict[int, tuple[int, float]]:
    """Current index -> (previous index, centre distance) for one kind, one to one within the gate."""
    if not prev or not cur:
        return {}
    pc = np.array([[r["x"], r["y"], r["z"]] for r in prev], dtype=np.float64)
    cc = apply(T, np.array([[r["x"], r["y"], r["z"]] for r in cur], dtype=np.float64))
    d = np.linalg.norm(cc[:, None, :2] - pc[None, :, :2], axis=2)
    rings_p = [parse_wkt(r.get("outline_wkt") or "") for r in prev]
    rings_c = [parse_wkt(r.get("outline_wkt") or "") for r in cur]
    rings_c = [apply(T, np.column_stack([g, np.full(len(g), r["z"])]))[:, :2] if len(g) else g
               for g, r in zip(rings_c, cur)]
    ok = d < radius
    for i, j in zip(*np.nonzero(~ok & (d < 50 * radius))):  # the outline test only for the ones near enough
        ok[i, j] = max(outline_distance(cc[i, :2], rings_p[j]), outline_distance(pc[j, :2], rings_c[i])) < 0.5 * radius
    rows, cols = linear_sum_assignment(np.where(ok, d, 1e6))
    return {int(i): (int(j), float(d[i, j])) for i, j in zip(rows, cols) if ok[i, j]}


def match_distresses(io: StageIO, params: DistressMatchParams) -> None:
    """Pair the current survey's distresses with the previous survey's, within each kind."""
    if params.match_radius_m <= 0:
        raise StageError(f"distress_match: match_radius_m must be > 0, got {params.match_radius_m}")
    prev_rows, cur_rows = read_rows(io.input("previous")), read_rows(io.input("current"))
    pothole_pairs = read_rows(io.input("matches"))
    T = np.array(table_meta(io.input("matches")).get("current_to_previous", np.eye(4).tolist()), dtype=np.float64)
    by_pothole = {m["pothole_id"]: m["previous_pothole_id"] for m in pothole_pairs
                  if m["pothole_id"] is not None and m["previous_pothole_id"] is not None}
    pairs: dict[int, tuple[int, float | None]] = {}
    prev_of_pothole = {r["pothole_id"]: j for j, r in enumerate(prev_rows) if r["kind"] == "pothole"}
    for i, r in enumerate(cur_rows):
        if r["kind"] == "pothole" and by_pothole.get(r["pothole_id"]) in prev_of_pothole:
            pairs[i] = (prev_of_pothole[by_pothole[r["pothole_id"]]], None)
    for kind in sorted({r["kind"] for r in cur_rows + prev_rows} - {"pothole"}):
        ci = [i for i, r in enumerate(cur_rows) if r["kind"] == kind]
        pj = [j for j, r in enumerate(prev_rows) if r["kind"] == kind]
        found = pair_within_kind([prev_rows[j] for j in pj], [cur_rows[i] for i in ci], T, params.match_radius_m)
        pairs.update({ci[a]: (pj[b], dist) for a, (b, dist) in found.items()})
    moved = apply(T, np.array([[r["x"], r["y"], r["z"]] for r in cur_rows], dtype=np.float64).reshape(-1, 3))
    out = []
    for i, r in enumerate(cur_rows):
        j, dist = pairs.get(i, (None, None))
        if j is not None and dist is None:  # a pothole paired through its pothole: its distance after alignment
            dist = float(np.hypot(*(moved[i, :2] - [prev_rows[j]["x"], prev_rows[j]["y"]])))
        out.append({"distress_id": r["distress_id"], "previous_distress_id": None if j is None else prev_rows[j]["distress_id"],
                    "kind": r["kind"], "status": "new" if j is None else "matched", "distance_m": dist,
                    "depth_change_m": None if j is None else r["depth_m"] - prev_rows[j]["depth_m"],
                    "x_prev_frame": float(moved[i, 0]), "y_prev_frame": float(moved[i, 1])})
    seen = {j for j, _ in pairs.values()}
    out += [{"distress_id": None, "previous_distress_id": r["distress_id"], "kind": r["kind"], "status": "gone",
             "distance_m": None, "depth_change_m": None, "x_prev_frame": r["x"], "y_prev_frame": r["y"]}
            for j, r in enumerate(prev_rows) if j not in seen]
    write_table(io.output("matches", "distress_matches.parquet", kind="distress_matches"), out,
                meta={"current_to_previous": T.tolist()})
    for status in ("matched", "new", "gone"):
        io.metric(f"n_{status}", {k: sum(1 for m in out if m["status"] == status and m["kind"] == k)
                                  for k in sorted({m["kind"] for m in out})})


STAGE = Stage(name="distress_match", fn=match_distresses, params=DistressMatchParams,
              inputs=("previous", "current", "matches"), outputs=("matches",),
              doc="Match distresses between two surveys of a route, within each kind (after pothole_match).")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
