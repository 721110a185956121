"""Each pothole on the keyframes that saw it: the pictures an auditor checks a call against.

A pothole's outline (its ring at the road's height, in the metric frame the cameras are in) is projected
into every keyframe camera; where it lies whole in the picture, nearer than `max_range_m` and at least
`min_size_px` across, that keyframe saw it. Every such sighting is a row of the views table, and its
outline is drawn on the camera image at that keyframe's frame, labelled with the id and depth. The nearest
sighting of each pothole is its evidence: a crop of that picture with the outline, gathered with the
others' into one mosaic, the deepest first, which the default layout opens to, so the pictures behind the
calls are on screen without scrubbing the timeline.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.potholes.distresses import SEVERITY_RGB, parse_wkt
from stages.survey.sfm import camera_matrices
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, write_table

COLUMNS = ("pothole_id", "keyframe", "frame_index", "range_m", "u1", "v1", "u2", "v2", "evidence")


@dataclass(frozen=True)
class PotholeViewsParams:
    max_range_m: float = 12.0  # farther, a pothole is a few pixels of a low-angle view: no evidence
    min_size_px: float = 8.0  # ... nor is an outline smaller than this across
    margin_px: float = 2.0  # the outline this far inside the picture's border
    tile_px: tuple[int, int] = (240, 180)  # one evidence crop in the mosaic (width, height)
    columns: int = 4
    max_tiles: int = 16  # the deepest potholes' evidence; the views table has every sighting


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, xyz: np.ndarray) -> np.ndarray | None:
    """Pixels of world points in a camera (x_cam = R x + t), or None where any is behind it."""
    cam = xyz @ R.T + t
    if (cam[:, 2] <= 1e-3).any():
        return None
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:3]


def sightings(potholes: list[dict], cameras: list[dict], sizes: dict[int, tuple[int, int]],
              params: PotholeViewsParams) -> list[dict]:
    """Every (pothole, keyframe) where the keyframe saw the pothole whole, with its outline in the picture's
    pixels (`sizes`: keyframe -> the picture's width, height; the camera rows' intrinsics are scaled to it)."""
    views = []  # (keyframe, picture size, K scaled to it, R, t, centre), once per camera
    for cam in cameras:
        if cam["keyframe"] in sizes:
            w, h = sizes[cam["keyframe"]]
            K, R, t = camera_matrices(cam)
            K[:2] *= w / float(cam["width"])
            views.append((cam["keyframe"], (w, h), K, R, t, -R.T @ t))
    out = []
    for p in potholes:
        ring = parse_wkt(p.get("outline_wkt") or "")
        if len(ring) < 3:
            continue
        ring3 = np.column_stack([ring, np.full(len(ring), p["z"])])
        centre = np.array([p["x"], p["y"], p["z"]])
        for keyframe, (w, h), K, R, t, camera_centre in views:
            distance = float(np.linalg.norm(centre - camera_centre))
            uv = project(K, R, t, ring3) if distance <= params.max_range_m else None
            if uv is None:
                continue
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            inside = (lo >= params.margin_px).all() and (hi <= [w - params.margin_px, h - params.margin_px]).all()
            if inside and (hi - lo).max() >= params.min_size_px:
                out.append({"pothole": p, "keyframe": keyframe, "range_m": distance, "uv": uv})
    return out


def _label(p: dict) -> str:
    return f"{p['pothole_id']} {1000 * p['max_depth_m']:.0f} mm" + (" water" if p.get("water_filled") else "")


def evidence_tile(image: np.ndarray, seen: dict, params: PotholeViewsParams) -> np.ndarray:
    """The crop of `image` around a sighting's outline (twice its size, at least a tile's aspect), the outline
    drawn in its severity's colour, labelled with the id, depth, keyframe and range."""
    tw, th = params.tile_px
    h, w = image.shape[:2]
    lo, hi = seen["uv"].min(axis=0), seen["uv"].max(axis=0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo), 24.0)
    half = np.maximum(half, [half[1] * tw / th, half[0] * th / tw])  # the tile's aspect
    x0, y0 = np.clip(np.floor(centre - half), 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(centre + half), [x0 + 1, y0 + 1], [w, h]).astype(int)
    scale = min(tw / (x1 - x0), th / (y1 - y0))
    crop = cv2.resize(np.ascontiguousarray(image[y0:y1, x0:x1]), None, fx=scale, fy=scale,
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    tile = np.zeros((th, tw, 3), np.uint8)
    tile[:crop.shape[0], :crop.shape[1]] = crop[:th, :tw]
    p = seen["pothole"]
    colour = tuple(int(c) for c in SEVERITY_RGB.get(p["severity_astm"], (255, 0, 255)))
    ring = np.round((seen["uv"] - [x0, y0]) * scale).astype(np.int32)
    cv2.polylines(tile, [ring], True, colour, 2, cv2.LINE_AA)
    for text, top in ((_label(p), True), (f"keyframe {seen['keyframe']}, {seen['range_m']:.1f} m", False)):
        (tw_, th_), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        y = th_ + 4 if top else th - base - 3
        cv2.rectangle(tile, (0, y - th_ - 3), (tw_ + 8, y + base + 1), (0, 0, 0), -1)
        cv2.putText(tile, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def mosaic(tiles: list[np.ndarray], params: PotholeViewsParams) -> np.ndarray:
    tw, th = params.tile_px
    if not tiles:
        out = np.full((th, tw, 3), 40, np.uint8)
        cv2.putText(out, "no potholes seen", (10, th // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
        return out
    cols = min(params.columns, len(tiles))
    rows = -(-len(tiles) // cols)
    out = np.full((rows * th, cols * tw, 3), 40, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        out[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = tile
    return out


def pothole_views(io: StageIO, params: PotholeViewsParams) -> None:
    potholes = read_rows(io.input("potholes"))
    cameras = read_rows(io.input("cameras"))
    frames_path = io.input("frames")
    frames = {r["keyframe"]: r for r in read_rows(frames_path)}
    if not cameras:
        raise StageError("pothole_views: the camera table is empty")

    def picture(keyframe: int) -> np.ndarray:
        bgr = cv2.imread(str(frames_path.parent / frames[keyframe]["image"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise StageError(f"pothole_views: keyframe {keyframe}'s image {frames[keyframe]['image']} is unreadable")
        return bgr[:, :, ::-1]

    shown = [c["keyframe"] for c in cameras if c["keyframe"] in frames]
    if not shown:
        raise StageError("pothole_views: no camera of the table has a keyframe image")
    size = picture(shown[0]).shape[1::-1]  # ingest writes every keyframe at one size
    sizes = {k: size for k in shown}
    seen = sightings(potholes, cameras, sizes, params)
    best: dict[str, dict] = {}
    for s in seen:
        pid = s["pothole"]["pothole_id"]
        if pid not in best or s["range_m"] < best[pid]["range_m"]:
            best[pid] = s
    deepest = sorted(best.values(), key=lambda s: -s["pothole"]["max_depth_m"])[:params.max_tiles]
    tiles = [evidence_tile(picture(s["keyframe"]), s, params) for s in deepest]
    rows = [{"pothole_id": s["pothole"]["pothole_id"], "keyframe": s["keyframe"],
             "frame_index": int(frames[s["keyframe"]]["frame_index"]), "range_m": s["range_m"],
             "u1": float(s["uv"][:, 0].min()), "v1": float(s["uv"][:, 1].min()),
             "u2": float(s["uv"][:, 0].max()), "v2": float(s["uv"][:, 1].max()),
             "evidence": s is best[s["pothole"]["pothole_id"]]} for s in seen]
    write_table(io.output("views", "pothole_views.parquet", kind="table"), rows or {c: [] for c in COLUMNS})
    _, png = cv2.imencode(".png", mosaic(tiles, params)[:, :, ::-1])
    io.output("evidence", "evidence.png", kind="image").write_bytes(png.tobytes())
    io.metric("potholes_seen", len(best))
    io.metric("potholes_unseen", sorted({p["pothole_id"] for p in potholes} - set(best)))
    io.metric("sightings", len(seen))
    io.rec.image("potholes/evidence", io.outputs["evidence"])
    by_frame: dict[int, list[dict]] = {}
    for s in seen:
        by_frame.setdefault(int(frames[s["keyframe"]]["frame_index"]), []).append(s)
    for frame, marks in sorted(by_frame.items()):
        io.rec.set_frame(frame)
        io.rec.lines2d("camera/image/potholes", [np.vstack([s["uv"], s["uv"][:1]]) for s in marks],
                       labels=[_label(s["pothole"]) for s in marks],
                       colors=[SEVERITY_RGB.get(s["pothole"]["severity_astm"], (255, 0, 255)) for s in marks])


STAGE = Stage(name="pothole_views", fn=pothole_views, params=PotholeViewsParams,
              inputs=("potholes", "cameras", "frames"), outputs=("views", "evidence"),
              doc="Each pothole's outline on the keyframes that saw it, and a mosaic of its nearest view.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
