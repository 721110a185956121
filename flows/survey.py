"""`roadhealth survey DRIVE_DIR`: one survey drive -> keyframes -> SfM -> dense -> metric cloud -> potholes.

Every step is a stage run through the Session, so a finished stage is cached by its inputs,
params and code: a killed or failed run, started again, resumes after the last finished stage.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

from flows.potholes import PotholeOptions, detect_potholes
from stages.potholes import potholes as pothole_detect
from stages.potholes import road_isolate
from stages.survey import dense, ingest, scale, sfm
from storage.runner import Session
from storage.stage import StageError


@dataclass
class SurveyOptions:
    ingest: ingest.IngestParams = field(default_factory=ingest.IngestParams)
    sfm: sfm.SfmParams = field(default_factory=sfm.SfmParams)
    dense: dense.DenseParams = field(default_factory=dense.DenseParams)
    scale: scale.ScaleParams = field(default_factory=scale.ScaleParams)
    metric: bool = True  # False: stop after the dense cloud (no camera height, no GNSS)
    potholes: bool = True
    detection: PotholeOptions = field(default_factory=PotholeOptions)  # the pothole stages' options


def drive_metadata(drive: Path) -> dict:
    """drive.json of a drive folder (or beside a video/MCAP file), {} when there is none."""
    folder = drive if drive.is_dir() else drive.parent
    path = folder / "drive.json"
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise StageError(f"{path}: not valid JSON ({exc})") from None


def run_survey(session: Session, drive: Path, o: SurveyOptions, meta: dict | None = None) -> dict:
    """The survey stages on one drive; returns the results by stage name (and pothole artifacts)."""
    meta = meta if meta is not None else drive_metadata(drive)
    results = {}
    results["ingest"] = session.run(ingest.STAGE, o.ingest, {"drive": drive})
    frames = results["ingest"].outputs["frames"]
    results["sfm"] = session.run(sfm.STAGE, o.sfm, {"frames": frames})
    cameras, sparse = results["sfm"].outputs["cameras"], results["sfm"].outputs["sparse"]
    results["dense"] = session.run(dense.STAGE, o.dense, {"frames": frames, "cameras": cameras, "sparse": sparse})
    if not o.metric:
        return results
    context = {"camera_height_m": meta["camera_height_m"]} if meta.get("camera_height_m") else None
    results["scale"] = session.run(scale.STAGE, o.scale, {"cloud": results["dense"].outputs["cloud"],
                                                          "cameras": cameras, "frames": frames}, context=context)
    if o.potholes:
        from storage.tables import read_rows

        metric_cams = read_rows(results["scale"].outputs["cameras"].path)
        trajectory = [[r["cx"], r["cy"]] for r in metric_cams]
        results["potholes"] = detect_potholes(session, results["scale"].outputs["cloud"], o.detection,
                                              context={"trajectory_xy": trajectory})
    return results


def _apply_overrides(o: SurveyOptions, pairs: list[str]) -> SurveyOptions:
    """-p stage.key=value overrides on the default params, checked by each stage's own params."""
    modules = {"ingest": ingest, "sfm": sfm, "dense": dense, "scale": scale, "road_isolate": road_isolate,
               "potholes": pothole_detect}
    by_stage: dict[str, dict] = {}
    for kv in pairs:
        key, sep, value = kv.partition("=")
        stage_name, dot, name = key.partition(".")
        if not sep or not dot or stage_name not in modules:
            raise StageError(f"--param expects STAGE.KEY=VALUE with STAGE in {', '.join(modules)}; got {kv!r}")
        by_stage.setdefault(stage_name, {})[name] = value
    for stage_name, overrides in by_stage.items():
        params = modules[stage_name].STAGE.make_params(overrides)  # checks every key and value
        if stage_name == "potholes":  # PotholeOptions carries PotholeParams overrides as a dict
            o.detection = replace(o.detection, potholes={**o.detection.potholes, **overrides})
        elif stage_name == "road_isolate":
            o.detection = replace(o.detection, road=params)
        else:
            setattr(o, stage_name, params)
    return o


def cmd_survey(args: argparse.Namespace) -> int:
    drive = Path(args.drive)
    if not drive.exists():
        raise StageError(f"{drive}: no such drive folder or file")
    meta = drive_metadata(drive)
    survey_id = args.survey or meta.get("survey_id") or drive.stem
    survey_meta = {k: meta[k] for k in ("route_id", "survey_date", "camera_height_m") if k in meta}
    o = _apply_overrides(SurveyOptions(potholes=not args.no_potholes), args.param)
    with Session.open(args.store, survey_id=survey_id, survey_meta=survey_meta, flow="survey",
                      args={"drive": str(drive), "param": args.param}) as session:
        results = run_survey(session, drive, o, meta)
        print(session.summary())
    for name in ("ingest", "sfm", "dense", "scale"):
        r = results[name]
        shown = {k: v for k, v in r.metrics.items() if not isinstance(v, list | dict)}
        print(f"{name:7s} {r.status:6s} {r.seconds:7.1f} s  {json.dumps(shown)}")
    if "potholes" in results:
        print(f"potholes: {results['potholes']['potholes'].path}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("survey", help="reconstruct a survey drive (video, frames or MCAP) and find potholes")
    p.add_argument("drive", help="drive folder (drive.json + video.mp4 | drive.mcap | frames/), a video or an MCAP")
    p.add_argument("--survey", help="survey id (default: drive.json survey_id or the folder name)")
    p.add_argument("--param", "-p", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override a stage parameter, e.g. -p dense.n_planes=64")
    p.add_argument("--no-potholes", action="store_true", help="stop after the metric dense cloud")
    p.set_defaults(func=cmd_survey)
