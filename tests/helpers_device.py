"""Test helpers for device/: analytic Gaussian heatmaps, written out literally (not with device code)."""
import numpy as np


def gaussian_map(hw, centre, cov, peak=1.0):
    """h x w map peak * exp(-d^T C^-1 d / 2) about centre (x, y) with 2x2 covariance `cov` (heatmap px)."""
    ys, xs = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    d = np.stack([xs - centre[0], ys - centre[1]], axis=-1)
    q = np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d)
    return peak * np.exp(-0.5 * q)


def rotated_cov(sigma_major, sigma_minor, angle):
    """2x2 covariance with principal sigmas (px) and the major axis at `angle` radians from x."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return rot @ np.diag([sigma_major ** 2, sigma_minor ** 2]) @ rot.T


def as_xx_xy_yy(cov):
    """(..., 2, 2) covariances as (..., 3) xx, xy, yy."""
    cov = np.asarray(cov)
    return np.stack([cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]], axis=-1)
