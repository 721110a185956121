"""Rerun recordings: the `Recorder` that stages log through, and reading .rrd files back.

Conventions, shared by every stage so that all of a flow's stages line up in one viewer:
right-handed, z up, metres; relative entity paths go under `world/<survey>/`, paths starting
with "/" are absolute (e.g. `/signs/<frame>/image`); timelines `stage` (stage order within a
flow run) and `frame` (video frame index).
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np


class RerunRecorder:
    """Implements storage.stage.Recorder on a rerun RecordingStream saved to a file.

    Clouds above `max_points` are logged as an even subsample (and say so), so years of nightly
    recordings stay a size one can keep; the full clouds are artifacts in the store.
    """

    def __init__(self, path: str | os.PathLike, recording_id: str, world_prefix: str, max_points: int = 1_000_000):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("roadhealth", recording_id=recording_id)
        self.stream.save(str(self.path))
        self.prefix = world_prefix.strip("/")
        self.max_points = max_points
        self.stream.log(self.prefix or "world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _entity(self, path: str) -> str:
        return path[1:] if path.startswith("/") else f"{self.prefix}/{path}"

    def set_stage(self, index: int, name: str) -> None:
        self.stream.set_time("stage", sequence=index)
        self.stream.log(f"{self.prefix}/log", self._rr.TextLog(f"stage {index}: {name}", level="INFO"))

    def set_frame(self, frame: int) -> None:
        self.stream.set_time("frame", sequence=int(frame))

    def points(self, path, xyz, colors=None, radii=None, labels=None) -> None:
        xyz = np.asarray(xyz)
        if len(xyz) > self.max_points:
            step = -(-len(xyz) // self.max_points)
            self.text(f"{path}/note", f"{len(xyz)} points, logged every {step}th")
            xyz, colors, radii, labels = (v if v is None or np.ndim(v) == 0 or len(v) != len(xyz) else v[::step]
                                          for v in (xyz, colors, radii, labels))
        self.stream.log(self._entity(path), self._rr.Points3D(np.asarray(xyz, dtype=np.float32), colors=colors,
                                                              radii=radii, labels=labels))

    def boxes3d(self, path, centers, half_sizes, quaternions_xyzw=None, labels=None, colors=None) -> None:
        quats = None if quaternions_xyzw is None else [self._rr.Quaternion(xyzw=q) for q in np.asarray(quaternions_xyzw)]
        self.stream.log(self._entity(path), self._rr.Boxes3D(centers=centers, half_sizes=half_sizes,
                                                             quaternions=quats, labels=labels, colors=colors))

    def boxes2d(self, path, xyxy, labels=None, colors=None) -> None:
        self.stream.log(self._entity(path), self._rr.Boxes2D(array=np.asarray(xyxy, dtype=np.float32),
                                                             array_format=self._rr.Box2DFormat.XYXY,
                                                             labels=labels, colors=colors))

    def lines3d(self, path, strips, colors=None, radii=None) -> None:
        self.stream.log(self._entity(path), self._rr.LineStrips3D(strips, colors=colors, radii=radii))

    def mesh(self, path, vertices, triangles, colors=None) -> None:
        self.stream.log(self._entity(path), self._rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                                            vertex_colors=colors))

    def image(self, path, image) -> None:
        self.stream.log(self._entity(path), self._rr.Image(np.asarray(image)))

    def depth(self, path, depth, meter: float = 1.0) -> None:
        self.stream.log(self._entity(path), self._rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=meter))

    def text(self, path, message: str, level: str = "INFO") -> None:
        self.stream.log(self._entity(path), self._rr.TextLog(message, level=level))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def read_recording(path: str | os.PathLike) -> dict[str, list]:
    """Entity path -> list of Arrow record batches, from an .rrd file."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        out[str(chunk.entity_path)].append(chunk.to_record_batch())
    return dict(out)


def entity_summary(path: str | os.PathLike) -> dict[str, dict[str, int]]:
    """Entity path -> {component column: total number of values}: what a test or audit checks."""
    summary: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for entity, batches in read_recording(path).items():
        for batch in batches:
            for name, column in zip(batch.schema.names, batch.columns):
                if ":" not in name:  # index/row-id columns
                    continue
                short = name.split(":")[-1]
                values = column.flatten() if hasattr(column, "flatten") else column
                summary[entity][short] += len(values)
    return {k: dict(v) for k, v in summary.items()}
