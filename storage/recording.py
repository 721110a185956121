"""Rerun recordings: the `Recorder` that stages log through, its default layout, and reading .rrd files back.

Conventions, shared by every stage so that all of a flow's stages line up in one viewer (docs/architecture.md,
Recordings): right-handed, z up, metres; relative entity paths go under `world/<survey>/` in the survey's
coordinates, logged relative to a survey origin; paths starting with "/" are absolute (e.g. `/signs/camera`);
timelines `stage` (stage order within a flow run) and `frame` (video frame index); one entity per camera.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from storage.errors import one_line

FLUSH_TIMEOUT_S = 60.0  # a healthy disk takes seconds for a recording of hundreds of MB


class RerunRecorder:
    """Implements storage.stage.Recorder on a rerun RecordingStream saved to a file.

    Positions in the survey's world are logged relative to a survey origin: the rounded centre of the
    first world positions logged (zero when they are all within a kilometre of zero), kept on
    `world/<survey>` as a Transform3D (whose float32 translation holds it exactly, by choice of the
    rounding) and as float64 `origin_x/y/z` values. float32 offsets from it stay within 0.5 mm up to
    16 km away, so a recording at map coordinates is as faithful as the cloud it came from.
    Subtrees declared with `frame(path, matrix)` are in a frame of their own (e.g. the SfM frame),
    tied to the world by the transform logged there.

    Clouds above `max_points` are logged as an even subsample (and say so; a viewer redraws every shown point
    each frame while a recording loads, and a software renderer is slow at it), camera images downsampled to
    `max_image_width` (JPEG), depth maps without an image to `max_depth_width` (float16), so years of
    nightly recordings stay a size one can keep; the full data are artifacts in the store. `close()`
    sends the default layout (a blueprint) drawn from what was logged.
    """

    def __init__(self, path: str | os.PathLike, recording_id: str, world_prefix: str, max_points: int = 100_000,
                 max_image_width: int = 480, max_depth_width: int = 320, title: str = ""):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("roadhealth", recording_id=recording_id)
        self.stream.save(str(self.path))
        self.prefix = world_prefix.strip("/") or "world"
        self.max_points = max_points
        self.max_image_width = max_image_width
        self.max_depth_width = max_depth_width
        self.title = title
        self.origin: np.ndarray | None = None
        self._frames: dict[str, np.ndarray | None] = {}  # local frame subtree -> its matrix into the world
        self._logged: dict[str, str] = {}  # entity -> archetype, in the order first logged
        self._hidden: set[str] = set()
        self._frame_ids: dict[str, int] = {}
        self._images: set[str] = set()
        self._pixel_scale: dict[str, float] = {}  # camera image entity -> logged pixels per source pixel
        self._bounds: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # Points3D entity -> its last positions' extent
        self._view_names: dict[str, str] = {}  # entity -> the name of its view in the default layout
        self._frame: int | None = None  # the frame a stage set; None: what it logs is there all along
        self._per_frame: dict[str, set[int]] = {}  # entity logged at frames a stage set -> those frames
        self._cameras: set[str] = set()  # camera entities (pose, pinhole and image, depth): they persist
        self._camera_frames: dict[str, set[int]] = defaultdict(set)  # world root -> frames with a camera
        self._roots: set[str] = {self.prefix}  # roots whose view coordinates are logged
        self.stream.log(self.prefix, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------ paths and the survey origin
    def _entity(self, path: str) -> str:
        return path[1:] if path.startswith("/") else f"{self.prefix}/{path}"

    def _local(self, entity: str) -> bool:
        """True when `entity` is not in the survey world's frame: absolute paths outside it, local frames."""
        if not (entity == self.prefix or entity.startswith(self.prefix + "/")):
            return True
        return any(entity == f or entity.startswith(f + "/") for f in self._frames)

    def set_origin(self, origin) -> None:
        """Fix the survey origin (float64, metres in the survey's frame); before any world position is logged."""
        if self.origin is not None:
            raise ValueError(f"the recording's origin is already {self.origin.tolist()}")
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        rr = self._rr
        self.stream.log(self.prefix, rr.Transform3D(translation=self.origin.astype(np.float32)), static=True)
        self.stream.log(self.prefix, rr.AnyValues(origin_x=np.array([self.origin[0]], dtype=np.float64),
                                                  origin_y=np.array([self.origin[1]], dtype=np.float64),
                                                  origin_z=np.array([self.origin[2]], dtype=np.float64)),
                        static=True)
        for path, matrix in self._frames.items():
            if matrix is not None:
                self._log_frame(path, matrix)

    def _positions(self, entity: str, xyz) -> np.ndarray:
        """float32 positions to log at `entity`: relative to the survey origin unless in a frame of its own."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        if self._local(entity):
            return xyz.astype(np.float32)
        if self.origin is None:
            finite = xyz[np.isfinite(xyz).all(axis=1)]
            if len(finite) == 0:
                return xyz.astype(np.float32)
            self.set_origin(survey_origin(finite))
        return (xyz - self.origin).astype(np.float32)

    def _seen(self, entity: str, kind: str) -> str:
        self._logged.setdefault(entity, kind)
        if self._frame is not None and kind != "TextLog" and entity not in self._cameras:
            self._per_frame.setdefault(entity, set()).add(self._frame)
        return entity

    def _world(self, entity: str) -> str:
        return self.prefix if _under(entity, self.prefix) else entity.split("/")[0]

    # ------------------------------------------------------------------ timelines
    def set_stage(self, index: int, name: str) -> None:
        """The `stage` timeline; a stage's data sit at frame 0 until it sets a frame, so that what is not
        per frame (clouds, outlines) is there all along the `frame` timeline."""
        self.stream.set_time("stage", sequence=index)
        self.stream.set_time("frame", sequence=0)
        self._frame = None
        self.stream.log(self._seen(f"{self.prefix}/log", "TextLog"),
                        self._rr.TextLog(f"stage {index}: {name}", level="INFO"))

    def set_frame(self, frame: int | str) -> None:
        """The `frame` timeline: a video frame index, or a frame's name (digits: its number). What a stage
        logs after setting a frame is that frame's: on the frames of its world's cameras where the stage
        logged nothing there, it is cleared at close (no boxes of an earlier frame on a frame without)."""
        if isinstance(frame, str) and not frame.strip().isdigit():
            frame = self._frame_ids.setdefault(frame, len(self._frame_ids))
        self._frame = int(frame)
        self.stream.set_time("frame", sequence=self._frame)

    # ------------------------------------------------------------------ what stages log
    def frame(self, path: str, matrix=None) -> None:
        """Entities under `path` are in a frame of their own; `matrix` (4x4, may scale) maps it into the world."""
        entity = self._entity(path)
        self._frames.setdefault(entity, None)
        if matrix is not None:
            self._frames[entity] = np.asarray(matrix, dtype=np.float64)
            self._log_frame(entity, self._frames[entity])

    def _log_frame(self, entity: str, matrix: np.ndarray) -> None:
        translation = matrix[:3, 3] - (self.origin if self.origin is not None else 0.0)
        self.stream.log(self._seen(entity, "Transform3D"),
                        self._rr.Transform3D(translation=translation, mat3x3=matrix[:3, :3]), static=True)

    def points(self, path, xyz, colors=None, radii=None, labels=None, values=None, limit=None) -> None:
        """Points; with `values` (one per point) coloured red (-limit) .. white .. blue (+limit) instead."""
        xyz = np.asarray(xyz)
        if values is not None:
            colors = diverging(np.asarray(values, dtype=np.float64), limit or np.nanmax(np.abs(values)))
            self.values(path, {"colour_range": f"red -{limit:g} .. white 0 .. blue +{limit:g}"})
        if len(xyz) > self.max_points:
            step = -(-len(xyz) // self.max_points)
            self.text(f"{path}/note", f"{len(xyz)} points, logged every {step}th")
            xyz, colors, radii, labels = (v if v is None or np.ndim(v) == 0 or len(v) != len(xyz) else v[::step]
                                          for v in (xyz, colors, radii, labels))
        entity = self._seen(self._entity(path), "Points3D")
        positions = self._positions(entity, xyz)
        finite = positions[np.isfinite(positions).all(axis=1)]
        if len(finite):
            self._bounds[entity] = (finite.min(axis=0).astype(np.float64), finite.max(axis=0).astype(np.float64))
        self.stream.log(entity, self._rr.Points3D(positions, colors=colors, radii=radii, labels=labels))

    def boxes3d(self, path, centers, half_sizes, quaternions_xyzw=None, labels=None, colors=None) -> None:
        quats = None if quaternions_xyzw is None else [self._rr.Quaternion(xyzw=q) for q in np.asarray(quaternions_xyzw)]
        entity = self._seen(self._entity(path), "Boxes3D")
        self.stream.log(entity, self._rr.Boxes3D(centers=self._positions(entity, centers), half_sizes=half_sizes,
                                                 quaternions=quats, labels=labels, colors=colors))

    def _pixels(self, entity: str) -> float:
        """Logged pixels per source pixel of the camera image `entity` is drawn on (1 off any image)."""
        return next((f for e, f in self._pixel_scale.items() if entity.startswith(e + "/")), 1.0)

    def boxes2d(self, path, xyxy, labels=None, colors=None) -> None:
        """Boxes in pixels; under a camera's image, in the source image's pixels (scaled as the image was)."""
        entity = self._seen(self._entity(path), "Boxes2D")
        self.stream.log(entity, self._rr.Boxes2D(
            array=self._pixels(entity) * np.asarray(xyxy, dtype=np.float32).reshape(-1, 4),
            array_format=self._rr.Box2DFormat.XYXY, labels=labels, colors=colors))

    def lines2d(self, path, strips, labels=None, colors=None) -> None:
        """Closed or open polylines in pixels (a sign's mask outline); under a camera's image, in the source
        image's pixels, as boxes2d."""
        entity = self._seen(self._entity(path), "LineStrips2D")
        scale = self._pixels(entity)
        self.stream.log(entity, self._rr.LineStrips2D(
            [scale * np.asarray(s, dtype=np.float32).reshape(-1, 2) for s in strips], labels=labels, colors=colors))

    def lines3d(self, path, strips, colors=None, radii=None, labels=None) -> None:
        entity = self._seen(self._entity(path), "LineStrips3D")
        strips = [self._positions(entity, s) for s in strips]
        self.stream.log(entity, self._rr.LineStrips3D(strips, colors=colors, radii=radii, labels=labels))

    def mesh(self, path, vertices, triangles, colors=None) -> None:
        """A mesh; `colors` one RGB(A) for the whole mesh or one per vertex."""
        entity = self._seen(self._entity(path), "Mesh3D")
        vertices = self._positions(entity, vertices)
        colors = None if colors is None else np.asarray(colors)
        single = colors is not None and colors.ndim == 1
        self.stream.log(entity, self._rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                                vertex_colors=None if single else colors,
                                                albedo_factor=colors if single else None))

    def image(self, path, image) -> None:
        """An array, or an image file logged as it is (a PNG stays compressed: a viewer decodes it when shown)."""
        entity = self._seen(self._entity(path), "Image")
        if isinstance(image, str | os.PathLike):
            self.stream.log(entity, self._rr.EncodedImage(path=image))
        else:
            self.stream.log(entity, self._rr.Image(np.asarray(image)))

    def depth(self, path, depth, meter: float = 1.0) -> None:
        entity = self._seen(self._entity(path), "DepthImage")
        self.stream.log(entity, self._rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=meter))

    def camera(self, path, K, cam_from_world, resolution=None, image=None, depth=None, depth_meter: float = 1.0
               ) -> None:
        """One camera at the current `frame`: its pose at `path`, pinhole and image at `path/image`, depth at
        `path/image/depth`. `cam_from_world` is a 4x4 or (R, t) with x_cam = R x + t (x right, y down, z
        forward); `image` an array or an encoded image file; 2D marks on the image go under `path/image/`."""
        rr = self._rr
        entity = self._entity(path)
        self._cameras.update((entity, f"{entity}/image", f"{entity}/image/depth"))
        self._seen(entity, "Transform3D")
        if self._frame is not None:
            self._camera_frames[self._world(entity)].add(self._frame)
        root = entity.split("/")[0]
        if not _under(entity, self.prefix) and root not in self._roots:
            self._roots.add(root)  # a camera's own world (stereo frames without poses): x right, y down
            self.stream.log(root, rr.ViewCoordinates.RDF, static=True)
        if isinstance(cam_from_world, tuple):
            R, t = (np.asarray(v, dtype=np.float64) for v in cam_from_world)
        else:
            m = np.asarray(cam_from_world, dtype=np.float64)
            R, t = m[:3, :3], m[:3, 3]
        centre = -R.T @ t.reshape(3)
        self.stream.log(entity, rr.Transform3D(translation=self._positions(entity, centre[None])[0], mat3x3=R.T))
        rgb = _read_image(image) if image is not None else None
        K = np.asarray(K, dtype=np.float64).copy()
        pixels = rgb if rgb is not None else depth
        if pixels is not None:  # the pinhole is in the logged image's pixels, downsampled to max_image_width
            h, w = np.shape(pixels)[:2]
            if resolution is not None:
                K[:2] *= w / float(resolution[0])
        else:
            w, h = resolution
        scale = min(1.0, (self.max_image_width if rgb is not None else self.max_depth_width) / float(w))
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        K[:2] *= size[0] / float(w)
        K[2] = [0.0, 0.0, 1.0]
        image_entity = self._seen(f"{entity}/image", "Pinhole")
        self._pixel_scale[image_entity] = size[0] / float(w)
        self.stream.log(image_entity, rr.Pinhole(image_from_camera=K, resolution=list(size),
                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0))
        if rgb is not None:
            self._images.add(image_entity)
            self.stream.log(image_entity, rr.EncodedImage(contents=_jpeg(rgb, size), media_type="image/jpeg"))
        if depth is not None:
            self.stream.log(self._seen(f"{image_entity}/depth", "DepthImage"),
                            rr.DepthImage(_resize_nearest(np.asarray(depth, dtype=np.float16), size),
                                          meter=depth_meter, colormap="Turbo"))

    def heatmap(self, path, values, limit: float, unit: str = "mm") -> None:
        """A grid of signed values (rows: y upwards) as a diverging colour image, red -limit .. blue +limit
        (NaN: grey), with the limit and unit beside it."""
        entity = self._seen(self._entity(path), "Image")
        self._view_names[entity] = (f"{entity.rsplit('/', 1)[-1]}: red -{limit:g} {unit} .. white 0 .. "
                                    f"blue +{limit:g} {unit}")
        self.stream.log(entity, self._rr.Image(diverging(np.asarray(values, dtype=np.float64)[::-1], limit)))
        self.stream.log(entity, self._rr.AnyValues(colour_range=f"red -{limit:g} {unit} .. blue +{limit:g} {unit}"))

    def values(self, path, values: dict) -> None:
        """Named values on an entity (shown when it is selected): a pothole's measures, a sign's fit."""
        entity = self._entity(path)
        self.stream.log(entity, self._rr.AnyValues(**{k: _any_value(v) for k, v in values.items()}))

    def table(self, path, rows: list[dict], title: str = "") -> None:
        """Rows as a markdown table document."""
        entity = self._seen(self._entity(path), "TextDocument")
        self.stream.log(entity, self._rr.TextDocument(markdown_table(rows, title), media_type="text/markdown"))

    def hide(self, path) -> None:
        """Leave `path` (and what is under it) hidden in the default layout; it stays in the recording."""
        self._hidden.add(self._entity(path))

    def text(self, path, message: str, level: str = "INFO") -> None:
        entity = self._seen(self._entity(path), "TextLog")
        self.stream.log(entity, self._rr.TextLog(message, level=level))

    def _clear_stale(self) -> None:
        """Clear each per-frame entity on its world's camera frames (after its first) where it has nothing;
        the clears are on the `frame` timeline only, so the `stage` timeline still shows a stage's last."""
        for entity, frames in self._per_frame.items():
            for frame in sorted(f for f in self._camera_frames.get(self._world(entity), ()) if f not in frames
                                and f > min(frames)):
                self.stream.reset_time()
                self.stream.set_time("frame", sequence=frame)
                self.stream.log(entity, self._rr.Clear(recursive=False))

    def close(self) -> None:
        if self.origin is None:
            self.set_origin(np.zeros(3))
        self._clear_stale()
        _flush(self.stream)
        self._layout_first(default_blueprint(self._logged, self._hidden, self._images, self.prefix,
                                             self.title, self._bounds, self._view_names))

    def _layout_first(self, blueprint) -> None:
        """Rewrite the file with the layout at its head. Sent last, it reached a viewer after all the data,
        which meanwhile drew its own guess (every stage's cloud, each depth map as 3D points), in software
        WebGL at about a second a frame: with the layout first the web viewer draws only what it shows."""
        from rerun.chunk import RrdReader

        part = self.path.with_name(self.path.name + ".layout")
        stream = self._rr.RecordingStream("roadhealth", recording_id=self.stream.get_recording_id())
        try:
            stream.save(str(part))
            stream.send_blueprint(blueprint)
            stream.send_chunks(RrdReader(str(self.path)).stream())
            _flush(stream)
            os.replace(part, self.path)
        finally:
            part.unlink(missing_ok=True)


def _flush(stream) -> None:
    try:
        # bounded: after its file sink failed (a full disk) rerun's flush waits forever
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as exc:  # rerun raises a plain error on timeout
        raise OSError(f"recording: not written within {FLUSH_TIMEOUT_S:.0f} s ({one_line(exc)}); "
                      "is the store's disk full?") from exc
    finally:
        stream.disconnect()


def survey_origin(xyz: np.ndarray) -> np.ndarray:
    """The origin positions are logged relative to: zero near zero, else their centre in whole metres
    (rounded further where float32 cannot hold whole metres), exact as float32."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if np.abs(xyz).max() < 1024.0:
        return np.zeros(3)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return np.round((lo + hi) / 2).astype(np.float32).astype(np.float64)


def diverging(values: np.ndarray, limit: float) -> np.ndarray:
    """RGB uint8 of signed values as the heatmap PNG draws them (matplotlib's RdBu): red at -limit (a
    pothole below the road surface), white at 0, blue at +limit; NaN grey."""
    limit = float(limit) if limit and limit > 0 else 1.0
    v = np.clip(np.nan_to_num(values, nan=0.0) / limit, -1.0, 1.0)[..., None]
    blue, white, red = np.array([33, 102, 172.0]), np.array([247, 247, 247.0]), np.array([178, 24, 43.0])
    rgb = np.where(v < 0, white + (red - white) * -v, white + (blue - white) * v)
    rgb[~np.isfinite(values)] = 200
    return rgb.astype(np.uint8)


def markdown_table(rows: list[dict], title: str = "") -> str:
    def cell(v) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = [f"## {title}", ""] if title else []
    if not rows:
        return "\n".join([*lines, "(none)"])
    cols = list(rows[0])
    lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def _any_value(v):
    if isinstance(v, bool | np.bool_):
        return np.array([bool(v)])
    if isinstance(v, int | np.integer):
        return np.array([int(v)], dtype=np.int64)
    if isinstance(v, float | np.floating):
        return np.array([float(v)], dtype=np.float64)
    return str(v)


def _read_image(image) -> np.ndarray:
    if isinstance(image, str | os.PathLike):
        from PIL import Image

        with Image.open(image) as im:
            return np.asarray(im.convert("RGB"))
    arr = np.asarray(image)
    return np.repeat(arr[..., None], 3, axis=2) if arr.ndim == 2 else arr[..., :3]


def _jpeg(rgb: np.ndarray, size: tuple[int, int], quality: int = 80) -> bytes:
    import io

    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(rgb.astype(np.uint8)))
    if im.size != size:
        im = im.resize(size, Image.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _resize_nearest(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = a.shape[:2]
    if (w, h) == size:
        return a
    rows = np.minimum((np.arange(size[1]) + 0.5) * h / size[1], h - 1).astype(int)
    cols = np.minimum((np.arange(size[0]) + 0.5) * w / size[0], w - 1).astype(int)
    return a[rows][:, cols]

_3D = {"Points3D", "LineStrips3D", "Boxes3D", "Mesh3D", "Transform3D"}


def _under(entity: str, root: str) -> bool:
    return entity == root or entity.startswith(root + "/")


def default_hidden(logged: dict[str, str], prefix: str) -> list[str]:
    """What the default 3D view hides: every stage's cloud but the last (the final road) of each part of the run
    (the survey, or each chunk of a long one under `chunks/<k>`, whose roads replace the survey-level cloud;
    the SfM clouds are no such part, else they hid a survey's road), the SfM frame (its clouds, path and depth
    maps, placed by a similarity only), the tiles' inlier samples."""
    scopes: dict[str, list[str]] = {}
    for e, kind in logged.items():
        scope = e.rpartition("/cloud/")[0]
        if kind == "Points3D" and (scope == prefix or scope.startswith(f"{prefix}/chunks/")):
            scopes.setdefault(scope, []).append(e)
    chunked = any(scope != prefix for scope in scopes)
    clouds = [e for scope, es in scopes.items() for e in (es if chunked and scope == prefix else es[:-1])]
    sfm = [f"{prefix}/sfm"] if any(_under(e, f"{prefix}/sfm") for e in logged) else []
    return [*clouds, *sfm, *(e for e in logged if e.startswith(f"{prefix}/") and "/tiles/" in e and e.endswith("/points"))]


# a camera's own world (x right, y down, z ahead): from behind and above the camera, looking ahead
CAMERA_EYE = {"position": [0.0, -6.0, -12.0], "look_target": [0.0, 0.0, 25.0], "eye_up": [0.0, -1.0, 0.0]}


def road_eye(lo: np.ndarray, hi: np.ndarray) -> dict:
    """Where the default 3D view of a world looks from: beside the road's long side and above it, far enough
    that its whole length is in view."""
    centre, extent = (np.asarray(lo) + hi) / 2, np.asarray(hi) - lo
    along = int(np.argmax(extent[:2]))
    length = max(float(extent[along]), 1.0)
    position = centre.copy()
    position[1 - along] -= 0.6 * length
    position[2] += 0.35 * length
    return {"position": position.tolist(), "look_target": centre.tolist(), "eye_up": [0.0, 0.0, 1.0]}


def default_blueprint(logged: dict[str, str], hidden: set[str], images: set[str], prefix: str, title: str = "",
                      bounds: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                      view_names: dict[str, str] | None = None):
    """The layout a recording opens to, from what was logged: a 3D view per world (the final road, the
    potholes' outlines, the tile planes, the cameras), the camera images with their 2D marks and depth maps
    on the `frame` timeline, a survey's evidence mosaic, the heatmap, the tables and the stage log. A fixed handful of views, however
    many frames, tiles or potholes there are; the side panels collapsed, so the views have the window.
    `bounds` (entity -> logged positions' min, max) aims the 3D view at the final road; `view_names` (entity
    -> name) names a view (a heatmap's colour range)."""
    import rerun.blueprint as rrb

    pinholes = [e for e, kind in logged.items() if kind == "Pinhole"]
    flat = [e for e, kind in logged.items() if kind in ("Image", "DepthImage", "TextDocument", "TextLog", "AnyValues")
            and not any(_under(e, p) for p in pinholes)]
    roots = [f"{prefix}"] if any(k in _3D and _under(e, prefix) for e, k in logged.items()) else []
    roots += sorted({e.split("/")[0] for e, k in logged.items() if k in _3D and not _under(e, prefix)})
    off = [*default_hidden(logged, prefix), *sorted(hidden)]
    bounds = bounds or {}
    shown = [e for e, kind in logged.items() if kind == "Points3D" and e in bounds and e not in off]
    views3d = []
    for root in roots:
        road = [e for e in shown if _under(e, f"{root}/cloud")]
        camera_world = root != prefix and any(k == "Pinhole" and _under(e, root) for e, k in logged.items())
        eye = road_eye(*bounds[road[-1]]) if road else CAMERA_EYE if camera_world else None
        views3d.append(rrb.Spatial3DView(
            origin=f"/{root}", name=f"3D {root}", contents=["$origin/**", *(f"- /{e}" for e in flat if _under(e, root))],
            overrides={f"/{e}": rrb.EntityBehavior(visible=False) for e in off if _under(e, root)},
            eye_controls=rrb.EyeControls3D(**eye) if eye else None,
            background=[32, 32, 32]))  # dark in the web viewer too, whose light default hides a road white at 0 mm
    cams, depths = [], []
    for p in pinholes:
        depth = [e for e in logged if e == f"{p}/depth"]
        camera = p.removesuffix("/image").removeprefix(prefix + "/")
        if p in images:
            cams.append(rrb.Spatial2DView(origin=f"/{p}", name=camera,
                                          contents=["$origin/**", *(f"- /{d}" for d in depth)]))
        if depth:
            depths.append(rrb.Spatial2DView(origin=f"/{p}", name=f"{camera} depth", contents=[f"/{d}" for d in depth]))
    names = view_names or {}
    # a survey's evidence mosaic (each pothole on the keyframe nearest it) opens beside the world, before the camera
    evidence = [rrb.Spatial2DView(origin=f"/{e}", name="evidence") for e in flat
                if logged[e] == "Image" and e.endswith("/evidence")]
    maps = [rrb.Spatial2DView(origin=f"/{e}", name=names.get(e, e.rsplit("/", 1)[-1])) for e in flat
            if logged[e] == "Image" and not e.endswith("/evidence")]
    maps += [rrb.Spatial2DView(origin=f"/{e}", name=e.rsplit("/", 1)[-1]) for e in flat if logged[e] == "DepthImage"]
    docs = [rrb.TextDocumentView(origin=f"/{e}", name=e.rsplit("/", 2)[-2]) for e in flat if logged[e] == "TextDocument"]
    logs = [rrb.TextLogView(origin="/", name="stage log")] if any(k == "TextLog" for k in logged.values()) else []
    bottom = _tabs([*docs, *logs])
    maps = maps if cams else [*evidence, *maps]
    if not views3d and not cams and not maps and not depths:
        return rrb.Blueprint(bottom or rrb.TextLogView(origin="/", name=title or "log"))
    if cams:  # a survey or a stereo job: the world and its tables beside the camera image above its depth and maps
        left = _stack(rrb.Vertical, [*views3d, bottom], [3] * len(views3d) + [1])
        right = _stack(rrb.Vertical, [_tabs([*evidence, *cams]), _tabs([*maps, *depths])], [1, 1])
        root = _stack(rrb.Horizontal, [left, right], [1, 1])
    else:  # a cloud job: the world beside its tables, the heatmap below (a road is long: the map is wide)
        top = _stack(rrb.Horizontal, [_stack(rrb.Vertical, views3d, [1] * len(views3d)), bottom], [3, 2])
        root = _stack(rrb.Vertical, [top, _tabs([*maps, *depths])], [3, 1])
    # a camera job opens paused on the frame timeline's first frame (where every stage's data are): following,
    # the viewer decoded and drew each keyframe as it arrived; the stage timeline follows to the last stage
    time = {"timeline": "frame", "play_state": "paused"} if images else {"timeline": "stage", "play_state": "following"}
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", **time))


def _stack(kind, parts: list, shares: list[int]):
    """A container of the parts that exist (None: left out), with their shares; one part is itself."""
    kept = [(p, s) for p, s in zip(parts, shares) if p is not None]
    if len(kept) <= 1:
        return kept[0][0] if kept else None
    key = "row_shares" if kind.__name__ == "Vertical" else "column_shares"
    return kind(*(p for p, _ in kept), **{key: [s for _, s in kept]})


def _tabs(views: list):
    import rerun.blueprint as rrb

    return None if not views else views[0] if len(views) == 1 else rrb.Tabs(*views, active_tab=0)


def read_recording(path: str | os.PathLike) -> dict[str, list]:
    """Entity path -> list of Arrow record batches, from an .rrd file."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        out[str(chunk.entity_path)].append(chunk.to_record_batch())
    return dict(out)


def entity_summary(path: str | os.PathLike) -> dict[str, dict[str, int]]:
    """Entity path -> {component: total number of values}: what a test or audit checks."""
    summary: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for entity, batches in read_recording(path).items():
        for batch in batches:
            for field, column in zip(batch.schema, batch.columns):
                if (field.metadata or {}).get(b"rerun:kind") != b"data":  # index/row-id columns
                    continue
                short = field.name.split(":")[-1]
                values = column.flatten() if hasattr(column, "flatten") else column
                summary[entity][short] += len(values)
    return {k: dict(v) for k, v in summary.items()}


def logged_values(path: str | os.PathLike, entity: str, component: str) -> list:
    """Every value of one component of one entity, in the order logged (e.g. "Points3D:positions")."""
    out: list = []
    for batch in read_recording(path).get(entity, []):
        for field, column in zip(batch.schema, batch.columns):
            if field.name == component:
                for row in column.to_pylist():
                    out.extend(row or [])
    return out


def values_at(path: str | os.PathLike, entity: str, component: str, times, timeline: str = "frame"
              ) -> dict[int, list]:
    """What the viewer shows of one component of one entity at each of `times` on `timeline` (latest at, clears
    applied), read back by rerun's own query engine (needs datafusion, a dev dependency): time -> values,
    [] where nothing is logged yet or it was cleared. `component` as in logged_values ("Boxes2D:centers")."""
    from rerun.chunk import ChunkStore, RrdReader

    store = ChunkStore.from_chunks(list(RrdReader(str(path)).stream()))
    table = store.reader(timeline, contents=entity, fill_latest_at=True,
                         using_index_values=np.unique(np.asarray(times, dtype=np.int64))).to_arrow_table()
    column = f"{entity}:{component}"
    rows = table.column(column).to_pylist() if column in table.column_names else [None] * table.num_rows
    return {int(t): row or [] for t, row in zip(table.column(timeline).to_pylist(), rows)}


def blueprint_views(path: str | os.PathLike) -> list[dict]:
    """The views of the layout sent with an .rrd: [{"class": "3D", "origin": ..., "name": ..., "hidden":
    [entities the view hides]}, ...]."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    views: dict[str, dict] = defaultdict(lambda: {"hidden": []})
    names = {"ViewBlueprint:class_identifier": "class", "ViewBlueprint:space_origin": "origin",
             "ViewBlueprint:display_name": "name"}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            entity = str(chunk.entity_path)
            parts = entity.split("/")
            if len(parts) < 3 or parts[1] != "view":
                continue
            view = views["/".join(parts[:3])]
            view["entity"] = "/".join(parts[:3])
            batch = chunk.to_record_batch()
            for name, column in zip(batch.schema.names, batch.columns):
                if name not in names and name != "EntityBehavior:visible":
                    continue
                values = [v for v in column.flatten().to_pylist() if v is not None]
                if name in names and len(parts) == 3 and values:
                    view[names[name]] = values[-1]
                elif name == "EntityBehavior:visible" and values and not values[-1]:
                    over = entity.split("/ViewContents/overrides/", 1)[-1].removesuffix("/visualizers")
                    view["hidden"].append("/" + over)
    return [v for v in views.values() if "class" in v]


def blueprint_tabs(path: str | os.PathLike) -> list[list[str]]:
    """The layout's tab groups, each the names of its views in order (the first is the one that opens)."""
    from rerun.chunk import RrdReader

    names = {v["entity"]: v.get("name", "") for v in blueprint_views(path)}
    reader = RrdReader(str(path))
    out = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            if not str(chunk.entity_path).startswith("/container/"):
                continue
            batch = chunk.to_record_batch()
            cols = dict(zip(batch.schema.names, batch.columns))
            kind = cols.get("ContainerBlueprint:container_kind")
            if kind is not None and kind.flatten().to_pylist()[-1] == 1:  # rerun's ContainerKind.Tabs
                out.append([names.get("/" + c, c) for c in cols["ContainerBlueprint:contents"].flatten().to_pylist()])
    return out


def survey_origins(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """`/world/<survey>` -> its float64 origin, for each survey world in an .rrd (one pass, origins only)."""
    from rerun.chunk import RrdReader

    out: dict[str, np.ndarray] = {}
    for chunk in RrdReader(str(path)).stream():
        entity = str(chunk.entity_path)
        if not (entity.startswith("/world/") and entity.count("/") == 2):
            continue
        batch = chunk.to_record_batch()
        if "origin_x" in batch.schema.names:
            out[entity] = np.array([batch.column(f"origin_{a}").to_pylist()[-1][-1] for a in "xyz"], dtype=np.float64)
    return out


def focus_blueprint(sightings: list[dict], recordings: list[str], path: str | os.PathLike | None = None) -> Path:
    """A layout (.rbl) with one 3D view per sighting of a pothole (survey_id, pothole_id, x, y, z), looking at
    it from a few metres away in its survey's recording; written to `path` or a temporary file."""
    import tempfile

    import rerun.blueprint as rrb

    origins = {k: v for rec in recordings for k, v in survey_origins(rec).items()}
    views = []
    for r in sightings:
        root = f"/world/{r['survey_id']}"
        target = np.array([r["x"], r["y"], r["z"]], dtype=np.float64) - origins.get(root, np.zeros(3))
        views.append(rrb.Spatial3DView(
            origin=root, name=f"{r['survey_id']}:{r['pothole_id']}",
            contents=["$origin/cloud/road", "$origin/potholes/**", "$origin/camera/**"],
            eye_controls=rrb.EyeControls3D(position=target + [-2.5, -2.5, 2.0], look_target=target, eye_up=[0, 0, 1])))
    blueprint = rrb.Blueprint(rrb.Tabs(*views) if len(views) > 1 else views[0], collapse_panels=False)
    out = Path(path) if path else Path(tempfile.mkdtemp(prefix="roadhealth-open-")) / "focus.rbl"
    blueprint.save("roadhealth", str(out))
    return out
