"""The stage contract: a typed params dataclass, a pure function over a `StageIO`, and a thin CLI.

A stage reads its inputs from paths, writes its outputs to paths the IO hands it (inside a
temporary directory that the runner renames into the store only on success), reports metrics
and warnings, and logs what it saw through `io.rec` — a small, rerun-agnostic `Recorder`.
It never touches the catalog or rerun directly.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from storage.errors import StageError
from storage.progress import Progress, StderrProgress


class Recorder(Protocol):
    """What a stage may log for audit. Relative entity paths live under the survey's world, whose
    positions are in the survey's frame (the recorder logs them relative to a survey origin)."""

    def set_frame(self, frame: int | str) -> None: ...
    def frame(self, path: str, matrix=None) -> None:
        """Entities under `path` are in a frame of their own (e.g. "sfm"); `matrix` (4x4) maps it into the
        survey's world once known. Declare it before logging under `path`."""
    def points(self, path: str, xyz, colors=None, radii=None, labels=None, values=None, limit=None) -> None:
        """Points; with `values` (one per point), coloured by them on a diverging map of +-`limit`."""
    def boxes3d(self, path: str, centers, half_sizes, quaternions_xyzw=None, labels=None, colors=None) -> None: ...
    def boxes2d(self, path: str, xyxy, labels=None, colors=None) -> None: ...
    def lines3d(self, path: str, strips, colors=None, radii=None, labels=None) -> None: ...
    def mesh(self, path: str, vertices, triangles, colors=None) -> None: ...
    def image(self, path: str, image) -> None:
        """An image array, or an image file (logged encoded)."""
    def depth(self, path: str, depth, meter: float = 1.0) -> None: ...
    def camera(self, path: str, K, cam_from_world, resolution=None, image=None, depth=None,
               depth_meter: float = 1.0) -> None:
        """One camera entity on the current frame: pose (4x4 or (R, t), x_cam = R x + t) at `path`, pinhole
        and image (array or image file) at `path/image`, depth at `path/image/depth`; 2D marks on the
        image go under `path/image/`."""
    def heatmap(self, path: str, values, limit: float, unit: str = "mm") -> None: ...
    def values(self, path: str, values: dict) -> None:
        """Named values on an entity, shown when it is selected (a pothole's measures)."""
    def table(self, path: str, rows: list[dict], title: str = "") -> None: ...
    def hide(self, path: str) -> None:
        """Hidden in the default layout (still in the recording): rejected candidates, raw inputs."""
    def text(self, path: str, message: str, level: str = "INFO") -> None: ...


class NullRecorder:
    """Recorder that drops everything: for plain function calls and tests of pure logic."""

    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *args, **kwargs: None


class ScopedRecorder:
    """A recorder's view for one part of a run (one chunk of a long cloud): relative entity paths go under
    `scope`, clouds above `max_points` are logged as an even subsample, so a run of many parts keeps a
    recording of bounded size per part; the timelines and the survey origin stay the run's."""

    _PATHLESS = ("set_frame", "set_stage", "set_origin", "close")

    def __init__(self, base, scope: str, max_points: int):
        self.base, self.scope, self.max_points = base, scope.strip("/"), max_points

    def _path(self, path: str) -> str:
        return path if path.startswith("/") else f"{self.scope}/{path}"

    def points(self, path, xyz, colors=None, radii=None, labels=None, values=None, limit=None) -> None:
        n = len(xyz)
        if n > self.max_points:
            step = -(-n // self.max_points)
            xyz, colors, radii, labels, values = (v if v is None or np.ndim(v) == 0 or len(v) != n else v[::step]
                                                  for v in (xyz, colors, radii, labels, values))
            self.base.text(self._path(f"{path}/note"), f"{n} points, logged every {step}th")
        self.base.points(self._path(path), xyz, colors=colors, radii=radii, labels=labels, values=values, limit=limit)

    def __getattr__(self, name: str) -> Callable[..., None]:
        method = getattr(self.base, name)
        if name in self._PATHLESS:
            return method
        return lambda path, *args, **kwargs: method(self._path(path), *args, **kwargs)


@dataclass
class StageIO:
    """What a stage function is handed: input paths, an output directory, metrics, a recorder, progress."""

    inputs: dict[str, Path]
    outdir: Path
    rec: Recorder = field(default_factory=NullRecorder)
    progress: Progress = field(default_factory=StderrProgress)
    metrics: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    outputs: dict[str, Path] = field(default_factory=dict)
    kinds: dict[str, str] = field(default_factory=dict)

    def input(self, name: str) -> Path:
        try:
            return self.inputs[name]
        except KeyError:
            raise StageError(f"missing input {name!r}; have {sorted(self.inputs)}") from None

    def output(self, name: str, filename: str, kind: str | None = None) -> Path:
        """Declare output `name`; returns the path to write it to (inside the temp outdir)."""
        path = self.outdir / filename
        path.parent.mkdir(parents=True, exist_ok=True)
        self.outputs[name] = path
        self.kinds[name] = kind or name
        return path

    def metric(self, name: str, value: Any) -> None:
        self.metrics[name] = _plain(value)

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        print(f"warning: {message}", file=sys.stderr)


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


@dataclass(frozen=True)
class Stage:
    """One pipeline step. `inputs` and `outputs` name artifacts; `fn(io, params)` does the work."""

    name: str
    fn: Callable[[StageIO, Any], None]
    params: type
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    doc: str = ""
    optional_inputs: tuple[str, ...] = ()

    def default_params(self):
        return self.params()

    def make_params(self, overrides: dict[str, Any] | None = None):
        """Params from defaults plus overrides, with a one-line error for unknown or bad keys."""
        overrides = dict(overrides or {})
        names = {f.name for f in dataclasses.fields(self.params)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise StageError(f"{self.name}: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        hints = typing.get_type_hints(self.params)
        coerced = {k: _coerce(self.name, k, v, hints.get(k)) for k, v in overrides.items()}
        return self.params(**coerced)


def _coerce(stage: str, key: str, value: Any, hint: Any) -> Any:
    if not isinstance(value, str) or hint in (str, None):
        return value
    try:
        if hint is bool:
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if hint in (int, float):
            return hint(value)
        return json.loads(value)
    except (ValueError, json.JSONDecodeError):
        raise StageError(f"{stage}: parameter {key}={value!r} is not a valid {getattr(hint, '__name__', hint)}") from None


def params_dict(params) -> dict[str, Any]:
    return _plain(dataclasses.asdict(params))


def canonical_json(obj: Any) -> str:
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), default=str)


def run_plain(stage: Stage, params, inputs: dict[str, Path], outdir: Path, rec: Recorder | None = None) -> StageIO:
    """Run a stage without a store: outputs land in `outdir` directly. For tests and one-offs."""
    outdir.mkdir(parents=True, exist_ok=True)
    io = StageIO(inputs={k: Path(v) for k, v in inputs.items()}, outdir=outdir, rec=rec or NullRecorder())
    stage.fn(io, params)
    missing = [name for name in stage.outputs if name not in io.outputs]
    if missing:
        raise StageError(f"{stage.name}: did not write output(s) {', '.join(missing)}")
    return io
