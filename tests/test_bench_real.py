"""The mould comparison of bench.real on a synthetic bowl: the cast turned back over, then registered."""

from __future__ import annotations

import numpy as np
import pytest

from bench.real import _yaw, depth_figures, mould_surface, register_mould
from storage.pointcloud import Cloud, write_cloud

DEPTH_M, RX, RY = 0.025, 0.04, 0.03  # an elliptic bowl 80 x 60 mm, 25 mm deep


def bowl_depth(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return DEPTH_M * np.clip(1 - (x / RX) ** 2 - (y / RY) ** 2, 0, None)


def test_mould_scan_becomes_the_hole(tmp_path):
    # the cast lies flat side down, so the scan is a dome in mm above z = 0; an off-centre bump marks the side
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-RX, RX, 60_000), rng.uniform(-RY, RY, 60_000)
    h = bowl_depth(x, y) + 0.004 * np.exp(-((x - 0.02) ** 2 + (y - 0.01) ** 2) / 1e-5)
    inside = h > 0
    scan = write_cloud(tmp_path / "mould.ply", Cloud(xyz=1000 * np.c_[x, y, h][inside]))
    hole = mould_surface(scan)
    assert -hole[:, 2].min() == pytest.approx(DEPTH_M + 0.004 * np.exp(-5e-4 / 1e-5), abs=0.001)
    deepest_bump = hole[np.argmin(hole[:, 2] + bowl_depth(hole[:, 0], hole[:, 1]))]
    assert deepest_bump[:2] == pytest.approx([0.02, -0.01], abs=0.002)  # turned over about x: y changes sign
    fig = depth_figures(hole, 0.0025)
    assert fig["area_m2"] == pytest.approx(np.pi * RX * RY * (1 - 0.0025 / DEPTH_M), rel=0.05)
    assert fig["volume_m3"] == pytest.approx(np.pi * RX * RY * DEPTH_M / 2, rel=0.05)


def test_register_mould_recovers_yaw_and_offset():
    rng = np.random.default_rng(1)
    g = np.arange(-0.08, 0.08, 0.0015)
    X, Y = (a.ravel() for a in np.meshgrid(g, g))
    ours = np.c_[X, Y, -bowl_depth(X, Y) + rng.normal(0, 0.0005, len(X))]  # road with the hole, 0.5 mm noise
    m = np.arange(-RX, RX, 0.001)
    MX, MY = (a.ravel() for a in np.meshgrid(m, m))
    keep = bowl_depth(MX, MY) > 0
    mould = np.c_[MX, MY, -bowl_depth(MX, MY)][keep]
    mould = mould @ _yaw(np.radians(35)).T + [0.012, -0.008, 0.0]  # misplaced and turned
    reg = register_mould(mould, ours)
    assert reg["rms_m"] < 0.001 and reg["matched_fraction"] > 0.95
    moved_back = reg["moved"]
    assert np.abs(moved_back[:, 2] + bowl_depth(moved_back[:, 0], moved_back[:, 1])).mean() < 0.001
