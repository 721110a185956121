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


def colour_limit_mm(depths_m, range_mm: float = 0.0) -> float:
    """The +- colour range (mm) of elevation pictures: `range_mm`, else the deepest depth (20 to 150 mm)."""
    deepest = 1000.0 * max(depths_m, default=0.0)
    return range_mm if range_mm > 0 else max(20.0, min(deepest, 150.0))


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
        # cell edges at whole multiples of the cell: where the cloud's outermost point lies (which an outlier
        # filter keeps or drops) must not move every cell edge, and with it a small pothole's depth
        lo = (np.floor(xy.min(axis=0) / cell) - pad) * cell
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

    def robust_mean(self, flat: np.ndarray, values: np.ndarray, clip: float) -> tuple[np.ndarray, np.ndarray]:
        """(per-cell mean after dropping points more than `clip` from the first mean, counts kept).

        One blunder a few centimetres off the surface would shift a six-point cell mean by millimetres.
        """
        counts = self.counts(flat)
        first = self.mean(flat, values, counts)
        keep = np.abs(values - first.ravel()[flat]) <= clip
        kept = np.bincount(flat[keep], minlength=self.nx * self.ny).reshape(self.shape)
        return self.mean(flat[keep], values[keep], kept), kept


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


def masked_plane_smooth(values: np.ndarray, weight: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Normalised convolution of order one: a Gaussian-weighted local plane through the masked cells.

    A local average is biased wherever the support is one-sided (the road's edge, a pothole's rim on
    a cross slope): it returns the inside's mean height, not the slope's value at the cell. A local
    plane is not. Falls back to the local average where the support cannot fix a plane.
    """
    w = np.where(weight > 0, weight, 0.0).astype(np.float64)
    z = np.where(w > 0, np.nan_to_num(values), 0.0)
    ny, nx = values.shape
    yy, xx = np.meshgrid(np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij")

    def g(a):
        return ndimage.gaussian_filter(a, sigma_cells, mode="constant", truncate=3.0)

    s0, sx, sy = g(w), g(w * xx), g(w * yy)
    sxx, sxy, syy = g(w * xx * xx), g(w * xx * yy), g(w * yy * yy)
    sz, sxz, syz = g(w * z), g(w * xx * z), g(w * yy * z)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(s0 > 1e-6, sz / s0, np.nan)
        # centred moments about each cell
        ux, uy = sx - xx * s0, sy - yy * s0
        uxx = sxx - 2 * xx * sx + xx * xx * s0
        uyy = syy - 2 * yy * sy + yy * yy * s0
        uxy = sxy - xx * sy - yy * sx + xx * yy * s0
        uz = sxz - xx * sz
        vz = syz - yy * sz
        # Cramer's rule for the intercept of the symmetric 3x3 normal equations, all cells at once
        det = s0 * (uxx * uyy - uxy * uxy) - ux * (ux * uyy - uxy * uy) + uy * (ux * uxy - uxx * uy)
        num = sz * (uxx * uyy - uxy * uxy) - ux * (uz * uyy - uxy * vz) + uy * (uz * uxy - uxx * vz)
        ok = (s0 > 1e-6) & (np.abs(det) > 1e-6 * np.maximum(s0, 1e-12) ** 3)
        out = np.where(ok, num / np.where(ok, det, 1.0), mean)
    return out


def robust_surface(values: np.ndarray, valid: np.ndarray, sigma_cells: float, bands: tuple[float, ...],
                   start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Smooth surface (local planes) through `values`, re-fitted on the `valid` cells within each band
    of it in turn (the first fit uses `start`, default all valid cells). Returns (surface, cells used last)."""
    factor = max(1, int(sigma_cells // 3))
    used = valid.copy() if start is None else start
    surface = _coarse_surface(values, used, sigma_cells, factor)
    for band in bands:
        used = valid & (np.abs(values - surface) <= band)
        surface = _coarse_surface(values, used, sigma_cells, factor)
    return surface, used


def _coarse_surface(values: np.ndarray, used: np.ndarray, sigma_cells: float, factor: int) -> np.ndarray:
    """masked_plane_smooth computed on blocks of factor x factor cells and interpolated back: the surface
    is smooth on the scale of sigma, so a grid three times finer than sigma loses nothing."""
    if factor == 1:
        return masked_plane_smooth(values, used, sigma_cells)
    ny, nx = values.shape
    py, px = -ny % factor, -nx % factor
    w = np.pad(used.astype(np.float64), ((0, py), (0, px)))
    v = np.pad(np.where(used, np.nan_to_num(values), 0.0), ((0, py), (0, px)))
    shape = (w.shape[0] // factor, factor, w.shape[1] // factor, factor)
    wc = w.reshape(shape).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        vc = np.where(wc > 0, v.reshape(shape).sum(axis=(1, 3)) / wc, np.nan)
    sc = masked_plane_smooth(vc, wc, sigma_cells / factor)
    known = np.isfinite(sc)
    iy = (np.arange(ny) + 0.5) / factor - 0.5
    ix = (np.arange(nx) + 0.5) / factor - 0.5
    coords = np.meshgrid(iy, ix, indexing="ij")
    num = ndimage.map_coordinates(np.where(known, sc, 0.0), coords, order=1, mode="nearest")
    den = ndimage.map_coordinates(known.astype(np.float64), coords, order=1, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-3, num / den, np.nan)
