"""Shared helpers for the pothole stages: the level transform file and a regular grid over the road.

Clouds stay in the input file's axes (in metres) on disk; stages that need the levelled frame
(road plane = z 0, x along the road) apply the 4x4 transform written by the level stage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from storage.atomic import atomic_path


def write_transform(path: Path, info: dict) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(info, indent=2, sort_keys=True))
    return path


def read_transform(path: Path) -> np.ndarray:
    """The 4x4 matrix taking input-frame metres to the levelled road frame."""
    matrix = np.asarray(json.loads(Path(path).read_text())["input_to_level"], dtype=np.float64)
    if matrix.shape != (4, 4):
        raise ValueError(f"{path}: input_to_level is not a 4x4 matrix")
    return matrix


def apply(matrix: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


def invert(matrix: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = matrix[:3, :3].T
    inv[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return inv


@dataclass(frozen=True)
class Grid:
    """Square cells of `cell` metres covering [x0, x0 + nx*cell) x [y0, y0 + ny*cell); arrays are (ny, nx)."""

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def covering(cls, xy: np.ndarray, cell: float, pad: int = 2) -> Grid:
        lo = xy.min(axis=0) - pad * cell
        hi = xy.max(axis=0) + pad * cell
        nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()
        if nx * ny > 60_000_000:
            raise ValueError(f"grid of {nx}x{ny} cells at {cell} m is too large; is the cloud in metres?")
        return cls(float(lo[0]), float(lo[1]), float(cell), int(nx), int(ny))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    def flat_index(self, xy: np.ndarray) -> np.ndarray:
        ix = np.clip(((xy[:, 0] - self.x0) / self.cell).astype(np.int64), 0, self.nx - 1)
        iy = np.clip(((xy[:, 1] - self.y0) / self.cell).astype(np.int64), 0, self.ny - 1)
        return iy * self.nx + ix

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates as (ny, nx) arrays."""
        xs = self.x0 + (np.arange(self.nx) + 0.5) * self.cell
        ys = self.y0 + (np.arange(self.ny) + 0.5) * self.cell
        return np.meshgrid(xs, ys)

    def counts(self, flat: np.ndarray) -> np.ndarray:
        return np.bincount(flat, minlength=self.nx * self.ny).reshape(self.shape)

    def mean(self, flat: np.ndarray, values: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
        """Per-cell mean of `values`; NaN where a cell has no points."""
        n = self.counts(flat) if counts is None else counts
        s = np.bincount(flat, weights=values, minlength=self.nx * self.ny).reshape(self.shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, s / np.maximum(n, 1), np.nan)

    def as_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "cell": self.cell, "nx": self.nx, "ny": self.ny}


def masked_smooth(values: np.ndarray, weight: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Normalised convolution: Gaussian average of `values` over cells where `weight` > 0.

    Masked-out cells (no data, potholes, clutter) are filled from their surroundings, which is what
    lets a smooth road surface be carried across a pothole and measured against.
    """
    w = np.where(weight > 0, weight, 0.0).astype(np.float64)
    v = np.where(w > 0, np.nan_to_num(values), 0.0)
    num = ndimage.gaussian_filter(v * w, sigma_cells, mode="nearest", truncate=3.0)
    den = ndimage.gaussian_filter(w, sigma_cells, mode="nearest", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-6, num / den, np.nan)


def robust_surface(values: np.ndarray, valid: np.ndarray, sigma_cells: float, bands: tuple[float, ...]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Smooth surface through `values`, re-fitted while excluding cells off it by more than each band.

    Returns (surface, cells used in the last pass).
    """
    used = valid.copy()
    surface = masked_smooth(values, used, sigma_cells)
    for band in bands:
        used = valid & (np.abs(values - surface) <= band)
        surface = masked_smooth(values, used, sigma_cells)
    return surface, used
