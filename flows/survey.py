"""`roadhealth survey DRIVE`: one survey drive -> keyframes -> SfM -> dense -> metric cloud -> potholes.

The `survey` pipeline: every step a stage run through the Session, so a finished stage is cached
by its inputs, params and code, and a killed or failed run, started again, resumes after the
last finished stage.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows import pipelines
from flows.cli import param_option, store_option
from flows.pipelines import SURVEY

# what a bare video needs to say about its camera, as shorthands written into the -p language
# (the camera height scales the cloud, and with GNSS gives SfM the focal length of a level camera)
SHORTHANDS = {"camera_height": ("scale.camera_height_m", "sfm.camera_height_m"),
              "camera_pitch": ("sfm.camera_pitch_deg",), "focal_px": ("sfm.focal_px",)}


def shorthand_params(args) -> list[str]:
    return [f"{key}={getattr(args, k)}" for k in SHORTHANDS if getattr(args, k, None) is not None
            for key in SHORTHANDS[k]]


def run_survey(session, drive: Path, params: dict | None = None, until: str | None = None) -> dict:
    """The survey pipeline on one drive (up to `until`); results by step name."""
    return pipelines.run(session, SURVEY, {"drive": drive}, params, steps=SURVEY.between(until=until))


def cmd_survey(args: argparse.Namespace) -> int:
    from storage.drive import read_drive
    from storage.runner import Session

    drive = read_drive(Path(args.drive))
    given = shorthand_params(args) + args.param
    params = pipelines.parse_params(SURVEY, given)
    survey_id = args.survey or drive.survey_id or Path(args.drive).stem
    with Session.open(args.store, survey_id=survey_id, survey_meta=drive.survey_meta(), flow="survey",
                      args={"drive": str(args.drive), "param": given},
                      replace_source=bool(args.survey or drive.survey_id or args.replace)) as session:
        results = run_survey(session, Path(args.drive), params, until="scale" if args.no_potholes else None)
        print(session.summary())
    for name in ("ingest", "sfm", "dense", "scale"):
        r = results[name]
        shown = {k: v for k, v in r.metrics.items() if not isinstance(v, list | dict)}
        print(f"{name:7s} {r.status:6s} {r.seconds:7.1f} s  {json.dumps(shown)}")
    if "distresses" in results:
        print(f"potholes: {results['distresses'].outputs['potholes'].path}")
        print(f"distresses: {results['distresses'].outputs['distresses'].path}")
    if "pothole_views" in results:
        print(f"evidence: {results['pothole_views'].outputs['evidence'].path} (each pothole on its nearest keyframe)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("survey", help="reconstruct a survey drive (video, frames or MCAP) and find potholes",
                              description=__doc__, epilog=pipelines.params_pointer(SURVEY))
    p.add_argument("drive", help="drive folder (drive.json + video.mp4 | drive.mcap | frames/), a video or an MCAP; "
                                 "the folder format is in the README")
    p.add_argument("--survey", help="survey id (default: drive.json survey_id or the folder name; another video "
                                    "under an id taken from the folder name is refused unless --survey or --replace)")
    p.add_argument("--replace", action="store_true", help="let this drive replace the source of the survey of that id")
    p.add_argument("--camera-height", type=float, default=None, metavar="M",
                   help="camera height above the road in metres: the metric scale of a bare video "
                        "(= -p scale.camera_height_m=M -p sfm.camera_height_m=M; default drive.json camera_height_m); "
                        "with GNSS it gives a level camera's focal length")
    p.add_argument("--camera-pitch", type=float, default=None, metavar="DEG",
                   help="mounting pitch in degrees to the road, negative looks down (-15: the optical axis 15 "
                        "degrees below the road ahead); with GNSS and a focal length it gives SfM its initial poses, "
                        "without a focal length (5 degrees or more) the focal length "
                        "(= -p sfm.camera_pitch_deg=DEG; default drive.json camera_pitch_deg)")
    p.add_argument("--focal-px", type=float, default=None, metavar="F",
                   help="focal length in pixels of the video as decoded, principal point at the picture's centre "
                        "(= -p sfm.focal_px=F; default drive.json intrinsics, else estimated by SfM)")
    param_option(p, "E.g. -p dense.depth_width=320 -p scale.camera_height_m=1.2.")
    p.add_argument("--no-potholes", action="store_true", help="stop after the metric dense cloud")
    store_option(p)
    p.set_defaults(func=cmd_survey)
