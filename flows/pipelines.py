"""Each pipeline declared once, as data: ordered steps, each a stage and the outputs it reads.

An input is `"step.output"` (an earlier step's output) or `"$source"` (a file the caller hands in).
The jobs run these declarations (`run`), the Makefile's per-stage targets are generated from them
(`python -m flows.pipelines make-rules`), and the tests use them, so the wiring exists once.
Stages are imported only when a step runs: reading a declaration costs nothing.

    roadhealth pipelines [PIPELINE]      the steps, their inputs and every stage param with its default
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from storage.errors import StageError


@dataclass(frozen=True)
class Step:
    """One stage of a pipeline; the step's name is the stage's module name (= the stage's name)."""

    module: str  # e.g. "stages.potholes.clean"
    inputs: Mapping[str, str] = field(default_factory=dict)  # stage input -> "step.output" | "$source"
    when_given: str = ""  # run only when this source is given (e.g. sign_eval needs the truth)

    @property
    def name(self) -> str:
        return self.module.rsplit(".", 1)[1]

    def stage(self):
        return importlib.import_module(self.module).STAGE


@dataclass(frozen=True)
class Pipeline:
    name: str
    doc: str
    steps: tuple[Step, ...]
    defaults: Mapping[str, str] = field(default_factory=dict)  # source -> "module:ATTR", a file shipped with us

    @property
    def sources(self) -> tuple[str, ...]:
        """The files a caller hands in, in order of first use."""
        refs = [ref[1:] for s in self.steps for ref in s.inputs.values() if ref.startswith("$")]
        return tuple(dict.fromkeys(refs))

    def step(self, name: str) -> Step:
        for s in self.steps:
            if s.name == name:
                return s
        raise StageError(f"{self.name}: no step {name!r}; steps: {', '.join(s.name for s in self.steps)}")

    def between(self, after: str | None = None, until: str | None = None) -> tuple[Step, ...]:
        """The steps after `after` (exclusive) up to `until` (inclusive)."""
        names = [s.name for s in self.steps]
        lo = names.index(self.step(after).name) + 1 if after else 0
        hi = names.index(self.step(until).name) + 1 if until else len(names)
        return self.steps[lo:hi]


def _pothole_steps(cloud: str, cameras: str | None = None) -> tuple[Step, ...]:
    """The pothole chain on a metric cloud; `cameras` (a metric camera table) gives the road's axis."""
    road = {"cloud": "road_isolate.cloud", "transform": "level.transform"}
    return (
        Step("stages.potholes.clean", {"cloud": cloud}),
        Step("stages.potholes.level", {"cloud": "clean.cloud", **({"cameras": cameras} if cameras else {})}),
        Step("stages.potholes.road_isolate", {"cloud": "clean.cloud", "transform": "level.transform"}),
        Step("stages.potholes.tiles", road),
        Step("stages.potholes.plane_fit", {**road, "tiles": "tiles.tiles"}),
        Step("stages.potholes.potholes", {**road, "tiles": "tiles.tiles", "planes": "plane_fit.planes"}),
        Step("stages.potholes.distresses", {"grid": "potholes.grid", "potholes": "potholes.potholes",
                                            "transform": "level.transform", "cloud": "potholes.cloud"}),
        Step("stages.potholes.heatmap", {"grid": "potholes.grid", "potholes": "distresses.potholes",
                                         "distresses": "distresses.distresses"}),
    )


POTHOLES = Pipeline(
    "potholes", "a road point cloud (LAS/LAZ/PLY/PCD) -> measured potholes and a heatmap",
    (Step("stages.potholes.pointcloud_import", {"source": "$input"}), *_pothole_steps("pointcloud_import.cloud")))

SURVEY = Pipeline(
    "survey", "a survey drive (video, frames or MCAP + drive.json) -> metric dense cloud -> potholes",
    (Step("stages.survey.ingest", {"drive": "$drive"}),
     Step("stages.survey.sfm", {"frames": "ingest.frames"}),
     Step("stages.survey.dense", {"frames": "ingest.frames", "cameras": "sfm.cameras", "sparse": "sfm.sparse"}),
     Step("stages.survey.scale", {"cloud": "dense.cloud", "cameras": "sfm.cameras", "frames": "ingest.frames"}),
     *_pothole_steps("scale.cloud", cameras="scale.cameras"),
     Step("stages.survey.pothole_views", {"potholes": "distresses.potholes", "cameras": "scale.cameras",
                                          "frames": "ingest.frames"})))

SIGNS = Pipeline(
    "signs", "KITTI-layout stereo frames -> traffic signs as 3D boxes",
    (Step("stages.signs.stereo_depth", {"stereo": "$stereo", "model": "$depth_model"}),
     Step("stages.signs.sign_detect", {"stereo": "$stereo", "detections": "$detections", "model": "$detector_model"}),
     Step("stages.signs.sign_mask", {"stereo": "$stereo", "detections": "sign_detect.detections"}),
     Step("stages.signs.sign_project", {"stereo": "$stereo", "depth": "stereo_depth.depth",
                                        "masks": "sign_mask.masks"}),
     Step("stages.signs.rln", {"stereo": "$stereo", "depth": "stereo_depth.depth", "boxes": "sign_project.boxes",
                               "model": "$rln_model"}),
     Step("stages.signs.sign_refine", {"stereo": "$stereo", "boxes": "rln.boxes", "depth": "stereo_depth.depth",
                                       "masks": "sign_mask.masks"}),
     Step("stages.signs.sign_eval", {"boxes": "sign_refine.boxes", "gt": "$gt"}, when_given="gt"),
     Step("stages.signs.sign_inventory", {"boxes": "sign_refine.boxes", "poses": "$poses", "stereo": "$stereo"},
          when_given="poses")),
    defaults={"rln_model": "stages.signs.rln:DEFAULT_WEIGHTS",  # detector_model: the default detector's (verifier)
              "detector_model": "stages.signs.sign_detect:DEFAULT_WEIGHTS"})

DETECT = Pipeline(
    "detect", "a folder of photos (JPEG/PNG, no calibration) -> traffic-sign boxes and annotated images",
    (Step("stages.signs.detect_images", {"images": "$images", "model": "$detector_model"}),),
    defaults={"detector_model": "stages.signs.sign_detect:VERIFIER_WEIGHTS"})

COMPARE = Pipeline(
    "compare", "two surveys' pothole tables of one route -> matched potholes (tracks and growth)",
    (Step("stages.potholes.pothole_match", {"previous": "$previous", "current": "$current"}),
     Step("stages.potholes.distress_match", {"previous": "$previous_distresses", "current": "$current_distresses",
                                             "matches": "pothole_match.matches"}, when_given="current_distresses")))

SIGN_COMPARE = Pipeline(
    "sign_compare", "two surveys' sign inventories of one route -> kept, moved, missing and new signs",
    (Step("stages.signs.sign_match", {"previous": "$previous", "current": "$current"}),))

PIPELINES = {p.name: p for p in (POTHOLES, SURVEY, SIGNS, DETECT, COMPARE, SIGN_COMPARE)}


@dataclass(frozen=True)
class Chunked:
    """A pipeline over a cloud too long to hold at once: `split` streams the source into overlapping chunks
    along the road (output `plan`, and one cloud per chunk, the outputs the plan names); `each` runs on
    every chunk, the chunk's cloud standing for the output `chunk` (of a step `each` does not have);
    `merge` reads the plan and, for chunk k, each `per_chunk` output "step.NAME" as input NAME_<k:03d>."""

    name: str
    doc: str
    split: Step
    each: tuple[Step, ...]
    chunk: str
    per_chunk: tuple[str, ...]
    merge: Step

    @property
    def steps(self) -> tuple[Step, ...]:
        return (self.split, *self.each, self.merge)


POTHOLES_CHUNKED = Chunked(
    "potholes-chunked", "a long road cloud (LAS/LAZ, streamed) -> chunks along the road -> the pothole chain on "
    "each -> one potholes and distresses table (`roadhealth potholes FILE --chunk-m M`)",
    split=Step("stages.potholes.chunk_split", {"source": "$input"}),
    each=POTHOLES.between(after="pointcloud_import"), chunk="pointcloud_import.cloud",
    per_chunk=("distresses.potholes", "distresses.distresses"),
    merge=Step("stages.potholes.chunk_merge", {"plan": "chunk_split.plan"}))


# ---------------------------------------------------------------------------------------- params
def parse_params(pipelines: tuple[Pipeline, ...] | Pipeline, pairs: list[str]) -> dict[str, dict[str, str]]:
    """`-p STAGE.KEY=VALUE` pairs -> {stage: {key: value}}, each key and value checked by its stage."""
    pipelines = pipelines if isinstance(pipelines, tuple) else (pipelines,)
    steps = {s.name: s for p in pipelines for s in p.steps}
    out: dict[str, dict[str, str]] = {}
    for kv in pairs:
        key, sep, value = kv.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not sep or not dot or stage not in steps:
            raise StageError(f"-p expects STAGE.KEY=VALUE with STAGE one of {', '.join(steps)}; got {kv!r}")
        out.setdefault(stage, {})[name] = value.strip()
    for stage, overrides in out.items():
        steps[stage].stage().make_params(overrides)  # an unknown key or a bad value fails here, before any work
    return out


def params_help(pipeline: Pipeline) -> str:
    """Every step's params with their defaults, for a job's --help."""
    lines = [f"stage params (-p STAGE.KEY=VALUE) of the {pipeline.name} pipeline:"]
    for s in pipeline.steps:
        fields = dataclasses.fields(s.stage().params)
        lines.append(f"  {s.name}: " + ", ".join(f"{f.name}={_default(f)}" for f in fields))
    return "\n".join(lines)


def params_pointer(pipeline: Pipeline) -> str:
    """What a job's --help says without importing the stages (so --help answers at once)."""
    return (f"stages: {' -> '.join(s.name for s in pipeline.steps)}. Override any stage parameter with "
            f"-p STAGE.KEY=VALUE; `roadhealth pipelines {pipeline.name}` lists them with their defaults.")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else "?"


# ---------------------------------------------------------------------------------------- running
def run(session, pipeline: Pipeline, sources: Mapping[str, Any], params: Mapping[str, Any] | None = None,
        done: Mapping[str, Any] | None = None, steps: tuple[Step, ...] | None = None) -> dict:
    """Run the pipeline's steps (all, or `steps`, e.g. `pipeline.between(...)`) through `session`.

    `sources` maps source names to files or artifacts (None or absent: not given, or the
    pipeline's shipped default); `params` maps a step to its params object or a dict of
    overrides; `done` holds the results of earlier steps. Returns every step's result by step
    name, `done`'s included.
    """
    params = params or {}
    sources = {**default_sources(pipeline), **{k: v for k, v in sources.items() if v is not None}}
    results = dict(done or {})
    for step in steps if steps is not None else pipeline.steps:
        if step.when_given and step.when_given not in sources:
            continue
        stage = step.stage()
        inputs = {}
        for name, ref in step.inputs.items():
            value = resolve(ref, sources, results)
            if value is None:
                if name in stage.optional_inputs:
                    continue
                raise StageError(f"{pipeline.name}: step {step.name} needs {ref.lstrip('$')} (input {name!r})")
            inputs[name] = value
        results[step.name] = session.run(stage, stage_params(stage, params.get(step.name)), inputs)
    return results


def stage_params(stage, given):
    """A step's params: the object given, or the stage's defaults with the overrides given (a dict)."""
    return given if isinstance(given, stage.params) else stage.make_params(given or {})


def run_chunked(session, chunked: Chunked, sources: Mapping[str, Any], params: Mapping[str, Any] | None = None,
                progress=None) -> dict:
    """Split, run `each` on every chunk (serially: memory is one chunk's), merge. Each chunk's steps log
    under `chunks/<k>` of the recording, their clouds decimated. Returns {"split": result, "chunks": [each
    chunk's results by step name], "merge": result}."""
    import json

    params = params or {}
    split = run(session, Pipeline(chunked.name, chunked.doc, (chunked.split,)), sources, params)[chunked.split.name]
    plan = json.loads(Path(split.outputs["plan"].path).read_text())
    step, _, name = chunked.chunk.partition(".")
    each = Pipeline(chunked.name, chunked.doc, chunked.each)
    merge_inputs, chunks = {}, []
    for c in plan["chunks"]:
        with session.recording_under(f"chunks/{c['chunk']:03d}"):
            res = run(session, each, {}, params, done={step: given(**{name: split.outputs[c["output"]]})})
        for ref in chunked.per_chunk:
            merge_inputs[f"{ref.partition('.')[2]}_{c['chunk']:03d}"] = output(res, ref)
        chunks.append({k: v for k, v in res.items() if k != step})
        if progress:
            progress(c["chunk"] + 1, len(plan["chunks"]))
    merge = chunked.merge.stage()
    inputs = {n: resolve(ref, sources, {chunked.split.name: split}) for n, ref in chunked.merge.inputs.items()}
    result = session.run(merge, stage_params(merge, params.get(chunked.merge.name)), {**inputs, **merge_inputs})
    return {"split": split, "chunks": chunks, "merge": result}


class PlainRunner:
    """Runs steps without a store, each step's outputs in `outdir/<step>/`: for tests and one-offs."""

    def __init__(self, outdir: Path):
        self.outdir = Path(outdir)

    def run(self, stage, params, inputs):
        from storage.stage import run_plain

        return run_plain(stage, params, inputs, self.outdir / stage.name)


def default_sources(pipeline: Pipeline) -> dict[str, Path]:
    """The shipped files a pipeline uses when the caller gives none (and that exist)."""
    out = {}
    for name, ref in pipeline.defaults.items():
        module, _, attr = ref.partition(":")
        path = Path(getattr(importlib.import_module(module), attr))
        if path.is_file():
            out[name] = path
    return out


def given(**outputs) -> SimpleNamespace:
    """An earlier step's result made of artifacts or files the caller already has (for `done`)."""
    return SimpleNamespace(outputs=outputs)


def output(results: Mapping[str, Any], ref: str):
    """The artifact `"step.output"` of a run's results."""
    step, _, name = ref.partition(".")
    return results[step].outputs[name]


def resolve(ref: str, sources: Mapping[str, Any], results: Mapping[str, Any]):
    """The artifact or file a step input names, None when its source was not given."""
    if ref.startswith("$"):
        return sources.get(ref[1:])
    step, _, output = ref.partition(".")
    if step not in results:
        raise StageError(f"input {ref}: step {step} has not run")
    return results[step].outputs[output]


# ---------------------------------------------------------------------------------------- Make
def make_rules() -> str:
    """Make rules for every pipeline: one file target per step, depending on the steps it reads.

    `$(MK)/<pipeline>/<step>.out` lists the step's artifacts; Make reruns a step when an input's
    .out, a source file or the step's own -p params change; the runner skips it when its cache key
    is unchanged, so `make survey` and `roadhealth survey` share every cached run.
    """
    lines = ["# generated by `python -m flows.pipelines make-rules` from flows/pipelines.py: do not edit", ""]
    for p in PIPELINES.values():
        out = f"$(MK)/{p.name}"
        for s in p.steps:
            deps = [f"{out}/{ref.split('.')[0]}.out" for ref in s.inputs.values() if not ref.startswith("$")]
            deps += [f"$({ref[1:].upper()})" for ref in s.inputs.values() if ref.startswith("$")]
            deps = list(dict.fromkeys(deps)) + [f"$(MK)/params.{s.name}"]
            lines.append(f"{out}/{s.name}.out: {' '.join(deps)} | setup")
            lines.append(f"\t$(call run_step,{p.name},{s.name})")
        lines.append(f"SOURCES_{p.name} = " + " ".join(f"--source {n}=$({n.upper()})" for n in p.sources))
        lines.append(f"{p.name}: " + " ".join(f"{out}/{s.name}.out" for s in p.steps))  # every step: a leaf too
        lines.append("\t@cat $(lastword $^)")
        lines.append("")
    lines.append(f".PHONY: {' '.join(PIPELINES)}")
    return "\n".join(lines) + "\n"


def read_outs(folder: Path) -> dict[str, str]:
    """`step.output` -> path from the .out files Make keeps for earlier steps."""
    refs = {}
    for out in sorted(folder.glob("*.out")):
        for line in out.read_text().splitlines():
            name, sep, path = line.partition("\t")
            if sep:
                refs[f"{out.stem}.{name}"] = path
    return refs


def cmd_step(args) -> int:
    """One step of a pipeline, its inputs read from earlier steps' .out files (what Make calls)."""
    from storage.runner import Session

    pipeline = PIPELINES[args.pipeline]
    step = pipeline.step(args.step)
    sources = {name: Path(value) for name, _, value in (kv.partition("=") for kv in args.source) if value}
    for name, path in sources.items():
        if not path.exists():
            raise StageError(f"{name.upper()}={path}: no such file or folder")
    optional = step.stage().optional_inputs
    for name, ref in step.inputs.items():
        if ref.startswith("$") and name not in optional and ref[1:] not in sources and not step.when_given:
            raise StageError(f"make {pipeline.name}: give {ref[1:].upper()}=PATH (and SURVEY=id STORE=dir)")
    done: dict[str, SimpleNamespace] = {}
    for ref, path in read_outs(args.outs).items():
        name, _, out_name = ref.partition(".")
        done.setdefault(name, given()).outputs[out_name] = Path(path)
    params = parse_params(pipeline, args.param)
    with Session.open(args.store, survey_id=args.survey, flow=f"make-{pipeline.name}",
                      args={"step": step.name, "param": args.param}) as session:
        res = run(session, pipeline, sources, params, done=done, steps=(step,))
    if step.name in res:
        for name, art in res[step.name].outputs.items():
            print(f"{name}\t{art.path}")
        print(f"{step.name}: run {res[step.name].run_id} ({res[step.name].status})", file=sys.stderr)
    return 0


def show(names: list[str]) -> str:
    known = {**PIPELINES, POTHOLES_CHUNKED.name: POTHOLES_CHUNKED}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise StageError(f"no pipeline {unknown[0]!r}; have {', '.join(known)}")
    lines = []
    for p in [known[n] for n in names] or known.values():
        lines.append(f"{p.name}: {p.doc}")
        each = p.each if isinstance(p, Chunked) else ()
        for s in p.steps:
            per_chunk = (f"   (per chunk{', its cloud as ' + p.chunk if s is each[0] else ''})" if s in each
                         else f"   (+ {', '.join(r.partition('.')[2] + '_<k>' for r in p.per_chunk)} of every chunk)"
                         if isinstance(p, Chunked) and s is p.merge else "")
            lines.append(f"  {s.name:<18} {', '.join(f'{k}<-{v}' for k, v in s.inputs.items())}"
                         + (f"   (only with {s.when_given})" if s.when_given else "") + per_chunk)
        lines.append(params_help(p) + "\n")
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser("pipelines", help="the declared pipelines: steps, inputs, and every stage param",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", nargs="*", metavar="PIPELINE", help=", ".join(PIPELINES) + " (default: all)")
    p.set_defaults(func=lambda args: print(show(args.name)))


def main(argv: list[str] | None = None) -> int:
    from storage.errors import user_errors

    ap = argparse.ArgumentParser(prog="python -m flows.pipelines", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    show_p = sub.add_parser("show", help="the steps of each pipeline, their inputs and params")
    show_p.add_argument("pipeline", nargs="*", metavar="PIPELINE")
    sub.add_parser("make-rules", help="print the Makefile rules generated from the declarations")
    step = sub.add_parser("step", help="run one step, its inputs from earlier steps' .out files (for Make)")
    step.add_argument("pipeline", choices=list(PIPELINES))
    step.add_argument("step")
    step.add_argument("--store", type=Path, required=True)
    step.add_argument("--survey", required=True)
    step.add_argument("--outs", type=Path, required=True, help="folder of the earlier steps' .out files")
    step.add_argument("--source", action="append", default=[], metavar="NAME=PATH")
    step.add_argument("-p", "--param", action="append", default=[], metavar="STAGE.KEY=VALUE")
    args = ap.parse_args(argv)
    with user_errors() as status:
        if args.command == "make-rules":
            sys.stdout.write(make_rules())
        elif args.command == "show":
            print(show(args.pipeline))
        else:
            status.code = cmd_step(args)
    return status.code


if __name__ == "__main__":
    sys.exit(main())
