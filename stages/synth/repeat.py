"""A repeat survey of the same road some weeks later, with known change, for scoring growth tracking.

Each pothole of the earlier scene either grows (depth x f_depth, rim radius x f_width, so area
x f_width^2 and volume x f_depth f_width^2 exactly; factors drawn per 6 weeks and compounded over
`weeks`, widening capped by the curb and the neighbours) or is repaired (replaced by a flush or slightly
raised patch over its footprint); new potholes appear. Ruts and depressions deepen in place (depth x a
factor drawn per 6 weeks, compounded); dips, lids and old patches stay. `links` are the potholes'. Features are
renumbered along the road, so ids alone link nothing: `links` is the truth that does, one row per
earlier pothole (grown / repaired) and per new pothole. The drive differs too: another start
point, speed (point density), lateral offset and reconstruction frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stages.synth.cloud import CloudParams, camera_offset
from stages.synth.road import PotholeTruth, RoadScene, _Placer, make_bowl, water_level, with_water


@dataclass(frozen=True)
class RepeatParams:
    weeks: float = 6.0
    seed: int = 1
    depth_growth: tuple[float, float] = (1.10, 1.60)  # per-pothole depth factor range over 6 weeks
    width_growth: tuple[float, float] = (1.05, 1.30)  # per-pothole rim-radius factor range over 6 weeks
    sag_growth: tuple[float, float] = (1.10, 1.40)  # ruts and depressions: depth factor range over 6 weeks
    n_new: int = 2
    n_repaired: int = 1
    max_depth_m: float = 0.18  # growth stops here
    start_shift_m: float = 2.5  # the later drive starts (and ends) this much further along
    speed_ratio: float = 1.25  # later speed / earlier speed: fewer images, fewer points
    lateral_shift_m: float = 0.4  # the later drive is this much further left
    frame_scale: float = 1.0  # similarity scale of the later reconstruction frame

    def validate(self) -> None:
        for name in ("depth_growth", "width_growth", "sag_growth"):
            lo, hi = getattr(self, name)
            if not 1.0 <= lo <= hi:
                raise ValueError(f"{name} must be a range (lo, hi) with 1 <= lo <= hi, got {(lo, hi)}")
        if self.n_new < 0 or self.n_repaired < 0:
            raise ValueError("n_new and n_repaired must be >= 0")
        if self.weeks <= 0:
            raise ValueError(f"weeks must be > 0, got {self.weeks}")
        if self.speed_ratio <= 0:
            raise ValueError(f"speed_ratio must be > 0, got {self.speed_ratio}")


def _width_limit(scene: RoadScene, f: PotholeTruth, others: list[PotholeTruth]) -> float:
    """Largest rim-radius factor that keeps the grown pothole on the carriageway and off its neighbours."""
    rb = f.bound_radius
    _, t = scene.to_road(np.array([f.x]), np.array([f.y]))
    limit = (scene.half_width - 0.03 - abs(float(t[0]))) / rb
    for o in others:
        gap = math.hypot(f.x - o.x, f.y - o.y) - o.bound_radius - 0.02
        limit = min(limit, gap / rb)
    return max(limit, 1.0)


def evolve(scene: RoadScene, params: RepeatParams | None = None) -> tuple[RoadScene, list[dict]]:
    """The scene `params.weeks` later and the truth links from its potholes to the earlier ones."""
    params = params or RepeatParams()
    params.validate()
    rng = np.random.default_rng(np.random.SeedSequence([scene.params.seed, params.seed, 5]))
    potholes = [f for f in scene.potholes if f.kind == "pothole"]
    # ruts and depressions deepen in place (a stream of their own: the potholes' draws stay as they were)
    sag_rng = np.random.default_rng(np.random.SeedSequence([scene.params.seed, params.seed, 6]))
    keep = [replace(f, depth_m=f.depth_m * float(sag_rng.uniform(*params.sag_growth)) ** (params.weeks / 6.0))
            if f.kind in ("rut", "depression") else f for f in scene.potholes if f.kind != "pothole"]
    repaired_ids = {potholes[i].pothole_id for i in rng.permutation(len(potholes))[: params.n_repaired]}
    features: list[PotholeTruth] = list(keep)
    events: list[tuple[PotholeTruth, PotholeTruth, str, float, float]] = []  # (old, new, status, f_depth, f_width)
    grown: list[PotholeTruth] = []
    for f in potholes:
        if f.pothole_id in repaired_ids:
            continue
        span = params.weeks / 6.0  # growth compounds: the 6-week factor to the power weeks / 6
        fd = float(rng.uniform(*params.depth_growth)) ** span
        fd = min(fd, max(params.max_depth_m / f.depth_m, 1.0))
        fw = float(rng.uniform(*params.width_growth)) ** span
        grown.append(f)
        events.append((f, replace(f, depth_m=f.depth_m * fd, radius_m=f.radius_m), "grown", fd, fw))
    # widen one at a time, each against its neighbours at their current size: no two can come to overlap
    final: list[PotholeTruth] = []
    for k, (old, new, status, fd, fw) in enumerate(events):
        others = [e[1] for e in events[k + 1:]] + final + features
        others = [o for o in others if o.pothole_id != old.pothole_id]
        fw = min(fw, _width_limit(scene, old, others))
        new = replace(new, radius_m=old.radius_m * fw)
        final.append(new)
        events[k] = (old, new, status, fd, fw)
    features += final
    next_id = max((f.pothole_id for f in scene.potholes), default=-1) + 1
    for f in potholes:
        if f.pothole_id not in repaired_ids:
            continue
        rim = f.rim_polygon(720)
        s, t = scene.to_road(rim[:, 0], rim[:, 1])
        s_c, t_c = 0.5 * (s.min() + s.max()), 0.5 * (t.min() + t.max())
        x, y = scene.to_world(np.array([s_c]), np.array([t_c]))
        half_w = min(0.5 * float(np.ptp(t)) + 0.1, scene.half_width - abs(t_c) - 0.01)
        patch = PotholeTruth(pothole_id=next_id, kind="patch", x=float(x[0]), y=float(y[0]),
                             angle=float(scene.heading(np.array([s_c]))[0]), half_length_m=0.5 * float(np.ptp(s)) + 0.1,
                             half_width_m=half_w, raise_m=0.0 if rng.uniform() < 0.5 else float(rng.uniform(0.002, 0.006)))
        next_id += 1
        features.append(patch)
        events.append((f, patch, "repaired", None, None))
    placer = _Placer(scene, rng, [(o.x, o.y, o.bound_radius) for o in features])
    placer.taken += [(o.x, o.y, o.footprint_radius + 0.2) for o in scene.objects if o.kind in ("car", "cone")]
    L = scene.params.length_m
    for _ in range(params.n_new):
        dia = float(np.exp(rng.uniform(math.log(0.10), math.log(0.5))))
        pos = placer.place(0.5 * dia * 1.4, (1.0, L - 1.0), (-scene.half_width, scene.half_width))
        if pos is None:
            continue
        new = make_bowl(rng, next_id, "pothole", pos[0], pos[1], dia, float(rng.uniform(0.015, 0.06)), bool(rng.uniform() < 0.5))
        next_id += 1
        features.append(new)
        events.append((None, new, "new", None, None))
    # renumber along the road so the ids of the two surveys say nothing on their own
    s_of = {f.pothole_id: float(scene.to_road(np.array([f.x]), np.array([f.y]))[0][0]) for f in features}
    order = sorted(features, key=lambda f: (s_of[f.pothole_id], f.pothole_id))
    renum = {f.pothole_id: i for i, f in enumerate(order)}
    features = [replace(f, pothole_id=renum[f.pothole_id], water_filled=False, water_z=None) for f in order]
    later = RoadScene(params=scene.params, potholes=features, objects=scene.objects, shape=scene.shape)
    fills = {}
    for old, new, status, _, _ in events:
        if status == "grown" and old.water_filled:
            fills[renum[new.pothole_id]] = _fill_fraction(scene, old)
    later = with_water(later, fills)
    links = []
    for old, new, status, fd, fw in events:
        links.append({
            "old_id": None if old is None else old.pothole_id,
            "new_id": renum[new.pothole_id],
            "status": status,
            "depth_factor": fd,
            "width_factor": fw,
            "area_factor": fw * fw if status == "grown" else None,
            "volume_factor": fd * fw * fw if status == "grown" else None,
            "weeks": params.weeks,
        })
    links.sort(key=lambda r: (r["old_id"] is None, r["old_id"] if r["old_id"] is not None else r["new_id"]))
    return later, links


def _fill_fraction(scene: RoadScene, f: PotholeTruth) -> float:
    """How full the earlier pothole was, as a fraction from its lowest point to its lowest rim point."""
    lo = water_level(scene, f, 0.0)
    hi = water_level(scene, f, 1.0)
    return float((f.water_z - lo) / (hi - lo)) if hi > lo else 0.7


def repeat_cloud_params(scene: RoadScene, base: CloudParams, params: RepeatParams | None = None) -> CloudParams:
    """The later drive: shifted start, faster (fewer points), another lateral offset, another frame.

    The frame stays as arbitrary as the earlier one ("sfm" stays "sfm" with another rotation); a
    metric z-up earlier survey ("world" or "local") is repeated in another "local" frame (new yaw
    and origin), as a re-georeferenced reconstruction would be.
    """
    params = params or RepeatParams()
    if params.start_shift_m > scene.params.margin_m:
        raise ValueError(f"start_shift_m {params.start_shift_m} exceeds the scene margin {scene.params.margin_m}")
    frame_seed = (base.frame_seed if base.frame_seed is not None else base.seed) + 1000 + params.seed
    s_end = (base.s_end_m if base.s_end_m is not None else scene.params.length_m) + params.start_shift_m
    return replace(
        base,
        seed=base.seed + 1000 + params.seed,
        s_start_m=base.s_start_m + params.start_shift_m,
        s_end_m=s_end,
        n_points=max(int(base.n_points / params.speed_ratio), 1000),
        camera_t_m=camera_offset(scene, base) + params.lateral_shift_m,
        frame="sfm" if base.frame == "sfm" else "local",
        frame_seed=frame_seed,
        scale=base.scale * params.frame_scale,
    )
