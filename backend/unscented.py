"""The unscented transform (Julier and Uhlmann), batched over any leading axes: sigma points of Gaussians
and the moments of their images under a nonlinear map."""
from typing import Tuple

import numpy as np


def sigma_points(mean: np.ndarray, cov: np.ndarray, kappa: float = 0.5) -> Tuple[np.ndarray, np.ndarray]:
    """The 2n + 1 sigma points (..., 2n + 1, n) of N(mean (..., n), cov (..., n, n)) and their weights
    (2n + 1,): the mean, then mean +- the columns of sqrt((n + kappa) cov). cov must be positive definite."""
    n = mean.shape[-1]
    if n + kappa <= 0:
        raise ValueError(f"unscented kappa is {kappa}: n + kappa must be > 0 (n = {n})")
    root = np.linalg.cholesky((n + kappa) * cov)            # columns are the offsets
    offsets = np.swapaxes(root, -1, -2)
    centre = mean[..., None, :]
    points = np.concatenate([centre, centre + offsets, centre - offsets], axis=-2)
    weights = np.full(2 * n + 1, 0.5 / (n + kappa))
    weights[0] = kappa / (n + kappa)
    return points, weights


def moments(points: np.ndarray, weights: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Weighted mean (..., m) and covariance (..., m, m) of transformed sigma points (..., 2n + 1, m)."""
    mean = weights @ points                                   # batched matmul: far faster than einsum here
    centred = points - mean[..., None, :]
    cov = np.swapaxes(centred * weights[:, None], -1, -2) @ centred
    return mean, cov
