"""Shared fixtures: small real clouds written to real files."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from storage.pointcloud import Cloud, write_las

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("OMP_NUM_THREADS", "2")


def plane_cloud(n: int = 20_000, seed: int = 0, scale: float = 1.0) -> Cloud:
    """A 20 m x 5 m noisy road-like patch (3 mm noise), coloured, with one extra column."""
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(0, 20, n), rng.uniform(0, 5, n), rng.normal(0, 0.003, n)] * scale
    return Cloud(xyz=xyz, rgb=rng.integers(0, 255, (n, 3)), extra={"confidence": rng.random(n).astype(np.float32)})


@pytest.fixture
def cloud_file(tmp_path) -> Path:
    return write_las(tmp_path / "road.laz", plane_cloud())


@pytest.fixture
def cli(tmp_path):
    """Run the real `roadhealth` CLI in a subprocess; returns (rc, stdout, stderr)."""
    import subprocess

    def run(*args, env=None, check=False):
        proc = subprocess.run([sys.executable, "-m", "flows.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                              text=True, env={**os.environ, **(env or {})}, timeout=600)
        if check and proc.returncode != 0:
            raise AssertionError(f"roadhealth {' '.join(map(str, args))} failed:\n{proc.stderr}")
        return proc.returncode, proc.stdout, proc.stderr

    return run
