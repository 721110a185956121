"""The `roadhealth` command: each flow module adds its own sub-commands through `register`.

Flow modules import only the standard library and `flows.pipelines` at the top; stages and
their libraries (torch, open3d, pycolmap) load when a job runs, so `--help` and usage errors
answer at once.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before any flow loads torch's libgomp: see stages/survey/dense.py

# Flow modules that contribute sub-commands; each defines register(subparsers).
FLOW_MODULES = (
    "flows.potholes",
    "flows.survey",
    "flows.nightly",
    "flows.compare",
    "flows.export",
    "flows.signs",
    "flows.synth",
    "flows.demo",
    "flows.store_cmds",
    "flows.pipelines",
)


def default_store() -> Path:
    return Path(os.environ.get("ROADHEALTH_STORE", "store"))


def store_option(parser: argparse.ArgumentParser) -> None:
    """`--store` after the job name too; it wins over one given before the job name."""
    parser.add_argument("--store", type=Path, default=argparse.SUPPRESS,
                        help="store folder (default $ROADHEALTH_STORE or ./store)")


def param_option(parser: argparse.ArgumentParser, pointer: str) -> None:
    """The one way to set a stage parameter on every job that runs stages."""
    parser.add_argument("-p", "--param", action="append", default=[], metavar="STAGE.KEY=VALUE",
                        help="override a stage parameter (repeatable). " + pointer)


def requested_store(args) -> Path | None:
    """The store a user asked for (--store or $ROADHEALTH_STORE), else None.

    Jobs that can also run without a catalog (potholes, signs) use None to mean a throwaway workspace.
    """
    return args.store if args.store_given else None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="roadhealth", description="Camera survey drives in; a queryable, auditable history of road damage out.",
        epilog="Every job records its runs, artifacts and lineage in STORE/catalog.duckdb (query with `roadhealth sql`).")
    parser.add_argument("--store", type=Path, default=None,
                        help="store folder (default $ROADHEALTH_STORE or ./store)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in FLOW_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from storage.errors import stop_signals_unwind, user_errors

    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `roadhealth ... | head` ends quietly
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(_default_subcommands(argv))
    args.store_given = args.store is not None or bool(os.environ.get("ROADHEALTH_STORE"))
    if args.store is None:
        args.store = default_store()
    args.argv = argv
    with user_errors() as status, stop_signals_unwind():
        status.code = int(args.func(args) or 0)
    return status.code


# Jobs whose first word may be left out: `roadhealth signs DATA_DIR` is `roadhealth signs run DATA_DIR`.
DEFAULT_SUBCOMMANDS = {"signs": ("run", ("run", "synth", "detect", "train-rln", "train-detector", "train-depth"))}


def _default_subcommands(argv: list[str]) -> list[str]:
    for i, word in enumerate(argv):
        if word in DEFAULT_SUBCOMMANDS:
            default, names = DEFAULT_SUBCOMMANDS[word]
            rest = argv[i + 1:]
            if rest and rest[0] not in names and not rest[0].startswith("-"):
                return [*argv[:i + 1], default, *rest]
            return argv
        if not word.startswith("-") and argv[i - 1:i] != ["--store"]:
            return argv  # another job
    return argv


if __name__ == "__main__":
    sys.exit(main())
