"""Stage: a synthetic road survey as a point cloud with its exact truth, so detection can be scored.

Outputs: `cloud` (LAZ with per-point truth labels and the true frame transform in its meta),
`truth_potholes` (Parquet, one row per pothole/dip/patch: world and cloud-frame centroid, depth,
area, volume, diameter, length/width, FHWA/ASTM severity), `truth_heightfield` (npz raster of
the true ground in the world frame) and `truth_links` (Parquet, how the potholes of a repeat
survey relate to the earlier survey's; empty for a first survey). With `weeks_later > 0` the
road is the same seed's road aged by stages.synth.repeat and driven again differently.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from stages.geometry.transform import apply
from stages.synth.cloud import CloudParams, cloud_from_world, s_range, sample_cloud
from stages.synth.repeat import RepeatParams, evolve, repeat_cloud_params
from stages.synth.road import RoadParams, RoadScene, make_road
from storage.atomic import atomic_path
from storage.pointcloud import write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table

LINKS_SCHEMA = pa.schema([
    ("old_id", pa.int64()), ("new_id", pa.int64()), ("status", pa.string()), ("depth_factor", pa.float64()),
    ("width_factor", pa.float64()), ("area_factor", pa.float64()), ("volume_factor", pa.float64()),
    ("weeks", pa.float64()),
])


@dataclass(frozen=True)
class SynthCloudParams:
    seed: int = 0
    length_m: float = 60.0
    width_m: float = 7.0
    lanes: int = 2
    n_potholes: int = 8
    n_water: int = 1
    n_points: int = 2_000_000
    sensor: str = "photogrammetry"  # or "lidar"
    noise_m: float = 0.003
    noise_growth_per_m: float = 0.0
    outlier_fraction: float = 0.01
    frame: str = "world"  # world | local | sfm
    scale: float = 1.0
    units: str = "m"
    water: str = "surface"  # surface | hole
    camera_t_m: float | None = None
    weeks_later: float = 0.0  # > 0: the repeat survey of the same road this many weeks later
    repeat_seed: int = 1
    heightfield_res_m: float = 0.02


def road_params(p: SynthCloudParams) -> RoadParams:
    """Road params for a stage run; the mix of pothole roles shrinks with n_potholes."""
    n = p.n_potholes
    n_low = min(2, n // 3)
    return RoadParams(seed=p.seed, length_m=p.length_m, width_m=p.width_m, lanes=p.lanes, n_potholes=n,
                      n_low_severity=n_low, n_clustered=3 if n >= 6 else 0, n_edge=2 if n >= 6 else min(n, 1),
                      n_water=min(p.n_water, n - n_low))


def cloud_params(p: SynthCloudParams) -> CloudParams:
    return CloudParams(n_points=p.n_points, sensor=p.sensor, seed=p.seed, noise_m=p.noise_m,
                       noise_growth_per_m=p.noise_growth_per_m,
                       outlier_fraction=p.outlier_fraction, camera_t_m=p.camera_t_m, water=p.water,
                       frame=p.frame, scale=p.scale, units=p.units)


def build(p: SynthCloudParams) -> tuple[RoadScene, CloudParams, list[dict]]:
    """The scene to sample, how to sample it, and the repeat links (empty for a first survey)."""
    try:
        scene = make_road(road_params(p))
        cp = cloud_params(p)
        cp.validate()
        links: list[dict] = []
        if p.weeks_later > 0:
            rp = RepeatParams(weeks=p.weeks_later, seed=p.repeat_seed)
            cp = repeat_cloud_params(scene, cp, rp)
            scene, links = evolve(scene, rp)
    except ValueError as exc:
        raise StageError(f"synth_cloud: {exc}") from None
    return scene, cp, links


def truth_rows(scene: RoadScene, cp: CloudParams) -> list[dict]:
    """The scene's truth table plus cloud-frame centroids and whether the drive covered each feature."""
    rows = scene.truth_table()
    T = cloud_from_world(cp)
    s0, s1 = s_range(scene, cp)
    for r in rows:
        xc, yc, zc = apply(T, np.array([[r["x"], r["y"], r["z"]]]))[0]
        r.update(x_cloud=float(xc), y_cloud=float(yc), z_cloud=float(zc), covered=bool(s0 <= r["s"] <= s1))
    return rows


def write_heightfield(path, hf: dict, meta: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(meta, sort_keys=True)), **hf)


def synth_cloud(io: StageIO, params: SynthCloudParams) -> None:
    """Generate the road, sample its cloud, and write cloud + truth (timings go into the metrics)."""
    t0 = time.perf_counter()
    scene, cp, links = build(params)
    t1 = time.perf_counter()
    cloud = sample_cloud(scene, cp)
    t2 = time.perf_counter()
    write_las(io.output("cloud", "cloud.laz", kind="pointcloud"), cloud)
    t3 = time.perf_counter()
    rows = truth_rows(scene, cp)
    meta = {"frame": "world", "units": "m", "truth_world_from_cloud": cloud.meta["truth_world_from_cloud"],
            "truth_method": "analytic: closed-form radial integrals (Beta functions), exact angular trapezoid sums",
            "road": asdict(scene.params), "cloud": asdict(cp), "weeks_later": params.weeks_later}
    write_table(io.output("truth_potholes", "truth_potholes.parquet", kind="truth_potholes"), rows, meta=meta)
    write_table(io.output("truth_links", "truth_links.parquet", kind="truth_links"), links, meta=meta,
                schema=LINKS_SCHEMA)
    t4 = time.perf_counter()
    write_heightfield(io.output("truth_heightfield", "truth_heightfield.npz", kind="heightfield"),
                      scene.heightfield(params.heightfield_res_m), meta)
    t5 = time.perf_counter()
    n_potholes = sum(r["is_pothole"] for r in rows)
    if params.weeks_later == 0 and n_potholes < params.n_potholes:
        io.warn(f"the {params.length_m:g} m road had room for {n_potholes} of {params.n_potholes} potholes")
    io.metric("n_points", len(cloud))
    io.metric("n_potholes", n_potholes)
    io.metric("n_features", len(rows))
    io.metric("seconds", {"scene": t1 - t0, "cloud": t2 - t1, "write_laz": t3 - t2, "truth_tables": t4 - t3,
                          "heightfield": t5 - t4})
    step = max(len(cloud) // 200_000, 1)
    io.rec.points("synth/cloud", cloud.xyz[::step], colors=cloud.rgb[::step])
    io.rec.text("synth/summary", f"{len(cloud)} points, {len(rows)} truth features, frame {cp.frame}")


STAGE = Stage(name="synth_cloud", fn=synth_cloud, params=SynthCloudParams, inputs=(),
              outputs=("cloud", "truth_potholes", "truth_heightfield", "truth_links"),
              doc="Synthetic road survey: point cloud with exact pothole truth, heightfield and repeat links.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
