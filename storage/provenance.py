"""Who computed an artifact with what: code version, stage source hash, library versions, host."""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.metadata
import importlib.util
import platform
import socket
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
LIBRARIES = ("numpy", "scipy", "torch", "open3d-cpu", "pycolmap", "duckdb", "pyarrow", "rerun-sdk",
             "laspy", "opencv-python-headless", "av", "mcap")
FIRST_PARTY = ("stages",)


def package_version() -> str:
    try:
        return importlib.metadata.version("roadhealth")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


@functools.lru_cache(maxsize=1)
def git_state() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout the code runs from, or (None, None) outside git."""
    if not (REPO_ROOT / ".git").exists():
        return None, None
    try:
        commit = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
        status = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit, bool(status.strip())


@functools.lru_cache(maxsize=1)
def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def host() -> str:
    return socket.gethostname()


def _module_file(name: str) -> Path | None:
    module = sys.modules.get(name)
    origin = getattr(module, "__file__", None)
    if origin is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            return None
        origin = spec.origin if spec else None
    return Path(origin) if origin and origin.endswith(".py") else None


def module_name(module: str) -> str:
    """The importable name of a module, also when it runs as `python -m pkg.mod` (`__main__`)."""
    spec = getattr(sys.modules.get(module), "__spec__", None)
    return spec.name if spec is not None and spec.name else module


def _first_party_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return {n for n in names if n.split(".")[0] in FIRST_PARTY}


@functools.cache
def code_hash(module: str) -> str:
    """Hash of a stage's source and the first-party stage modules it imports, transitively.

    This, not the git commit, keys the cache: editing one stage reruns only that stage and what
    depends on its outputs, while an unrelated commit leaves every cached result valid.
    """
    seen: dict[str, Path] = {}
    todo = [module_name(module)]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen[name] = path
        todo.extend(_first_party_imports(path))
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode())
        h.update(seen[name].read_bytes())
    return h.hexdigest()


def code_version() -> str:
    commit, dirty = git_state()
    if commit:
        return f"{package_version()}+g{commit[:12]}{'.dirty' if dirty else ''}"
    return package_version()
