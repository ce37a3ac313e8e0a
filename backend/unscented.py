"""The unscented transform (Julier and Uhlmann), batched over any leading axes: sigma points of Gaussians
and the moments of their images under a nonlinear map. The per-Gaussian loops (``sigma_points_into``,
``moments_into``) are numba functions that the backend's kernels call directly."""
from typing import Tuple

import numpy as np

from .jit import kernel


def weights(n: int, kappa: float = 0.5) -> np.ndarray:
    """The weights (2n + 1,) of the sigma points of an n-dimensional Gaussian: kappa / (n + kappa) for the
    mean, 0.5 / (n + kappa) for the others."""
    if n + kappa <= 0:
        raise ValueError(f"unscented kappa is {kappa}: n + kappa must be > 0 (n = {n})")
    out = np.full(2 * n + 1, 0.5 / (n + kappa))
    out[0] = kappa / (n + kappa)
    return out


def sigma_points(mean: np.ndarray, cov: np.ndarray, kappa: float = 0.5) -> Tuple[np.ndarray, np.ndarray]:
    """The 2n + 1 sigma points (..., 2n + 1, n) of N(mean (..., n), cov (..., n, n)) and their weights
    (2n + 1,): the mean, then mean +- the columns of sqrt((n + kappa) cov), the lower Cholesky factor.
    cov must be positive definite (the points are NaN otherwise); mean and cov broadcast."""
    mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    n = mean.shape[-1]
    w = weights(n, kappa)
    lead = np.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    points = np.empty(lead + (2 * n + 1, n))
    _sigma_points_all(np.ascontiguousarray(np.broadcast_to(mean, lead + (n,))).reshape(-1, n),
                      np.ascontiguousarray(np.broadcast_to(cov, lead + (n, n))).reshape(-1, n, n), float(kappa),
                      points.reshape(-1, 2 * n + 1, n))
    return points, w


def moments(points: np.ndarray, weights: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Weighted mean (..., m) and covariance (..., m, m) of transformed sigma points (..., 2n + 1, m)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    s, m = points.shape[-2:]
    weights = np.ascontiguousarray(weights, dtype=np.float64)
    if weights.shape != (s,):
        raise ValueError(f"{len(weights)} unscented weights for {s} points: give one per point")
    mean, cov = np.empty(points.shape[:-2] + (m,)), np.empty(points.shape[:-2] + (m, m))
    _moments_all(points.reshape(-1, s, m), weights, mean.reshape(-1, m),
                 cov.reshape(-1, m, m))
    return mean, cov


@kernel
def _sigma_points_all(mean, cov, kappa, out):
    """sigma_points_into over a stack (N, n), (N, n, n) into out (N, 2n + 1, n)."""
    for i in range(mean.shape[0]):
        sigma_points_into(mean[i], cov[i], kappa, out[i])


@kernel
def _moments_all(points, weights, mean, cov):
    """moments_into over a stack of point sets (N, S, m)."""
    for i in range(points.shape[0]):
        moments_into(points[i], weights, mean[i], cov[i])


@kernel
def sigma_points_into(mean, cov, kappa, out):
    """The sigma points of one Gaussian, mean (n,), cov (n, n), into out (2n + 1, n)."""
    n = mean.shape[0]
    scale = n + kappa
    root = np.zeros((n, n))   # lower Cholesky factor of scale * cov
    for i in range(n):
        for k in range(i + 1):
            total = scale * cov[i, k]
            for m in range(k):
                total -= root[i, m] * root[k, m]
            root[i, k] = np.sqrt(total) if i == k else (total / root[k, k] if root[k, k] != 0 else np.nan)
    for i in range(n):
        out[0, i] = mean[i]
        for k in range(n):
            out[1 + k, i] = mean[i] + root[i, k]
            out[1 + n + k, i] = mean[i] - root[i, k]


@kernel
def moments_into(points, weights, mean, cov):
    """Weighted mean (m,) and covariance (m, m) of one set of points (S, m), into mean and cov."""
    s, m = points.shape
    for a in range(m):
        total = 0.0
        for k in range(s):
            total += weights[k] * points[k, a]
        mean[a] = total
    for a in range(m):
        for b in range(a + 1):
            total = 0.0
            for k in range(s):
                total += (points[k, a] - mean[a]) * weights[k] * (points[k, b] - mean[b])
            cov[a, b] = cov[b, a] = total
