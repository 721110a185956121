"""Merge the distress and pothole tables of a chunked run into the survey's one table each, every
pothole once and whole.

Each chunk's window overlaps its neighbours' by `overlap_m` on both sides of the cut, so a pothole on a
cut is wholly inside both windows, and one cut by a window's far edge is whole in the neighbour's. A
detection is kept from the chunk whose *core* (the window less the overlaps) holds its centre's
station: the chunk that saw it with the most road around it. Two chunks measure the same pothole with
centres a few millimetres apart, so a pothole right on a cut could land in both cores or in neither;
hence every detection within `overlap_m / 4` of its core is a candidate, taken in order of how far
outside its core it lies (inside first), and one that overlaps a detection already taken from another
chunk (centres closer than the larger radius) is the same pothole, dropped. Partial detections at a
window's far edge lie at least overlap_m - (their radius) outside their core and are never candidates.

Ids are renumbered along the road (P0001..., D0001...); `s_m, t_m` become the station along the survey's
centreline and the offset from it (the chunk plan's axis), one frame for the whole survey; x, y, z,
lat, lon are the input frame's, as in an unchunked run. Distresses longer than the overlap (ruts of
8-14 m) can be cut at a chunk border: they are kept once, as the longer piece.

Inputs: `plan` (chunk_split's) and, for every chunk k of it, `potholes_<k>` and `distresses_<k>` (that
chunk's `distresses` outputs, k as three digits), named by the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.potholes.chunk_split import read_plan
from stages.potholes.distresses import SCHEMA as DISTRESS_SCHEMA
from stages.potholes.potholes import SCHEMA as POTHOLE_SCHEMA
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table


@dataclass(frozen=True)
class MergeParams:
    tolerance_frac: float = 0.25  # of the overlap: how far outside its core a detection is still a candidate


def _radius(row: dict) -> float:
    return max(0.5 * max(row.get("length_m") or 0.0, row.get("width_m") or 0.0, row.get("diameter_m") or 0.0), 0.1)


def select(rows: list[dict], stations: np.ndarray, plan: dict, tolerance_m: float) -> list[int]:
    """Indices of `rows` (each with `chunk`) to keep: from the core holding them, each physical one once."""
    cores = {c["chunk"]: c["core"] for c in plan["chunks"]}
    outside = np.array([max(cores[r["chunk"]][0] - s, s - cores[r["chunk"]][1], 0.0) for r, s in zip(rows, stations)])
    kept: list[int] = []
    for i in np.argsort(outside, kind="stable"):
        if outside[i] > tolerance_m:
            break
        r = rows[i]
        same = any(rows[j]["chunk"] != r["chunk"] and
                   math.hypot(rows[j]["x"] - r["x"], rows[j]["y"] - r["y"]) < max(_radius(rows[j]), _radius(r))
                   for j in kept)
        if not same:
            kept.append(int(i))
    return sorted(kept, key=lambda i: (stations[i], rows[i]["chunk"]))


def chunk_merge(io: StageIO, params: MergeParams) -> None:
    """One potholes and one distresses table for the survey out of the chunks' tables."""
    plan, axis = read_plan(io.input("plan"))
    names = [f"{table}_{c['chunk']:03d}" for c in plan["chunks"] for table in ("potholes", "distresses")]
    missing = [n for n in names if n not in io.inputs]
    if missing:
        raise StageError(f"chunk_merge: the plan has {len(plan['chunks'])} chunks; missing {', '.join(missing[:4])}")
    distresses, potholes = [], {}
    for c in plan["chunks"]:
        k = c["chunk"]
        distresses += [{**r, "chunk": k} for r in read_rows(io.inputs[f"distresses_{k:03d}"])]
        potholes[k] = {r["pothole_id"]: r for r in read_rows(io.inputs[f"potholes_{k:03d}"])}
    xyz = np.array([[r["x"], r["y"], r["z"]] for r in distresses]).reshape(-1, 3)
    stations, offsets = axis.station(xyz), axis.offset(xyz)
    keep = select(distresses, stations, plan, params.tolerance_frac * plan["overlap_m"])
    new_pothole_id: dict[tuple[int, str], str] = {}
    for i in keep:
        r = distresses[i]
        if r["kind"] == "pothole" and r["pothole_id"] in potholes[r["chunk"]]:
            new_pothole_id[(r["chunk"], r["pothole_id"])] = f"P{len(new_pothole_id) + 1:04d}"
    rows_d, rows_p = [], []
    for n, i in enumerate(keep):
        r = dict(distresses[i])
        k = r.pop("chunk")
        refs = [p for p in (r["pothole_id"] or "").split(",") if p]
        r.update(distress_id=f"D{n + 1:04d}", s_m=float(stations[i]), t_m=float(offsets[i]),
                 pothole_id=",".join(new_pothole_id.get((k, p), f"c{k:03d}:{p}") for p in refs) or None)
        rows_d.append(r)
        if (k, distresses[i]["pothole_id"]) in new_pothole_id and r["kind"] == "pothole":
            p = dict(potholes[k][distresses[i]["pothole_id"]])
            centre = np.array([[p["x"], p["y"], p["z"]]])
            p.update(pothole_id=r["pothole_id"], s_m=float(axis.station(centre)[0]), t_m=float(axis.offset(centre)[0]),
                     tile_id=f"c{k:03d}:{p['tile_id']}")
            rows_p.append(p)
    first = io.inputs[f"potholes_{plan['chunks'][0]['chunk']:03d}"]
    meta = {**{key: v for key, v in table_meta(first).items() if key not in ("input_to_level", "not_potholes")},
            "chunked": {"n_chunks": len(plan["chunks"]), "core_m": plan["core_m"], "overlap_m": plan["overlap_m"],
                        "length_m": plan["length_m"]},
            "s_m": "station along the survey's centreline (chunk plan axis)", "t_m": "offset from that centreline"}
    write_table(io.output("potholes", "potholes.parquet", kind="potholes"), rows_p, meta=meta, schema=POTHOLE_SCHEMA)
    write_table(io.output("distresses", "distresses.parquet", kind="distresses"), rows_d, meta=meta,
                schema=DISTRESS_SCHEMA)
    found = sum(1 for r in distresses if r["kind"] == "pothole")
    io.metric("n_potholes", len(rows_p))
    io.metric("n_distresses", {kind: sum(r["kind"] == kind for r in rows_d) for kind in sorted({r["kind"] for r in rows_d})})
    io.metric("n_pothole_detections", found)
    io.metric("n_dropped_as_overlap", len(distresses) - len(keep))
    io.rec.table("potholes/table", [{"id": p["pothole_id"], "depth_mm": round(1000 * p["max_depth_m"], 1),
                                     "area_m2": p["area_m2"], "astm": p["severity_astm"], "s_m": round(p["s_m"], 2),
                                     "chunk_tile": p["tile_id"]} for p in rows_p], title=f"{len(rows_p)} potholes")


STAGE = Stage(name="chunk_merge", fn=chunk_merge, params=MergeParams, inputs=("plan",),
              outputs=("potholes", "distresses"),
              doc="The chunks' distresses and potholes as one table each, every pothole once (from its core).")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
