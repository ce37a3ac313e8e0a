"""The unscented transform's sigma points and moments (compiled loops) on Gaussians whose images are known."""
import numpy as np
import pytest
from edgepose.backend import unscented


def _gaussians(rs, count, n):
    factors = rs.randn(count, n, n)
    return rs.randn(count, n), factors @ np.swapaxes(factors, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n, kappa", [(2, 0.5), (3, 0.5), (3, 2.0), (6, 0.0)])
def test_sigma_points_are_the_mean_and_the_scaled_cholesky_columns(n, kappa):
    mean, cov = _gaussians(np.random.RandomState(n), 5, n)
    points, weights = unscented.sigma_points(mean, cov, kappa)
    root = np.linalg.cholesky((n + kappa) * cov)
    offsets = np.swapaxes(root, -1, -2)
    expected = np.concatenate([mean[:, None], mean[:, None] + offsets, mean[:, None] - offsets], axis=1)
    assert points.shape == (5, 2 * n + 1, n) and np.abs(points - expected).max() < 1e-12
    assert weights.sum() == pytest.approx(1.0) and weights[0] == pytest.approx(kappa / (n + kappa))


def test_moments_of_a_linear_map_are_exact():
    rs = np.random.RandomState(1)
    mean, cov = _gaussians(rs, 4, 3)
    A, b = rs.randn(2, 3), rs.randn(2)
    points, weights = unscented.sigma_points(mean[:, None], cov[:, None], 0.5)   # broadcast leading axes
    image_mean, image_cov = unscented.moments(points @ A.T + b, weights)
    assert np.allclose(image_mean[:, 0], mean @ A.T + b, atol=1e-12)
    assert np.allclose(image_cov[:, 0], A @ cov @ A.T, atol=1e-12)


def test_a_kappa_that_leaves_no_spread_is_rejected():
    with pytest.raises(ValueError, match="n \\+ kappa must be > 0"):
        unscented.sigma_points(np.zeros(3), np.eye(3), kappa=-3.0)
