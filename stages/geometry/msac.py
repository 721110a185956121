"""Our own vectorised MSAC plane fitting (no stage: the algorithm the plane-fit stage and others call).

MSAC (Torr & Zisserman 2000, "MLESAC: A new robust estimator with application to estimating image
geometry") scores a hypothesis by a truncated cost instead of RANSAC's inlier count, so among planes
with the same inliers the one that fits them more tightly wins. Two costs:

- ``"quadratic"``: Torr–Zisserman's  rho(r) = min(r^2, T^2)
- ``"linear"``: MATLAB pcfitplane's variant  rho(r) = min(|r|, T)

Hypotheses are drawn in batches and scored together as one matrix product over a random subsample of
the points (the expensive part of RANSAC becomes a (M x 3) @ (3 x B) product); the best few are then
scored on all points. The trial count adapts to the inlier ratio found, N = log(1 - p) / log(1 - w^3),
capped at ``max_trials`` (pcfitplane's defaults: p = 0.99, 1000 trials). A final least-squares refit on
the inliers (optional) removes the 3-point sampling noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

COSTS = ("quadratic", "linear")


@dataclass(frozen=True)
class PlaneFit:
    """Plane n.x + d = 0 with unit normal n (n_z >= 0), its inliers and how it was found."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray  # bool (N,)
    cost: float  # MSAC cost over all points (mean per point)
    trials: int
    rms: float  # RMS point-to-plane distance of the inliers

    @property
    def coefficients(self) -> tuple[float, float, float, float]:
        return (float(self.normal[0]), float(self.normal[1]), float(self.normal[2]), float(self.d))


def truncated_cost(residuals: np.ndarray, max_distance: float, cost: str) -> np.ndarray:
    """Per-hypothesis MSAC cost summed over axis 0 of a residual matrix (points x hypotheses)."""
    r = np.abs(residuals)
    if cost == "quadratic":
        return np.minimum(r * r, max_distance * max_distance).sum(axis=0)
    if cost == "linear":
        return np.minimum(r, max_distance).sum(axis=0)
    raise ValueError(f"unknown MSAC cost {cost!r}; use one of {', '.join(COSTS)}")


def required_trials(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Trials needed to draw one all-inlier sample with probability `confidence`."""
    w = min(max(inlier_ratio, 0.0), 1.0) ** sample_size
    if w >= 1.0:
        return 1.0
    if w <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - w)


def least_squares_plane(xyz: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares plane through points: normal = smallest eigenvector of the covariance."""
    centroid = xyz.mean(axis=0)
    centred = xyz - centroid
    _, vecs = np.linalg.eigh(centred.T @ centred)
    normal = vecs[:, 0]
    if normal[2] < 0:
        normal = -normal
    return normal, float(-normal @ centroid)


def tukey_weights(residuals: np.ndarray, scale: float) -> np.ndarray:
    """Tukey's biweight (1 - (r/scale)^2)^2, zero beyond `scale`."""
    u = residuals / scale
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def refine_plane(xyz: np.ndarray, normal: np.ndarray, d: float, scale: float, graduated: int = 0,
                 max_iter: int = 300, tol: float = 1e-9) -> tuple[np.ndarray, float]:
    """Tukey-biweight M-estimate of a plane (IRLS), started from (normal, d): weight (1 - (r/scale)^2)^2.

    MSAC keeps the best of its random hypotheses; on a surface that is not one plane (a crowned,
    graded road) many hypotheses score about the same, and which one wins flips with the seed,
    the point order or 0.1 mm of coordinate rounding. Iterated to convergence, the smooth weights
    lead nearby starts to one fixed point. `graduated` > 0 first converges at 2**graduated times
    the scale and halves it down to `scale` (graduated non-convexity): the wide cost has one basin,
    and the estimate follows it down, so starts in either lane's basin end in the same plane, a
    function of the points' geometry.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    origin = pts.mean(axis=0)
    pts = pts - origin
    normal, d = np.asarray(normal, dtype=np.float64), float(d + normal @ origin)
    for level in range(graduated, -1, -1):
        width = scale * 2.0**level
        for _ in range(max_iter):
            w = tukey_weights(pts @ normal + d, width)
            if w.sum() <= 0:
                break
            centre = (w @ pts) / w.sum()
            q = pts - centre
            _, vecs = np.linalg.eigh((q * w[:, None]).T @ q)
            new = vecs[:, 0] if vecs[2, 0] >= 0 else -vecs[:, 0]
            new_d = float(-new @ centre)
            done = np.abs(new - normal).max() < tol and abs(new_d - d) < tol * width
            normal, d = new, new_d
            if done:
                break
    return normal, float(d - normal @ origin)


def _hypotheses(xyz: np.ndarray, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """`batch` planes through random point triples; degenerate (collinear) triples get a zero normal."""
    idx = rng.integers(0, len(xyz), size=(batch, 3))
    p = xyz[idx]  # (B, 3, 3)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-12
    n[ok] /= length[ok, None]
    n[~ok] = 0.0
    n[n[:, 2] < 0] *= -1.0
    d = -np.einsum("ij,ij->i", n, p[:, 0])
    return n, d


def fit_plane(
    xyz: np.ndarray,
    max_distance: float,
    *,
    confidence: float = 0.99,
    max_trials: int = 1000,
    cost: str = "quadratic",
    refit: bool = True,
    seed: int | None = 0,
    score_sample: int | None = 4096,
    batch: int = 64,
    adaptive: bool = True,
) -> PlaneFit:
    """Fit one plane to (N, 3) points by MSAC; raises ValueError for fewer than 3 usable points.

    `score_sample=None` scores every hypothesis on all points (slower, for equal-work comparisons);
    `adaptive=False` runs exactly `max_trials` trials.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) < 3:
        raise ValueError(f"MSAC needs at least 3 points, got {len(xyz)}")
    if not max_distance > 0:
        raise ValueError(f"MSAC max distance must be positive, got {max_distance}")
    if cost not in COSTS:
        raise ValueError(f"unknown MSAC cost {cost!r}; use one of {', '.join(COSTS)}")
    rng = np.random.default_rng(seed)
    origin = xyz.mean(axis=0)
    pts = xyz - origin  # well-conditioned products far from the origin
    if score_sample is not None and len(pts) > score_sample:
        scoring = pts[rng.choice(len(pts), size=score_sample, replace=False)]
    else:
        scoring = pts
    best_cost, needed, trials = math.inf, float(max_trials), 0
    candidates: list[tuple[float, np.ndarray, float]] = []
    while trials < min(needed, max_trials):
        b = int(min(batch, max_trials - trials))
        n, d = _hypotheses(pts, rng, b)
        costs = truncated_cost(scoring @ n.T + d, max_distance, cost)
        costs[~n.any(axis=1)] = math.inf
        trials += b
        k = int(np.argmin(costs))
        if costs[k] < best_cost:
            best_cost = float(costs[k])
            candidates.append((best_cost, n[k].copy(), float(d[k])))
            if adaptive:
                ratio = float(np.mean(np.abs(scoring @ n[k] + d[k]) <= max_distance))
                needed = required_trials(ratio, confidence)
    if not candidates:
        raise ValueError("MSAC found no non-degenerate plane (all points collinear or identical)")
    # full scoring of the subsample's best few
    tops = candidates[-8:]
    normals = np.array([c[1] for c in tops])
    offsets = np.array([c[2] for c in tops])
    full = truncated_cost(pts @ normals.T + offsets, max_distance, cost)
    k = int(np.argmin(full))
    normal, d = normals[k], float(offsets[k])
    inliers = np.abs(pts @ normal + d) <= max_distance
    if refit:
        for _ in range(2):
            if inliers.sum() < 3:
                break
            normal, d = least_squares_plane(pts[inliers])
            inliers = np.abs(pts @ normal + d) <= max_distance
    residual = pts @ normal + d
    final_cost = float(truncated_cost(residual[:, None], max_distance, cost)[0]) / len(pts)
    rms = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else math.nan
    return PlaneFit(normal=normal, d=float(d - normal @ origin), inliers=inliers, cost=final_cost,
                    trials=trials, rms=rms)
