"""Long drives (a kilometre, 10 M points and more) generated in bounded memory, with potholes planted
where a chunked run cuts the road.

`write_long_cloud` samples the scene piece by piece along the road (`CloudParams.s_start_m/s_end_m`, each
piece with its own clutter, dropouts and outliers, as consecutive stretches of one drive) and appends
each piece to one LAZ (storage.pointcloud.LasAppender): memory is one piece's whatever the length. The
surface is analytic, so a pothole across two pieces is sampled seamlessly. `plant_potholes` adds a
pothole centred at each of the given stations (a chunked run's cuts), so a benchmark can count that
every one is found once and whole.
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace

import numpy as np

from stages.synth.cloud import CloudParams, camera_path, sample_cloud
from stages.synth.road import RoadParams, RoadScene, make_bowl
from storage.pointcloud import LasAppender

# what a 60 m road of the default RoadParams carries, per metre, for roads of any length
_PER_60_M = {"n_potholes": 8, "n_low_severity": 2, "n_edge": 2, "n_dips": 3, "n_patches": 2, "n_water": 1,
             "n_parked_cars": 2, "n_bushes": 10, "n_trees": 4, "n_cones": 1}


def long_road_params(length_m: float, seed: int = 0, **more) -> RoadParams:
    """RoadParams of a road `length_m` long with the default road's features per metre (one pothole cluster)."""
    return RoadParams(length_m=length_m, seed=seed, **{k: max(1, round(v * length_m / 60.0)) for k, v in _PER_60_M.items()},
                      **more)


def planned_cuts(scene: RoadScene, n_points: int, params, seed: int = 0) -> list[float]:
    """Road stations s where a chunked run with `params` (chunk_split's) will cut a drive of `n_points` over
    the scene: the planner's own axis and plan, on a coarse sample of the scene."""
    from stages.potholes.chunk_split import plan_windows, road_axis

    coarse = sample_cloud(scene, CloudParams(n_points=params.sample, seed=seed + 7)).xyz
    axis = road_axis(coarse, params.bin_m)
    windows = plan_windows(float(axis.station(coarse).max()), n_points, params)
    s = np.arange(0.0, scene.params.length_m, 0.25)
    x, y = scene.to_world(s, np.zeros_like(s))
    station = axis.station(np.column_stack([x, y, scene._undamaged_st(s, np.zeros_like(s))]))
    return [float(np.interp(w["core"][0], station, s)) for w in windows[1:]]


def plant_potholes(scene: RoadScene, stations: list[float], seed: int = 0, diameter_m: tuple = (0.5, 1.2),
                   depth_m: tuple = (0.03, 0.08)) -> RoadScene:
    """The scene with one more pothole (dry, a detection target) centred at each station, in a lane and
    clear of the other features and the parked cars; a station with no room nearby gets none."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 41]))
    features = list(scene.potholes)
    cars = [o for o in scene.objects if o.shape == "box" or o.kind == "cone"]
    next_id = max((f.pothole_id for f in features), default=-1) + 1
    hw = scene.half_width
    for s in stations:
        d, depth = float(rng.uniform(*diameter_m)), float(rng.uniform(*depth_m))
        for t in rng.permutation(np.linspace(-hw + 0.5 + d / 2, hw - 0.5 - d / 2, 9)):
            x, y = (float(v[0]) for v in scene.to_world(np.array([s]), np.array([t])))
            clear = all(math.hypot(x - f.x, y - f.y) > f.bound_radius + 0.7 * d + 0.3 for f in features)
            clear &= all(math.hypot(x - o.x, y - o.y) > 0.5 * max(o.size[:2]) + d + 0.5 for o in cars)
            if clear:
                features.append(make_bowl(rng, next_id, "pothole", x, y, d, depth, bool(rng.uniform() < 0.5)))
                next_id += 1
                break
    return RoadScene(params=scene.params, potholes=features,
                     objects=scene.objects, shape=scene.shape)


def write_long_cloud(path, scene: RoadScene, n_points: int, seed: int = 0, piece_m: float = 50.0, **cloud) -> dict:
    """Sample `scene` over its whole length in pieces of `piece_m` into one LAZ at `path`; its meta
    (truth frame, camera path, generator) as `sample_cloud` gives it. Returns {"n_points", "pieces"}."""
    length = scene.params.length_m
    cuts = np.append(np.arange(0.0, length, piece_m), length)
    cuts = cuts[np.append(np.diff(cuts) > 1.0, True)]  # no sliver at the end
    full = CloudParams(n_points=n_points, seed=seed, **cloud)
    # the bounds fix the LAS offsets and scale only (int32 steps of 0.1 mm reach 200 km): the road's box
    s = np.linspace(0.0, length, 200)
    xy = np.concatenate([np.column_stack(scene.to_world(s, np.full_like(s, t))) for t in (-scene.t_extent, scene.t_extent)])
    z = scene._undamaged_st(s, np.zeros_like(s))
    lo, hi = np.append(xy.min(axis=0), z.min() - 10.0), np.append(xy.max(axis=0), z.max() + 20.0)
    writer = None
    try:
        for k, (s0, s1) in enumerate(zip(cuts[:-1], cuts[1:])):
            part = replace(full, n_points=max(1000, int(round(n_points * (s1 - s0) / length))), s_start_m=float(s0),
                           s_end_m=float(s1), seed=seed * 100_003 + k, clutter_in_range=True)
            piece = sample_cloud(scene, part)
            if writer is None:
                path_c = camera_path(scene, full)
                meta = {**piece.meta, "camera_path_xyz": np.round(path_c, 6).tolist(),
                        "camera_path_xy": np.round(path_c[:, :2], 6).tolist(),
                        "generator": {**piece.meta["generator"], "cloud": asdict(full), "piece_m": piece_m}}
                writer = LasAppender(path, replace(piece, meta=meta), lo, hi)
            writer.append(piece)
            del piece
        writer.close()
    except BaseException:
        if writer is not None:
            writer.close(ok=False)
        raise
    return {"n_points": writer.n, "pieces": len(cuts) - 1}
