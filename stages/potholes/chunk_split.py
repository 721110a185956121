"""Split a long road cloud (LAS/LAZ) into overlapping chunks along the road, streamed, in bounded memory.

A kilometre of mobile mapping is 10-100 M points; the pothole chain holds a cloud in memory several
times over. This stage reads the file twice in pieces (laspy's chunk iterator, LAZ through lazrs) and
never holds more than a piece and an even subsample:

1. *Plan.* An even subsample (every k-th point, about `sample` in all) settles what the import settles
   (unit and CRS: `pointcloud_import`'s own rules, on the same 200 k-point statistics it uses) and the
   road's axis: the subsample's principal direction, and a centreline of the median point of every
   `bin_m` slab across it. A point's *station* is the arc length along that centreline of its slab's
   position, so chunk lengths are road lengths even on a curving road; a road that bends back across
   its principal direction (a slab holding two pieces of road) is refused.
2. *Cores and windows.* The road is cut into cores of `chunk_m` (0: from the point density, so each
   window holds about `chunk_points`; a whole 10 m) at stations k x chunk_m; the last core takes the
   remainder. Window k is core k widened by `overlap_m` on both sides: a pothole whose centre is in a
   core lies wholly in its window, with at least overlap_m - (its radius) of road around it.
3. *Write.* The second pass converts every piece to metres and appends each point to the windows that
   hold it (one open LAZ writer per window, at most `max_open` at once: more windows, more passes).

Outputs: `plan` (JSON: axis, cores, windows, point counts, the metric meta) and `chunk_000`, ...
(metric LAZ, one per window, each with the meta `pointcloud_import` would have written plus its
chunk's core and window). `chunk_merge` keeps each detection from the chunk whose core holds it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from stages.potholes.pointcloud_import import (
    ImportParams,
    check_count,
    check_params,
    finite_part,
    import_metrics,
    metric_meta,
)
from storage.atomic import atomic_path
from storage.pointcloud import Cloud, LasAppender, LasChunks
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main


@dataclass(frozen=True)
class ChunkParams:
    chunk_m: float = 0.0  # core length along the road; 0: from the density (about chunk_points a window)
    overlap_m: float = 6.0  # a window reaches this far past its core on each side (> largest pothole + context)
    chunk_points: int = 1_500_000
    bin_m: float = 10.0  # centreline knot spacing
    sample: int = 200_000  # even subsample for the axis and the unit guess
    read_points: int = 1_000_000  # points per piece read
    max_open: int = 64  # LAZ writers open at once
    # what pointcloud_import decides (the chunked pipeline has no import step; -p pointcloud_import.X lands here)
    units: str = "auto"
    nan_policy: str = "drop"
    min_points: int = 100
    crs: str = ""

    def import_params(self) -> ImportParams:
        return ImportParams(units=self.units, nan_policy=self.nan_policy, min_points=self.min_points, crs=self.crs)


@dataclass(frozen=True)
class Axis:
    """Stations along a road: principal-direction coordinate u of a point -> arc length of the centreline."""

    origin: tuple[float, float, float]  # metres
    direction: tuple[float, float, float]  # principal direction (unit)
    lateral: tuple[float, float, float]  # second principal direction (unit), for lateral offsets
    knots_u: tuple[float, ...]
    knots_xyz: tuple[tuple[float, float, float], ...]
    knots_s: tuple[float, ...]

    def station(self, xyz: np.ndarray) -> np.ndarray:
        u = (np.asarray(xyz, dtype=np.float64) - self.origin) @ np.asarray(self.direction)
        return _interp(u, np.asarray(self.knots_u), np.asarray(self.knots_s))

    def offset(self, xyz: np.ndarray) -> np.ndarray:
        """Signed distance from the centreline along the lateral direction."""
        xyz = np.asarray(xyz, dtype=np.float64)
        u = (xyz - self.origin) @ np.asarray(self.direction)
        knots = np.asarray(self.knots_xyz)
        on_line = np.column_stack([_interp(u, np.asarray(self.knots_u), knots[:, k]) for k in range(3)])
        return (xyz - on_line) @ np.asarray(self.lateral)

    @classmethod
    def from_dict(cls, d: dict) -> Axis:
        return cls(tuple(d["origin"]), tuple(d["direction"]), tuple(d["lateral"]), tuple(d["knots_u"]),
                   tuple(tuple(k) for k in d["knots_xyz"]), tuple(d["knots_s"]))


def _interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """np.interp, extended linearly past both ends (stations beyond the first and last knot keep growing)."""
    if len(xp) == 1:
        return np.full(np.shape(x), fp[0], dtype=np.float64) + (x - xp[0])
    out = np.interp(x, xp, fp)
    lo, hi = x < xp[0], x > xp[-1]
    out[lo] = fp[0] + (x[lo] - xp[0]) * (fp[1] - fp[0]) / (xp[1] - xp[0])
    out[hi] = fp[-1] + (x[hi] - xp[-1]) * (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    return out


def road_axis(sample: np.ndarray, bin_m: float) -> Axis:
    """The road's centreline through an even subsample (metres); refuses a road that folds back on itself."""
    origin = np.median(sample, axis=0)
    centred = sample - origin
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 50_000)], full_matrices=False)
    direction = vt[0] if vt[0][np.argmax(np.abs(vt[0]))] > 0 else -vt[0]
    lateral = vt[1]
    u = centred @ direction
    edges = np.arange(u.min(), u.max() + bin_m, bin_m)
    which = np.clip(np.digitize(u, edges) - 1, 0, max(len(edges) - 2, 0))
    knots_u, knots_xyz, spreads = [], [], []
    for b in np.unique(which):
        pts = sample[which == b]
        if len(pts) < 20:
            continue
        knots_u.append(float(np.median(u[which == b])))
        knots_xyz.append(np.median(pts, axis=0))
        side = (pts - knots_xyz[-1]) @ lateral
        spreads.append(float(np.percentile(side, 95) - np.percentile(side, 5)))
    if not knots_u:
        raise StageError("chunk_split: too few points to find the road's axis")
    spreads = np.asarray(spreads)
    if len(spreads) >= 3 and spreads.max() > 4.0 * np.median(spreads):
        worst = int(np.argmax(spreads))
        raise StageError(f"chunk_split: the road bends back across its principal direction near "
                         f"{knots_u[worst]:.0f} m along it (a {spreads[worst]:.0f} m wide slab, the road is "
                         f"{np.median(spreads):.0f} m); chunk it in pieces that do not turn more than ~75 degrees")
    knots = np.asarray(knots_xyz)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(knots, axis=0), axis=1))])
    axis = Axis(tuple(origin), tuple(direction), tuple(lateral), tuple(knots_u), tuple(map(tuple, knots)), tuple(s))
    shift = float(axis.station(sample).min())  # station 0 at the start of the road
    return Axis(axis.origin, axis.direction, axis.lateral, axis.knots_u, axis.knots_xyz, tuple(s - shift))


def core_length(length_m: float, n_points: int, params: ChunkParams) -> float:
    """The core length: the given one, or a whole 10 m giving windows of about chunk_points."""
    if params.chunk_m > 0:
        return params.chunk_m
    per_m = n_points / max(length_m, 1e-9)
    return max(10.0, math.floor((params.chunk_points / per_m - 2 * params.overlap_m) / 10.0) * 10.0)


def plan_windows(length_m: float, n_points: int, params: ChunkParams) -> list[dict]:
    """Cores at k x core length (the last takes the remainder; the ends are open) and their windows."""
    core = core_length(length_m, n_points, params)
    n = max(1, math.floor(length_m / core + 0.5))
    cuts = [-math.inf] + [k * core for k in range(1, n)] + [math.inf]
    return [{"chunk": k, "core": [cuts[k], cuts[k + 1]],
             "window": [cuts[k] - params.overlap_m, cuts[k + 1] + params.overlap_m]} for k in range(n)]


def _check(params: ChunkParams) -> None:
    check_params(params.import_params())
    if not (params.overlap_m > 0 and params.chunk_m >= 0 and params.bin_m > 0 and params.chunk_points > 0):
        raise StageError("chunk_split: need overlap_m > 0, chunk_m >= 0 (0: auto), bin_m > 0, chunk_points > 0")
    if 0 < params.chunk_m < 2 * params.overlap_m:
        raise StageError(f"chunk_split: chunk_m ({params.chunk_m:g}) must be at least twice overlap_m "
                         f"({params.overlap_m:g})")


def chunk_split(io: StageIO, params: ChunkParams) -> None:
    """Plan the chunks from an even subsample (pass 1), then write every window's points (pass 2)."""
    _check(params)
    source = io.input("source")
    try:
        chunks = LasChunks(source, params.read_points)
    except ValueError as exc:
        raise StageError(str(exc)) from None
    imp = params.import_params()
    step = max(1, len(chunks) // params.sample)
    samples, n_read, n_bad, lo, hi, like = [], 0, 0, np.full(3, np.inf), np.full(3, -np.inf), None
    for piece in chunks:  # pass 1: every step-th point of the file (whatever the piece size) and the bounds
        every = piece.xyz[(-n_read) % step::step]
        samples.append(every[np.isfinite(every).all(axis=1)])
        n_read += len(piece)
        piece, bad = finite_part(piece, imp, source.name)
        n_bad += bad
        if len(piece):
            lo, hi = np.minimum(lo, piece.xyz.min(axis=0)), np.maximum(hi, piece.xyz.max(axis=0))
            like = piece.subset(slice(0, 0)) if like is None else like
    check_count(n_read - n_bad, n_read, n_bad, imp, source.name)
    sample = np.vstack(samples)
    meta = metric_meta(chunks.meta, sample, imp, source.name, io)
    factor = meta["input_to_m"]
    axis = road_axis(sample * factor, params.bin_m)
    length = float(axis.station(sample * factor).max())
    windows = plan_windows(length, n_read - n_bad, params)
    counts = [0] * len(windows)
    for first in range(0, len(windows), params.max_open):  # pass 2 (more than max_open windows: more passes)
        group = windows[first:first + params.max_open]
        writers = [LasAppender(io.output(f"chunk_{w['chunk']:03d}", f"chunk_{w['chunk']:03d}.laz", kind="pointcloud"),
                               Cloud(like.xyz, like.rgb, like.extra, {**meta, "chunk": w["chunk"], "chunk_core_m": w["core"],
                                                                        "chunk_window_m": w["window"]}),
                               lo * factor, hi * factor) for w in group]
        ok = False
        try:
            for piece in chunks:
                piece, _ = finite_part(piece, imp, source.name)
                piece = piece.transformed(np.diag([factor] * 3 + [1.0]))
                s = axis.station(piece.xyz)
                order = np.argsort(s, kind="stable")
                s_sorted = s[order]
                for w, writer in zip(group, writers):
                    a, b = np.searchsorted(s_sorted, w["window"], side="left")
                    if b > a:
                        writer.append(piece.subset(np.sort(order[a:b])))
            ok = True
        finally:
            for w, writer in zip(group, writers):
                writer.close(ok)
                counts[w["chunk"]] = writer.n
    for w, n in zip(windows, counts):
        w["n_points"] = n
        w["output"] = f"chunk_{w['chunk']:03d}"
    empty = [w["chunk"] for w in windows if w["n_points"] < params.min_points]
    if empty:
        raise StageError(f"chunk_split: chunk(s) {empty} hold fewer than {params.min_points} points (a gap in the "
                         "drive longer than a chunk?); give a larger chunk_m")
    plan = {"axis": asdict(axis), "length_m": length, "core_m": core_length(length, n_read - n_bad, params),
            "overlap_m": params.overlap_m, "chunks": windows, "n_points": n_read - n_bad, "meta": meta}
    with atomic_path(io.output("plan", "plan.json", kind="chunk_plan")) as tmp:
        tmp.write_text(json.dumps(plan, indent=1, default=str))
    import_metrics(io, n_read, n_bad, n_read - n_bad, meta)
    io.metric("n_chunks", len(windows))
    io.metric("length_m", round(length, 3))
    io.metric("core_m", plan["core_m"])
    io.metric("points_per_chunk", counts)
    io.metric("overlap_points_ratio", round(sum(counts) / max(n_read - n_bad, 1), 4))
    io.rec.points("cloud/imported", sample * factor)
    io.rec.lines3d("chunks/centreline", [np.asarray(axis.knots_xyz)], colors=[(255, 255, 255)], radii=[0.05])


def read_plan(path) -> tuple[dict, Axis]:
    plan = json.loads(open(path).read())
    return plan, Axis.from_dict(plan["axis"])


STAGE = Stage(name="chunk_split", fn=chunk_split, params=ChunkParams, inputs=("source",), outputs=("plan",),
              doc="Stream a long LAS/LAZ into overlapping chunks along the road (plan + one LAZ per chunk).")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
