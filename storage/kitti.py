"""KITTI-layout I/O: stereo frames, calibration, label_2 boxes, velodyne scans, detection tables.

Box convention (the rest of the sign pipeline uses it): a sign is a thin box in the rectified
reference camera frame (x right, y down, z forward, metres) with centre (x, y, z), width `w` along
its own x-axis, height `h` along y, thickness `t` along its normal, and `yaw` = KITTI rotation_y
(rotation about the camera y-axis; the sign's normal is (sin yaw, 0, cos yaw)). KITTI label_2 rows
store the *bottom* centre and dimensions (h, w, l) with l along the object's x-axis, so on disk
l = our w and w = our t.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.atomic import atomic_path
from storage.tables import read_rows, write_table

SIGN_TYPES = ("Sign", "TrafficSign", "Traffic_Sign", "traffic_sign")
DETECTION_COLUMNS = ("frame", "u1", "v1", "u2", "v2", "cls", "score")


class KittiError(ValueError):
    """A KITTI-layout folder or file that cannot be used; one line for the user."""


@dataclass(frozen=True)
class StereoCalib:
    """Rectified stereo calibration of one frame: P2/P3 (left/right colour), optional LiDAR extrinsics."""

    P2: np.ndarray  # (3, 4)
    P3: np.ndarray  # (3, 4)
    R0_rect: np.ndarray  # (3, 3)
    Tr_velo_to_cam: np.ndarray | None = None  # (3, 4)

    @property
    def K(self) -> np.ndarray:
        return self.P2[:, :3]

    @property
    def fx(self) -> float:
        return float(self.P2[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P2[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P2[1, 2])

    @property
    def baseline(self) -> float:
        """Distance between the two colour cameras in metres (from P2/P3)."""
        return float((self.P2[0, 3] - self.P3[0, 3]) / self.P2[0, 0])

    @property
    def t2(self) -> np.ndarray:
        """Position of the reference origin in the left colour camera frame: X_cam2 = X_ref + t2."""
        return np.linalg.solve(self.K, self.P2[:, 3])

    def velo_to_ref(self, xyz: np.ndarray) -> np.ndarray:
        """LiDAR points (N, 3) into the rectified reference camera frame."""
        if self.Tr_velo_to_cam is None:
            raise KittiError("calibration has no Tr_velo_to_cam; cannot use velodyne points")
        cam = xyz @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        return cam @ self.R0_rect.T


def parse_calib(path: str | os.PathLike) -> StereoCalib:
    """Read a KITTI calib file (object `calib/NNNNNN.txt` or odometry `calib.txt`)."""
    path = Path(path)
    values: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            raise KittiError(f"{path}: bad number in line {key.strip()!r}") from None
    for key in ("P2", "P3"):
        if key not in values or values[key].size != 12:
            raise KittiError(f"{path}: missing or malformed {key} (need 12 numbers)")
    r0 = values.get("R0_rect", values.get("R_rect"))
    tr = values.get("Tr_velo_to_cam", values.get("Tr"))
    return StereoCalib(P2=values["P2"].reshape(3, 4), P3=values["P3"].reshape(3, 4),
                       R0_rect=r0.reshape(3, 3) if r0 is not None and r0.size == 9 else np.eye(3),
                       Tr_velo_to_cam=tr.reshape(3, 4) if tr is not None and tr.size == 12 else None)


def write_calib(path: str | os.PathLike, calib: StereoCalib) -> None:
    """Write an object-style calib file with P0..P3, R0_rect and Tr_velo_to_cam."""
    def row(m: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.asarray(m).ravel())

    P0 = calib.P2.copy()
    P0[:, 3] = 0.0
    tr = calib.Tr_velo_to_cam if calib.Tr_velo_to_cam is not None else np.hstack([np.eye(3), np.zeros((3, 1))])
    text = (f"P0: {row(P0)}\nP1: {row(calib.P3)}\nP2: {row(calib.P2)}\nP3: {row(calib.P3)}\n"
            f"R0_rect: {row(calib.R0_rect)}\nTr_velo_to_cam: {row(tr)}\n")
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@dataclass(frozen=True)
class KittiStereo:
    """A KITTI-layout folder: image_2/, image_3/, calib/ per frame or calib.txt, optional velodyne/."""

    root: Path

    @classmethod
    def open(cls, root: str | os.PathLike) -> KittiStereo:
        root = Path(root)
        if not (root / "image_2").is_dir():
            raise KittiError(f"{root}: not a KITTI stereo folder (no image_2/)")
        if not (root / "image_3").is_dir():
            raise KittiError(f"{root}: no image_3/ (right images) for stereo")
        if not (root / "calib").is_dir() and not (root / "calib.txt").is_file():
            raise KittiError(f"{root}: no calib/ folder or calib.txt")
        ds = cls(root)
        if not ds.frames():
            raise KittiError(f"{root}: image_2/ holds no .png frames")
        return ds

    def frames(self) -> list[str]:
        right = {p.stem for p in (self.root / "image_3").glob("*.png")}
        return sorted(p.stem for p in (self.root / "image_2").glob("*.png") if p.stem in right)

    def calib(self, frame: str) -> StereoCalib:
        per_frame = self.root / "calib" / f"{frame}.txt"
        return parse_calib(per_frame if per_frame.is_file() else self.root / "calib.txt")

    def image(self, frame: str, camera: int = 2) -> np.ndarray:
        """BGR uint8 image of the left (2) or right (3) colour camera."""
        path = self.root / f"image_{camera}" / f"{frame}.png"
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise KittiError(f"{path}: cannot read image")
        return img

    def has_velodyne(self, frame: str) -> bool:
        return (self.root / "velodyne" / f"{frame}.bin").is_file()

    def velodyne(self, frame: str) -> np.ndarray:
        return read_velodyne(self.root / "velodyne" / f"{frame}.bin")


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """KITTI velodyne scan: (N, 4) float32 x, y, z, reflectance in the LiDAR frame."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise KittiError(f"{path}: size is not a multiple of 4 float32 values")
    return raw.reshape(-1, 4)


def write_velodyne(path: str | os.PathLike, points: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.asarray(points, dtype=np.float32).reshape(-1, 4).tofile(tmp)


def read_labels(path: str | os.PathLike, types: tuple[str, ...] | None = SIGN_TYPES) -> list[dict]:
    """label_2 rows of the given object types as dicts in our box convention (centre, w, h, t, yaw)."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 15:
            raise KittiError(f"{path}:{n}: a label row needs 15 fields, got {len(parts)}")
        if types is not None and parts[0] not in types:
            continue
        v = [float(x) for x in parts[1:16]]
        h, t, w = v[7], v[8], v[9]
        rows.append({"type": parts[0], "u1": v[3], "v1": v[4], "u2": v[5], "v2": v[6],
                     "x": v[10], "y": v[11] - h / 2.0, "z": v[12], "w": w, "h": h, "t": t, "yaw": v[13],
                     "score": v[14] if len(v) > 14 else 1.0})
    return rows


def write_labels(path: str | os.PathLike, rows: list[dict], type_name: str = "TrafficSign") -> None:
    """Write rows in our box convention as KITTI label_2 lines (bottom centre, h w l)."""
    lines = []
    for r in rows:
        alpha = r["yaw"] - np.arctan2(r["x"], r["z"])
        lines.append(f"{type_name} 0.00 0 {alpha:.4f} {r['u1']:.2f} {r['v1']:.2f} {r['u2']:.2f} {r['v2']:.2f} "
                     f"{r['h']:.4f} {r['t']:.4f} {r['w']:.4f} {r['x']:.4f} {r['y'] + r['h'] / 2.0:.4f} "
                     f"{r['z']:.4f} {r['yaw']:.4f}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + ("\n" if lines else ""))


def read_detections(path: str | os.PathLike) -> list[dict]:
    """Boxes from CSV/Parquet (`frame,u1,v1,u2,v2,cls,score`) or a label_2 folder of KITTI files."""
    path = Path(path)
    if not path.exists():
        raise KittiError(f"{path}: no such file or folder")
    if path.is_dir():
        rows = []
        for f in sorted(path.glob("*.txt")):
            for r in read_labels(f):
                rows.append({**r, "frame": f.stem, "cls": r.get("cls", "sign")})
        return rows
    if path.suffix.lower() == ".parquet":
        rows = read_rows(path)
    elif path.suffix.lower() in (".csv", ".txt"):
        with open(path, newline="") as f:  # lines starting with # are comments (a labeller's notes)
            rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    else:
        raise KittiError(f"{path}: detections must be .csv, .parquet or a label_2 folder")
    missing = [c for c in ("frame", "u1", "v1", "u2", "v2") if rows and c not in rows[0]]
    if missing:
        raise KittiError(f"{path}: missing column(s) {', '.join(missing)}")
    out = []
    for r in rows:
        row = dict(r)
        row["frame"] = _frame_name(r["frame"])
        for c in ("u1", "v1", "u2", "v2", "x", "y", "z", "w", "h", "t", "yaw"):
            if c in row and row[c] not in (None, ""):
                row[c] = float(row[c])
        row["cls"] = str(r.get("cls") or "sign")
        row["score"] = float(r.get("score") or 1.0)
        out.append(row)
    return out


def write_detections(path: str | os.PathLike, rows: list[dict]) -> Path:
    """Detections as Parquet (or CSV by suffix) with exactly the detection columns."""
    path = Path(path)
    cols = {c: [r[c] for r in rows] for c in DETECTION_COLUMNS}
    cols["frame"] = [str(f) for f in cols["frame"]]
    if path.suffix.lower() == ".csv":
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(DETECTION_COLUMNS)
            w.writerows(zip(*(cols[c] for c in DETECTION_COLUMNS)))
        return path
    import pyarrow as pa

    schema = pa.schema([("frame", pa.string()), ("u1", pa.float64()), ("v1", pa.float64()), ("u2", pa.float64()),
                        ("v2", pa.float64()), ("cls", pa.string()), ("score", pa.float64())])
    return write_table(path, cols if rows else [], schema=schema)


def _frame_name(value) -> str:
    text = str(value).strip()
    return f"{int(float(text)):06d}" if text.replace(".", "", 1).isdigit() else text
