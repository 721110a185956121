"""The command line of one stage, `python -m stages.<package>.<module>`: on files, or through a store.

It sits above the runner (it opens a `Session` for --store), so the stage contract in
`storage.stage` needs neither the runner nor the catalog.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from storage.provenance import module_name
from storage.runner import Session
from storage.stage import Stage, StageError, run_plain


def stage_main(stage: Stage, argv: list[str] | None = None) -> int:
    """`python -m stages.<package>.<module>`: run one stage on files, through the store when --store is given."""
    prog = f"python -m {module_name(stage.fn.__module__)}"
    parser = argparse.ArgumentParser(prog=prog, description=stage.doc or stage.fn.__doc__)
    for name in stage.inputs + stage.optional_inputs:
        parser.add_argument(f"--{name.replace('_', '-')}", dest=f"in_{name}", metavar="PATH",
                            required=name in stage.inputs, help=f"input artifact '{name}'")
    parser.add_argument("--out", type=Path, help="output directory (without --store)")
    parser.add_argument("--store", type=Path, help="run through the store: cached, recorded, indexed")
    parser.add_argument("--survey", default="adhoc", help="survey id when run through the store")
    parser.add_argument("--param", "-p", action="append", default=[], metavar="KEY=VALUE",
                        help="override a parameter; known: " + ", ".join(f.name for f in dataclasses.fields(stage.params)))
    args = parser.parse_args(argv)
    try:
        overrides = dict(_split_kv(kv) for kv in args.param)
        params = stage.make_params(overrides)
        inputs = {n: Path(getattr(args, f"in_{n}")) for n in stage.inputs + stage.optional_inputs
                  if getattr(args, f"in_{n}") is not None}
        for name, path in inputs.items():
            if not path.exists():
                raise StageError(f"input {name}: {path}: no such file")
        if args.store:
            with Session.open(args.store, survey_id=args.survey) as session:
                result = session.run(stage, params, inputs)
            for name, art in result.outputs.items():
                print(f"{name}\t{art.path}")
            print(f"run {result.run_id} ({result.status})")
        else:
            if args.out is None:
                parser.error("give --out DIR or --store STORE")
            io = run_plain(stage, params, inputs, args.out)
            for name, path in io.outputs.items():
                print(f"{name}\t{path}")
            if io.metrics:
                print(json.dumps(io.metrics, indent=2, sort_keys=True))
    except (StageError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _split_kv(kv: str) -> tuple[str, str]:
    if "=" not in kv:
        raise StageError(f"--param expects KEY=VALUE, got {kv!r}")
    k, v = kv.split("=", 1)
    return k.strip(), v.strip()
