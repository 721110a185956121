"""The `roadhealth` command: each flow module adds its own sub-commands through `register`."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before any flow loads torch's libgomp: see stages/dense.py

# Flow modules that contribute sub-commands; each defines register(subparsers).
FLOW_MODULES = (
    "flows.potholes",
    "flows.store_cmds",
    "flows.compare",
    "flows.demo",
    "flows.nightly",
    "flows.signs",
    "flows.synth",
    "flows.survey",
)


def default_store() -> Path:
    return Path(os.environ.get("ROADHEALTH_STORE", "store"))


def requested_store(args, local: Path | None = None) -> Path | None:
    """The store a user asked for (a sub-command's own --store, the global one, or $ROADHEALTH_STORE).

    Jobs that can also run without a catalog (potholes, signs) use None to mean a throwaway workspace.
    """
    if local is not None:
        return local
    return args.store if getattr(args, "store_given", False) else None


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
    from storage.errors import user_errors

    parser = build_parser()
    args = parser.parse_args(argv)
    args.store_given = args.store is not None or bool(os.environ.get("ROADHEALTH_STORE"))
    if args.store is None:
        args.store = default_store()
    with user_errors() as status:
        code = args.func(args)
        status.code = int(code or 0)
    return status.code


if __name__ == "__main__":
    sys.exit(main())
