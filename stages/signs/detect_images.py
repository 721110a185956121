"""Traffic signs on plain photos: a folder of JPEG/PNG (mono, no calibration) -> boxes and annotated images.

The stereo flow's default detector (colour proposals + SignVerifier, sign_verifier.pt: the pipeline's
default `model`), or SignNet weights, or a TorchScript detector, as the optional `model` input. The
table `detections.parquet` has one row per sign: `frame` (the file's
stem), `u1, v1, u2, v2` in pixel indices with u2, v2 exclusive (a box covering columns a..b has
u1 = a, u2 = b + 1), `score`, `cls` (the shape), `category` (GTSDB's prohibitory, danger,
mandatory, other) and `class_id`/`class_name` (GTSDB's 43 classes; -1 and "" for rectangular plates,
which GTSDB has none of).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stages.signs import sign_net
from stages.signs.sign_detect import Detector, NetParams
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import write_table

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
COLUMNS = ("frame", "u1", "v1", "u2", "v2", "score", "cls", "category", "class_id", "class_name")
_COLOURS = {"prohibitory": (0, 0, 255), "danger": (0, 140, 255), "mandatory": (255, 90, 0), "other": (0, 200, 0)}


@dataclass(frozen=True)
class DetectImagesParams:
    min_score: float = NetParams.min_score
    max_height: int = NetParams.max_height
    nms_iou: float = NetParams.nms_iou
    min_side_px: float = NetParams.min_side_px
    frames: str = ""  # comma-separated file stems (default: every image in the folder)
    annotate: bool = True  # write the annotated images


def image_files(path: Path, frames: str = "") -> list[Path]:
    """The photos of a folder (or one photo), by name; `frames` picks stems."""
    path = Path(path)
    if path.is_file():
        files = [path]
    elif path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
    else:
        raise StageError(f"{path}: no such file or folder")
    if not files or any(f.suffix.lower() not in IMAGE_SUFFIXES for f in files):
        raise StageError(f"{path}: no JPEG or PNG images")
    stems = [f.stem for f in files]
    if len(set(stems)) != len(stems):
        dup = next(s for s in stems if stems.count(s) > 1)
        raise StageError(f"{path}: two images named {dup!r} (frames are file stems)")
    if frames:
        wanted = [f.strip() for f in frames.split(",") if f.strip()]
        missing = sorted(set(wanted) - set(stems))
        if missing:
            raise StageError(f"{path}: no image(s) {', '.join(missing)}")
        files = [f for f in files if f.stem in set(wanted)]
    return files


def annotate(img: np.ndarray, rows: list[dict]) -> np.ndarray:
    out = img.copy()
    for r in rows:
        colour = _COLOURS.get(r["category"], (0, 200, 0))
        cv2.rectangle(out, (int(r["u1"]), int(r["v1"])), (int(r["u2"]) - 1, int(r["v2"]) - 1), colour, 2)
        label = f"{r['class_name'] or r['cls']} {r['score']:.2f}"
        cv2.putText(out, label, (int(r["u1"]), max(12, int(r["v1"]) - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    return out


def detect_images(io: StageIO, params: DetectImagesParams) -> None:
    files = image_files(io.input("images"), params.frames)
    if "model" not in io.inputs:
        raise StageError("detect_images: no detector model given")
    detector = Detector(io.input("model"))
    p = NetParams(min_score=params.min_score, max_height=params.max_height, nms_iou=params.nms_iou,
                         min_side_px=params.min_side_px)
    rows = []
    images_dir = io.output("images", "images", kind="images")
    images_dir.mkdir(parents=True, exist_ok=True)
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise StageError(f"{f}: not a readable image")
        found = []
        for d in detector(img, p):
            cid = int(d.get("class_id", -1)) if d["cls"] != "rectangle" else -1
            found.append({"frame": f.stem, "u1": d["u1"] + 0.5, "v1": d["v1"] + 0.5, "u2": d["u2"] + 0.5,
                          "v2": d["v2"] + 0.5, "score": float(d["score"]), "cls": d["cls"],
                          "category": d.get("category", "other"), "class_id": cid,
                          "class_name": sign_net.GTSDB_NAMES[cid] if cid >= 0 else ""})
        if found:
            io.rec.boxes2d(f"/detect/{f.stem}/boxes2d", np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in found]),
                           labels=[r["class_name"] or r["cls"] for r in found])
        if params.annotate:
            cv2.imwrite(str(images_dir / f"{f.stem}.jpg"), annotate(img, found), [cv2.IMWRITE_JPEG_QUALITY, 90])
        rows.extend(found)
    table = {c: [r[c] for r in rows] for c in COLUMNS}
    import pyarrow as pa

    schema = pa.schema([("frame", pa.string()), ("u1", pa.float64()), ("v1", pa.float64()), ("u2", pa.float64()),
                        ("v2", pa.float64()), ("score", pa.float64()), ("cls", pa.string()), ("category", pa.string()),
                        ("class_id", pa.int64()), ("class_name", pa.string())])
    write_table(io.output("detections", "detections.parquet", kind="table"), table if rows else [], schema=schema)
    io.metric("n_images", len(files))
    io.metric("n_detections", len(rows))
    io.metric("source", detector.source)


STAGE = Stage(name="detect_images", fn=detect_images, params=DetectImagesParams, inputs=("images",),
              outputs=("detections", "images"), optional_inputs=("model",))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
