"""A small generated road patch for the pothole tests: tilted, crowned, noisy, with known bowls.

Spherical-cap potholes (exact depth, area, volume), a shallow dip, a hole with no data, a raised
box (clutter), outliers and a curb step at both edges. Cheap enough for unit tests (~0.1 M points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Bowl:
    x: float
    y: float
    radius: float
    depth: float

    def depth_at(self, x, y):
        # spherical cap: sphere radius R with cap height `depth` over a disc of `radius`
        big = (self.radius**2 + self.depth**2) / (2 * self.depth)
        r2 = (x - self.x) ** 2 + (y - self.y) ** 2
        inside = r2 < self.radius**2
        return np.where(inside, np.sqrt(np.maximum(big**2 - r2, 0)) - (big - self.depth), 0.0)

    @property
    def area(self) -> float:
        return math.pi * self.radius**2

    @property
    def volume(self) -> float:
        return math.pi * self.depth / 6 * (3 * self.radius**2 + self.depth**2)


BOWLS = (Bowl(3.0, 0.8, 0.25, 0.04), Bowl(7.5, -1.0, 0.4, 0.06), Bowl(11.0, 0.3, 0.15, 0.03))
DIP = Bowl(5.5, -0.5, 0.3, 0.006)
HOLE = (9.0, 1.0, 0.3)  # x, y, radius of a region with no points


def road_patch(n: int = 120_000, length: float = 14.0, half_width: float = 2.5, noise: float = 0.003,
               outliers: float = 0.01, tilt_deg: float = 3.0, seed: int = 0, bowls=BOWLS, hole=HOLE):
    """(xyz (N, 3) in a tilted, offset frame, 4x4 true level->cloud matrix)."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(0, length, n), rng.uniform(-half_width - 0.6, half_width + 0.6, n)])
    if hole is not None:
        xy = xy[np.hypot(xy[:, 0] - hole[0], xy[:, 1] - hole[1]) > hole[2]]
    x, y = xy[:, 0], xy[:, 1]
    z = 0.01 * x - 0.02 * np.abs(y)  # grade and crown
    for b in (*bowls, DIP):
        z = z - b.depth_at(x, y)
    off = np.abs(y) > half_width
    z = np.where(off, z + 0.13 + rng.normal(0, 0.01, len(z)), z)  # curbs and rough verge
    z = z + rng.normal(0, noise, len(z))
    box = (x > 1.0) & (x < 2.0) & (y > -2.0) & (y < -1.2)
    z = np.where(box, z + 0.8, z)  # a box standing on the road (its top only)
    k = int(outliers * len(z))
    z[:k] += rng.uniform(-0.5, 0.5, k)
    xyz = np.column_stack([x, y, z])
    a = math.radians(tilt_deg)
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    yaw = math.radians(20)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ rot
    m[:3, 3] = [500.0, 200.0, 30.0]
    return xyz @ m[:3, :3].T + m[:3, 3], m
