"""`roadhealth potholes`: potholes from any road point cloud, and `detect_potholes` for the survey flow.

import (units) -> clean -> level -> road_isolate -> tiles -> plane_fit -> potholes -> heatmap, each a
stage run through a Session (cached, recorded and indexed with --store; a throwaway workspace without).
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from flows.cli import requested_store
from stages.potholes import clean, heatmap, level, plane_fit, pointcloud_import, road_isolate, tiles
from stages.potholes import potholes as pothole_detect
from storage.runner import Artifact, Session
from storage.stage import StageError

EXPORTS = {"potholes": "potholes.parquet", "pothole_cloud": "potholes.laz", "road": "road.laz",
           "planes": "plane_fits.parquet", "heatmap": "heatmap.png"}


@dataclass(frozen=True)
class PotholeOptions:
    """What a caller may choose; stage parameters not named here keep their defaults."""

    method: str = "msac"  # msac | report | open3d
    tiling: str = "static"  # static | sliding
    tile_length_m: float = 5.0
    overlap: float = 0.5
    max_distance_m: float = 0.01
    seed: int = 0
    surface: str = "local"
    clean: clean.CleanParams = field(default_factory=clean.CleanParams)
    road: road_isolate.RoadIsolateParams = field(default_factory=road_isolate.RoadIsolateParams)
    potholes: dict = field(default_factory=dict)  # overrides of PotholeParams fields

    def validate(self) -> None:
        if self.method not in plane_fit.METHODS:
            raise StageError(f"unknown method {self.method!r}; use one of {', '.join(plane_fit.METHODS)}")
        if self.tiling not in tiles.MODES:
            raise StageError(f"unknown tiling {self.tiling!r}; use one of {', '.join(tiles.MODES)}")


def detect_potholes(session: Session, cloud: Artifact | Path, options: PotholeOptions | None = None,
                    context: dict | None = None) -> dict[str, Artifact]:
    """Run the pothole stages on a metric cloud (an imported or dense-reconstruction artifact).

    Returns the artifacts by name: clean, transform, road, tiles, planes, potholes, pothole_cloud, grid, heatmap.
    `context` may carry `trajectory_xy` (camera path, input frame) for the road axis.
    """
    o = options or PotholeOptions()
    o.validate()
    road = prepare_road(session, cloud, o, context)
    return {**road, **find_potholes(session, road, o)}


def prepare_road(session: Session, cloud: Artifact | Path, o: PotholeOptions, context: dict | None = None
                 ) -> dict[str, Artifact]:
    """clean -> level -> road_isolate: the part every plane-fit method shares."""
    out: dict[str, Artifact] = {}
    out["clean"] = session.run(clean.STAGE, o.clean, {"cloud": cloud}).outputs["cloud"]
    out["transform"] = session.run(level.STAGE, level.LevelParams(seed=o.seed), {"cloud": out["clean"]},
                                   context=context).outputs["transform"]
    out["road"] = session.run(road_isolate.STAGE, o.road, {"cloud": out["clean"], "transform": out["transform"]}
                              ).outputs["cloud"]
    return out


def find_potholes(session: Session, road: dict[str, Artifact], o: PotholeOptions) -> dict[str, Artifact]:
    """tiles -> plane_fit -> potholes -> heatmap on a prepared road."""
    geo = {"cloud": road["road"], "transform": road["transform"]}
    out: dict[str, Artifact] = {}
    tile_params = tiles.TilesParams(mode=o.tiling, length_m=o.tile_length_m, overlap=o.overlap)
    out["tiles"] = session.run(tiles.STAGE, tile_params, geo).outputs["tiles"]
    fit_params = plane_fit.PlaneFitParams(method=o.method, max_distance_m=o.max_distance_m, seed=o.seed)
    out["planes"] = session.run(plane_fit.STAGE, fit_params, {**geo, "tiles": out["tiles"]}).outputs["planes"]
    pparams = pothole_detect.STAGE.make_params({"surface": o.surface, **o.potholes})
    res = session.run(pothole_detect.STAGE, pparams, {**geo, "tiles": out["tiles"], "planes": out["planes"]})
    out["potholes"], out["pothole_cloud"], out["grid"] = (res.outputs[k] for k in ("potholes", "cloud", "grid"))
    out["heatmap"] = session.run(heatmap.STAGE, heatmap.HeatmapParams(),
                                 {"grid": out["grid"], "potholes": out["potholes"]}).outputs["heatmap"]
    return out


def cmd_potholes(args) -> int:
    options = PotholeOptions(method=args.method, tiling=args.tiling, tile_length_m=args.tile_length,
                             overlap=args.overlap, max_distance_m=args.max_distance, seed=args.seed,
                             surface=args.surface)
    options.validate()
    if not Path(args.input).exists():
        raise StageError(f"{args.input}: no such file")
    survey = args.survey or Path(args.input).stem
    store = requested_store(args, args.pothole_store)
    with Session.open(store, survey_id=survey, flow="potholes", survey_meta={"source_path": str(args.input)},
                      args={"input": str(args.input), **dataclasses.asdict(options)}) as session:
        imported = session.run(pointcloud_import.STAGE, pointcloud_import.ImportParams(units=args.units),
                               {"source": Path(args.input)})
        arts = detect_potholes(session, imported.outputs["cloud"], options)
        args.out.mkdir(parents=True, exist_ok=True)
        for name, filename in EXPORTS.items():
            shutil.copyfile(arts[name].path, args.out / filename)
        summary = session.summary()
        results = {r.stage: r for r in session.results}
    print(summary)
    found = results["potholes"].metrics
    print(f"units assumed: {imported.metrics.get('units_assumed')} ({imported.metrics.get('units_source')}); "
          f"road area {results['road_isolate'].metrics.get('road_area_m2', 0):.1f} m^2; "
          f"{found.get('n_potholes')} pothole(s); rejected {found.get('n_rejected')}")
    for r in session.results:
        for w in r.warnings:
            print(f"warning ({r.stage}): {w}")
    print(f"wrote {', '.join(EXPORTS.values())} to {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("potholes", help="potholes from a road point cloud (LAS/LAZ/PLY/PCD)",
                              description=__doc__)
    p.add_argument("input", type=Path, help="road point cloud: .las .laz .ply .pcd")
    p.add_argument("--out", type=Path, required=True, help="folder for potholes.parquet, potholes.laz, road.laz, "
                                                           "plane_fits.parquet, heatmap.png")
    p.add_argument("--units", default="auto", choices=["auto", *pointcloud_import.UNIT_TO_M],
                   help="unit of the input coordinates (auto: LAS header, else point spacing)")
    p.add_argument("--method", default="msac", choices=plane_fit.METHODS,
                   help="plane fit: our MSAC, the report's pcfitplane-twice procedure, or Open3D")
    p.add_argument("--tiling", default="static", choices=tiles.MODES)
    p.add_argument("--tile-length", type=float, default=5.0, help="tile length along the road (m)")
    p.add_argument("--overlap", type=float, default=0.5, help="sliding windows: overlap fraction")
    p.add_argument("--max-distance", type=float, default=0.01, help="plane fit inlier threshold (m); report: 0.071 or 0.01")
    p.add_argument("--surface", default="local", choices=pothole_detect.SURFACES,
                   help="depth from the local road surface (default) or from the tile planes only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--survey", default=None, help="survey id (default: the input's file name)")
    p.add_argument("--store", dest="pothole_store", type=Path, default=None,
                   help="run through this store (catalog, cache, recording)")
    p.set_defaults(func=cmd_potholes)
