"""`roadhealth synth ...`: synthetic survey drives with exact ground truth.

  synth road   --out DIR   one survey: cloud.laz, truth_potholes.parquet, truth_heightfield.npz (+ truth_links)
  synth repeat --out DIR   the same road twice: DIR/survey_a (first), DIR/survey_b (weeks later, with
                           truth_links.parquet linking its potholes to survey_a's)
  synth drive  ...         rendered video / MCAP / drive folder (stages.synth.drive; added beside these)

Each sub-command is one `add_<name>(subparsers)` function below; SUBCOMMANDS lists them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _cloud_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--length", type=float, default=60.0, help="road length (m)")
    p.add_argument("--width", type=float, default=7.0, help="carriageway width (m)")
    p.add_argument("--lanes", type=int, default=2)
    p.add_argument("--potholes", type=int, default=8, help="number of true potholes")
    p.add_argument("--water", type=int, default=1, help="how many potholes hold standing water")
    p.add_argument("--water-mode", choices=("surface", "hole"), default="surface",
                   help="water in the cloud: a flat surface or no points")
    p.add_argument("--points", type=int, default=2_000_000, help="about this many points (photogrammetry)")
    p.add_argument("--sensor", choices=("photogrammetry", "lidar"), default="photogrammetry")
    p.add_argument("--noise", type=float, default=0.003, help="Gaussian noise sigma (m)")
    p.add_argument("--noise-growth", type=float, default=0.0,
                   help="sigma grows by this fraction per metre of lateral distance from the drive")
    p.add_argument("--outliers", type=float, default=0.01, help="outlier fraction")
    p.add_argument("--frame", choices=("world", "local", "sfm"), default="world",
                   help="world; local: random yaw and origin, z up; sfm: arbitrary rotation and origin")
    p.add_argument("--scale", type=float, default=1.0, help="similarity scale of the cloud frame (1: metric)")
    p.add_argument("--units", choices=("m", "cm", "mm", "ft"), default="m")
    p.add_argument("--heightfield-res", type=float, default=0.02, help="truth raster cell (m)")


def _params(args: argparse.Namespace, **over):
    from stages.synth import synth_cloud

    return synth_cloud.SynthCloudParams(
        seed=args.seed, length_m=args.length, width_m=args.width, lanes=args.lanes, n_potholes=args.potholes,
        n_water=args.water, water=args.water_mode, n_points=args.points, sensor=args.sensor, noise_m=args.noise,
        noise_growth_per_m=args.noise_growth,
        outlier_fraction=args.outliers, frame=args.frame, scale=args.scale, units=args.units,
        heightfield_res_m=args.heightfield_res, **over)


def _run(params, out: Path) -> None:
    from stages.synth import synth_cloud
    from storage.stage import run_plain

    io = run_plain(synth_cloud.STAGE, params, {}, out)
    secs = io.metrics["seconds"]
    print(f"{out}: {io.metrics['n_points']} points, {io.metrics['n_potholes']} potholes "
          f"({io.metrics['n_features']} truth features); seconds {json.dumps({k: round(v, 2) for k, v in secs.items()})}")


def cmd_road(args: argparse.Namespace) -> int:
    _run(_params(args), args.out)
    return 0


def cmd_repeat(args: argparse.Namespace) -> int:
    _run(_params(args), args.out / "survey_a")
    _run(_params(args, weeks_later=args.weeks, repeat_seed=args.repeat_seed), args.out / "survey_b")
    print(f"truth links: {args.out / 'survey_b' / 'truth_links.parquet'}")
    return 0


def add_road(sub) -> None:
    p = sub.add_parser("road", help="one synthetic road survey as a point cloud with exact truth")
    _cloud_args(p)
    p.set_defaults(func=cmd_road)


def add_repeat(sub) -> None:
    p = sub.add_parser("repeat", help="the same road surveyed twice, weeks apart, with growth truth")
    _cloud_args(p)
    p.add_argument("--weeks", type=float, default=6.0, help="weeks between the surveys")
    p.add_argument("--repeat-seed", type=int, default=1, help="seed of the change between the surveys")
    p.set_defaults(func=cmd_repeat)


RENDER_OPTIONS = {"width": int, "height": int, "fps": float, "duration_s": float, "speed_mps": float,
                  "camera_height_m": float, "pitch_deg": float, "lateral_offset_m": float, "hfov_deg": float}


def add_drive(sub) -> None:
    """`synth drive --out DIR`: a rendered survey drive folder (video, MCAP, GNSS, poses, truth)."""
    p = sub.add_parser("drive", help="a rendered survey drive folder: video.mp4, drive.mcap, gnss.csv, truth",
                       epilog="Render options left out keep stages.synth.render.RenderParams' defaults.")
    p.add_argument("--out", type=Path, required=True, help="drive folder to write")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--survey-id", default=None, help="default: the generator's")
    for name, kind in RENDER_OPTIONS.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None)
    p.add_argument("--no-mcap", action="store_true", help="skip drive.mcap")
    p.set_defaults(func=cmd_drive)


def cmd_drive(args: argparse.Namespace) -> int:
    from stages.synth.drive import DriveParams, road_for, write_drive
    from stages.synth.render import RenderParams
    from stages.synth.road import make_road

    render = RenderParams(**{k: getattr(args, k) for k in RENDER_OPTIONS if getattr(args, k) is not None},
                          seed=args.seed)
    drive = DriveParams(write_mcap=not args.no_mcap, render=render,
                        **({"survey_id": args.survey_id} if args.survey_id else {}))
    timings = write_drive(make_road(road_for(render, seed=args.seed)), args.out, drive)
    print(json.dumps({"out": str(args.out), **{k: round(v, 2) for k, v in timings.items()}}))
    return 0


SUBCOMMANDS = (add_road, add_repeat, add_drive)


def register(subparsers) -> None:
    p = subparsers.add_parser("synth", help="generate synthetic survey drives with exact ground truth")
    sub = p.add_subparsers(dest="synth_command", metavar="KIND", required=True)
    for add in SUBCOMMANDS:
        add(sub)
