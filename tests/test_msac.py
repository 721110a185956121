"""MSAC plane fitting on generated planes with noise and outliers."""

import numpy as np
import pytest

from stages.geometry.msac import fit_plane, least_squares_plane, required_trials, truncated_cost


def noisy_plane(n=5000, outlier_frac=0.3, noise=0.003, seed=1):
    rng = np.random.default_rng(seed)
    normal = np.array([0.05, -0.1, 1.0])
    normal /= np.linalg.norm(normal)
    d = -0.7
    xy = rng.uniform(-3, 3, size=(n, 2))
    z = -(normal[0] * xy[:, 0] + normal[1] * xy[:, 1] + d) / normal[2]
    xyz = np.column_stack([xy, z]) + rng.normal(0, noise, size=(n, 3)) * normal
    k = int(outlier_frac * n)
    xyz[:k, 2] += rng.uniform(0.2, 2.0, size=k) * rng.choice([-1, 1], size=k)
    truth = np.ones(n, bool)
    truth[:k] = False
    return xyz, normal, d, truth


@pytest.mark.parametrize("cost", ["quadratic", "linear"])
def test_recovers_plane_under_outliers(cost):
    xyz, normal, d, truth = noisy_plane()
    fit = fit_plane(xyz, 0.01, cost=cost, seed=3)
    assert np.degrees(np.arccos(min(1.0, abs(fit.normal @ normal)))) < 0.2
    assert abs(fit.d - d) < 0.003
    recall = (fit.inliers & truth).sum() / truth.sum()
    precision = (fit.inliers & truth).sum() / fit.inliers.sum()
    assert recall > 0.98 and precision > 0.99
    assert fit.rms < 0.004
    assert fit.trials < 1000  # adaptive stopping with 70% inliers needs ~11 trials


def test_seed_reproducible_and_refit_tightens():
    xyz, *_ = noisy_plane(outlier_frac=0.5, noise=0.01)
    a = fit_plane(xyz, 0.03, seed=7, refit=False)
    b = fit_plane(xyz, 0.03, seed=7, refit=False)
    assert np.array_equal(a.inliers, b.inliers) and a.d == b.d
    r = fit_plane(xyz, 0.03, seed=7, refit=True)
    assert r.rms <= a.rms + 1e-12


def test_quadratic_cost_prefers_tighter_plane_than_count():
    residuals = np.array([[0.0, 0.009], [0.0, 0.009], [0.5, 0.009]])
    # both hypotheses see 2-3 inliers at T=0.01; MSAC ranks the tight pair (plus one outlier) first
    costs = truncated_cost(residuals, 0.01, "quadratic")
    assert costs[0] < costs[1]


def test_required_trials_matches_formula():
    assert required_trials(0.5, 0.99) == pytest.approx(np.log(0.01) / np.log(1 - 0.125))
    assert required_trials(1.0, 0.99) == 1.0


def test_least_squares_plane_exact():
    rng = np.random.default_rng(0)
    xy = rng.uniform(size=(50, 2))
    xyz = np.column_stack([xy, 0.3 * xy[:, 0] + 2.0])
    n, d = least_squares_plane(xyz)
    assert np.allclose(np.abs(xyz @ n + d), 0, atol=1e-9)


def test_bad_input_is_one_clear_error():
    with pytest.raises(ValueError, match="at least 3"):
        fit_plane(np.zeros((2, 3)), 0.01)
    with pytest.raises(ValueError, match="degenerate|collinear"):
        fit_plane(np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)]), 0.01)
