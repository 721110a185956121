"""`roadhealth potholes CLOUD`: potholes from any road point cloud, through the `potholes` pipeline.

pointcloud_import (units) -> clean -> level -> road_isolate -> tiles -> plane_fit -> potholes ->
distresses -> heatmap, each step a stage run through a Session (cached, recorded and indexed with --store; a
throwaway workspace without).

With --chunk-m (a long drive, LAS/LAZ): the `potholes-chunked` pipeline streams the cloud into chunks of
that many metres along the road (overlapping by --overlap-m), runs the chain on each in turn and merges
their tables, each pothole once, so memory is one chunk's whatever the length.
"""

from __future__ import annotations

from pathlib import Path

from flows import pipelines
from flows.cli import param_option, requested_store, store_option
from flows.pipelines import POTHOLES, POTHOLES_CHUNKED

# what the job copies to --out: file name -> the step output it is
EXPORTS = {"potholes.parquet": "distresses.potholes", "distresses.parquet": "distresses.distresses",
           "potholes.laz": "distresses.cloud", "road.laz": "road_isolate.cloud",
           "plane_fits.parquet": "plane_fit.planes", "heatmap.png": "heatmap.heatmap"}
# shorthands some users know from the report's tools, written into the -p language
SHORTHANDS = {"units": "pointcloud_import.units", "crs": "pointcloud_import.crs", "method": "plane_fit.method",
              "tiling": "tiles.mode"}


def detect_potholes(session, cloud, params: dict | None = None) -> dict:
    """The pothole steps after the import, on a metric cloud (artifact or file); results by step name."""
    return pipelines.run(session, POTHOLES, {}, params, done={"pointcloud_import": pipelines.given(cloud=cloud)},
                         steps=POTHOLES.between(after="pointcloud_import"))


def shorthand_params(args) -> list[str]:
    return [f"{SHORTHANDS[k]}={getattr(args, k)}" for k in SHORTHANDS if getattr(args, k) is not None]


def chunk_params(args) -> list[str]:
    """--chunk-m / --overlap-m in the -p language (auto: the core length from the point density)."""
    if args.chunk_m is None:
        return []
    out = [f"chunk_split.chunk_m={0 if args.chunk_m == 'auto' else args.chunk_m}"]
    return out + ([f"chunk_split.overlap_m={args.overlap_m}"] if args.overlap_m is not None else [])


def chunked_params(pairs: list[str]) -> dict:
    """Params of the chunked pipeline; the import's (`pointcloud_import.X`) go to the split, which imports."""
    params = pipelines.parse_params((POTHOLES, POTHOLES_CHUNKED), pairs)
    params["chunk_split"] = {**params.pop("pointcloud_import", {}), **params.get("chunk_split", {})}
    return params


def cmd_potholes(args) -> int:
    import shutil

    from storage.runner import Session
    from storage.stage import StageError

    pairs = shorthand_params(args) + chunk_params(args) + args.param
    if args.chunk_m is None and args.overlap_m is not None:
        raise StageError("--overlap-m needs --chunk-m")
    params = chunked_params(pairs) if args.chunk_m is not None else pipelines.parse_params(POTHOLES, pairs)
    if not Path(args.input).is_file():
        raise StageError(f"{args.input}: {'is a folder, not a point cloud file' if Path(args.input).is_dir() else 'no such file'}")
    survey = args.survey or Path(args.input).stem
    with Session.open(requested_store(args), survey_id=survey, flow="potholes",
                      survey_meta={"source_path": str(args.input)}, replace_source=bool(args.survey or args.replace),
                      args={"input": str(args.input), "param": pairs}) as session:
        if args.chunk_m is not None:
            return chunked(session, args, params)
        results = pipelines.run(session, POTHOLES, {"input": Path(args.input)}, params)
        args.out.mkdir(parents=True, exist_ok=True)
        for filename, ref in EXPORTS.items():
            shutil.copyfile(pipelines.output(results, ref).path, args.out / filename)
        summary = session.summary()
    print(summary)
    imported, found = results["pointcloud_import"].metrics, results["potholes"].metrics
    print(f"units assumed: {imported.get('units_assumed')} ({imported.get('units_source')}); "
          f"CRS {imported.get('crs') or 'none'}; "
          f"road area {results['road_isolate'].metrics.get('road_area_m2', 0):.1f} m^2; "
          f"{results['distresses'].metrics.get('n_potholes')} pothole(s); rejected {found.get('n_rejected')}; "
          f"distresses {results['distresses'].metrics.get('n_distresses')}")
    print_warnings(session)
    print(f"wrote {', '.join(EXPORTS)} to {args.out}")
    return 0


def chunked(session, args, params: dict) -> int:
    """The chunked run: merged tables, the plan and each chunk's heatmap to --out."""
    import shutil

    res = pipelines.run_chunked(session, POTHOLES_CHUNKED, {"input": Path(args.input)}, params,
                                progress=lambda k, n: print(f"chunk {k}/{n} done", flush=True))
    args.out.mkdir(parents=True, exist_ok=True)
    for filename, art in (("potholes.parquet", res["merge"].outputs["potholes"]),
                          ("distresses.parquet", res["merge"].outputs["distresses"]),
                          ("chunk_plan.json", res["split"].outputs["plan"])):
        shutil.copyfile(art.path, args.out / filename)
    (args.out / "heatmaps").mkdir(exist_ok=True)
    for k, chunk in enumerate(res["chunks"]):
        shutil.copyfile(chunk["heatmap"].outputs["heatmap"].path, args.out / "heatmaps" / f"chunk_{k:03d}.png")
    split, merged = res["split"].metrics, res["merge"].metrics
    print(f"units assumed: {split.get('units_assumed')} ({split.get('units_source')}); CRS {split.get('crs') or 'none'}; "
          f"{split.get('n_points')} points in {split.get('n_chunks')} chunks of {split.get('core_m')} m "
          f"(+{params['chunk_split'].get('overlap_m', 'default')} m overlap) along {split.get('length_m')} m; "
          f"{merged.get('n_potholes')} pothole(s); distresses {merged.get('n_distresses')}")
    print_warnings(session)
    print(f"wrote potholes.parquet, distresses.parquet, chunk_plan.json, heatmaps/ to {args.out}")
    return 0


def print_warnings(session) -> None:
    for r in session.results:
        for w in r.warnings:
            print(f"warning ({r.stage}): {w}")


def crs_option(p) -> None:
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="coordinate reference system of the input (EPSG:32633, WKT; default: what the LAS/LAZ "
                        "names; none: drop it); gives lat/lon; = -p pointcloud_import.crs=...")


def register(subparsers) -> None:
    p = subparsers.add_parser("potholes", help="potholes from a road point cloud (LAS/LAZ/PLY/PCD)",
                              description=__doc__, epilog=pipelines.params_pointer(POTHOLES))
    p.add_argument("input", type=Path, help="road point cloud: .las .laz .ply .pcd")
    p.add_argument("--out", type=Path, required=True, help="folder for " + ", ".join(EXPORTS))
    p.add_argument("--units", default=None, choices=["auto", "m", "cm", "mm", "ft", "us-ft"],
                   help="unit of the input coordinates (default auto: LAS header, else point spacing); "
                        "= -p pointcloud_import.units=...")
    crs_option(p)
    p.add_argument("--method", default=None, choices=["msac", "report", "open3d"],
                   help="plane fit: our MSAC (default), the report's pcfitplane-twice procedure, or Open3D; "
                        "= -p plane_fit.method=...")
    p.add_argument("--tiling", default=None, choices=["static", "sliding"], help="= -p tiles.mode=...")
    p.add_argument("--survey", default=None, help="survey id (default: the input's file name; a different file "
                                                   "under an existing id is refused unless --survey or --replace)")
    p.add_argument("--replace", action="store_true", help="let this file replace the source of the survey of that id")
    p.add_argument("--chunk-m", default=None, metavar="M|auto",
                   help="a long drive (LAS/LAZ): stream it in chunks of M metres along the road (auto: from the point "
                        "density), run each, merge; memory is one chunk's; = -p chunk_split.chunk_m=...")
    p.add_argument("--overlap-m", default=None, type=float, metavar="M",
                   help="with --chunk-m: chunks overlap by this much each side (default 6; more than the largest "
                        "pothole and its surroundings); = -p chunk_split.overlap_m=...")
    param_option(p, "E.g. -p tiles.length_m=3 -p plane_fit.max_distance_m=0.071.")
    store_option(p)
    p.set_defaults(func=cmd_potholes)
