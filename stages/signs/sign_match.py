"""Match a repeat survey's sign inventory to the previous one of its route: kept, moved, missing, new.

Both inventories must be in one world frame (poses from GNSS in a projected CRS, or one map's poses for
both drives). Signs pair one to one (Hungarian) within `match_radius_m`, the cost their distance, a
sign of another shape class costing `other_class_m` more (detectors confuse shapes, so another shape
may still pair, but only where nothing of its own shape is as near). Distance, not distance over
uncertainty: a far-seen sign whose depth is loose must not take the place of a near one. A pair is `moved` when the sign's
displacement exceeds `moved_sigmas` times its combined 1-sigma uncertainty along that displacement
and at least `moved_min_m`, else `kept`; an unpaired current sign is `new`, an unpaired previous one
`missing`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table


@dataclass(frozen=True)
class SignMatchParams:
    match_radius_m: float = 5.0  # a sign further away than this is another sign (the old one missing)
    moved_sigmas: float = 3.0  # moved: displacement beyond this many combined sigmas ...
    moved_min_m: float = 0.3  # ... and beyond this (plates are re-hung by a few cm)
    other_class_m: float = 3.0  # added cost (metres) of pairing signs of different shapes
    min_views: int = 1  # signs seen in fewer frames take no part


def _cov(s: dict) -> np.ndarray:
    return np.diag([s["std_x"] ** 2, s["std_y"] ** 2, s["std_z"] ** 2])


def match_signs(prev: list[dict], cur: list[dict], p: SignMatchParams) -> list[dict]:
    """One row per current sign (kept, moved, new) and per unpaired previous sign (missing)."""
    pos = lambda rows: np.array([[s["x"], s["y"], s["z"]] for s in rows], np.float64).reshape(-1, 3)  # noqa: E731
    P, C = pos(prev), pos(cur)
    pairs = {}
    if len(P) and len(C):
        d = np.linalg.norm(C[:, None] - P[None], axis=2)
        cost = d + p.other_class_m * np.array([[a["cls"] != b["cls"] for b in prev] for a in cur])
        cost = np.where(d < p.match_radius_m, cost, 1e9)
        rows, cols = linear_sum_assignment(cost)
        pairs = {int(i): int(j) for i, j in zip(rows, cols) if cost[i, j] < 1e9}
    out = []
    for i, s in enumerate(cur):
        j = pairs.get(i)
        if j is None:
            out.append(_row(s, None, "new"))
            continue
        delta = C[i] - P[j]
        dist = float(np.linalg.norm(delta))
        unit = delta / dist if dist > 0 else np.array([1.0, 0.0, 0.0])
        sigma = float(np.sqrt(unit @ (_cov(s) + _cov(prev[j])) @ unit))
        threshold = max(p.moved_min_m, p.moved_sigmas * sigma)
        out.append({**_row(s, prev[j], "moved" if dist > threshold else "kept"), "distance_m": dist,
                    "moved_threshold_m": threshold, "dx": float(delta[0]), "dy": float(delta[1]),
                    "dz": float(delta[2])})
    paired = set(pairs.values())
    out += [_row(None, s, "missing") for j, s in enumerate(prev) if j not in paired]
    return out


def _row(cur: dict | None, prev: dict | None, status: str) -> dict:
    s = cur or prev
    return {"sign_id": cur and cur["sign_id"], "previous_sign_id": prev and prev["sign_id"], "status": status,
            "cls": s["cls"], "previous_cls": prev and prev["cls"], "x": s["x"], "y": s["y"], "z": s["z"],
            "distance_m": None, "moved_threshold_m": None, "dx": None, "dy": None, "dz": None}


def sign_match(io: StageIO, params: SignMatchParams) -> None:
    """Pair the current survey's signs with the previous survey's and say what changed."""
    prev, cur = ([s for s in read_rows(io.input(name)) if s["n_views"] >= params.min_views]
                 for name in ("previous", "current"))
    for name, rows in (("previous", prev), ("current", cur)):
        if rows and "std_x" not in rows[0]:
            raise StageError(f"input {name}: not a sign inventory (signs.parquet of sign_inventory)")
    out = match_signs(prev, cur, params)
    write_table(io.output("matches", "sign_matches.parquet", kind="sign_matches"), out)
    for status in ("kept", "moved", "missing", "new"):
        io.metric(f"n_{status}", sum(r["status"] == status for r in out))
    for status, colour in (("kept", (0, 200, 0)), ("moved", (255, 160, 0)), ("missing", (230, 0, 0)),
                           ("new", (0, 120, 255))):
        sel = [r for r in out if r["status"] == status]
        if sel:
            io.rec.points(f"/signs/changes/{status}", np.array([[r["x"], r["y"], r["z"]] for r in sel]),
                          colors=[colour] * len(sel), radii=0.4,
                          labels=[f"{r['sign_id'] or r['previous_sign_id']} {status}" for r in sel])


STAGE = Stage(name="sign_match", fn=sign_match, params=SignMatchParams, inputs=("previous", "current"),
              outputs=("matches",), doc="Match the signs of two surveys of a route: kept, moved, missing, new.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
