"""Heatmaps -> joints, confidences and covariances in image px, vectorised over crops x joints.

Heatmaps are float arrays (N, J, h, w): N crops, J joint channels (COCO-17 order), h x w heatmap px.
Joint = argmax moved a quarter pixel toward the higher neighbour on each axis; confidence = peak value;
covariance by the paper's eq. 2 from a (2r + 1)^2 window about the peak, gathered per joint rather than
masking whole maps. The results are mapped to image px through each crop's heatmap -> image affine.
"""
from typing import NamedTuple, Tuple

import numpy as np

from .crops import apply_affine, transform_covariance


class Joints2D(NamedTuple):
    """Per-crop joints in image px (N, J, 2), confidence in [0, 1] with 0 = absent (N, J), and
    covariance xx, xy, yy in px^2 (N, J, 3)."""

    joints: np.ndarray
    conf: np.ndarray
    cov: np.ndarray


def _as_heatmaps(heatmaps: np.ndarray) -> np.ndarray:
    heatmaps = np.asarray(heatmaps)
    if heatmaps.ndim != 4 or min(heatmaps.shape[2:]) < 2:
        raise ValueError("heatmaps must have shape (crops, joints, h, w) with h, w >= 2, got {}"
                         .format(heatmaps.shape))
    return heatmaps


def peaks(heatmaps: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer peak (N, J, 2) as x, y; quarter-pixel refined peak (N, J, 2) in heatmap px; peak value (N, J)."""
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    flat = heatmaps.reshape(n * j, h * w)
    arg = flat.argmax(axis=1)
    rows = np.arange(n * j)
    py, px = np.divmod(arg, w)
    value = flat[rows, arg]

    def shift(pos: np.ndarray, size: int, step: int) -> np.ndarray:
        inside = (pos > 0) & (pos < size - 1)
        after = flat[rows, np.where(inside, arg + step, arg)]
        before = flat[rows, np.where(inside, arg - step, arg)]
        return 0.25 * np.sign(after.astype(np.float64) - before)

    index = np.stack([px, py], axis=1)
    refined = index + np.stack([shift(px, w, 1), shift(py, h, w)], axis=1)
    return index.reshape(n, j, 2), refined.reshape(n, j, 2), value.reshape(n, j).astype(np.float64)


def covariances(heatmaps: np.ndarray, index: np.ndarray, refined: np.ndarray, value: np.ndarray,
                threshold: float = 0.05, window: int = 15, truncation_correction: bool = True) -> np.ndarray:
    """Covariance (N, J, 3) xx, xy, yy in heatmap px^2 of each joint's heatmap about its refined peak.

    Paper eq. 2: pixels above `threshold` within +-`window` px of the peak contribute their offset from the
    peak, weighted by their value. We normalise by the sum of the weights (not by the pixel count K, which
    would make a px^2 quantity scale with the heatmap's magnitude), so a Gaussian heatmap gives back its
    covariance up to the threshold's truncation. A Gaussian of peak p cut at level t keeps the region
    within Mahalanobis radius^2 c = 2 ln(p / t), whose weighted second moment is Sigma * (1 + r ln r / (1 - r))
    with r = t / p; `truncation_correction` divides that factor out (about 16 % for p = 1, t = 0.05).
    A joint without contributing pixels gets a zero covariance.
    """
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    m = n * j
    offsets = np.arange(-window, window + 1)
    px, py = index.reshape(m, 2).T
    xs, ys = px[:, None] + offsets, py[:, None] + offsets
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
    flat_index = (np.arange(m)[:, None, None] * (h * w) + np.clip(ys, 0, h - 1)[:, :, None] * w
                  + np.clip(xs, 0, w - 1)[:, None, :])
    patch = heatmaps.reshape(-1)[flat_index].astype(np.float64)
    weight = np.where(inside & (patch > threshold), patch, 0.0)

    shift = refined.reshape(m, 2) - index.reshape(m, 2)
    dx = offsets[None, :] - shift[:, :1]
    dy = offsets[None, :] - shift[:, 1:]
    total = weight.sum(axis=(1, 2))
    sxx = np.einsum("myx,mx->m", weight, dx * dx)
    syy = np.einsum("myx,my->m", weight, dy * dy)
    sxy = np.einsum("my,myx,mx->m", dy, weight, dx)
    cov = np.stack([sxx, sxy, syy], axis=1) / np.where(total > 0, total, 1.0)[:, None]
    if truncation_correction:
        ratio = np.clip(threshold / np.maximum(value.reshape(m), 1e-12), 1e-12, 1.0 - 1e-9)
        cov /= (1.0 + ratio * np.log(ratio) / (1.0 - ratio))[:, None]
    return cov.reshape(n, j, 3)


def postprocess(heatmaps: np.ndarray, image_from_heatmap: np.ndarray, valid_threshold: float = 0.3,
                cov_threshold: float = 0.05, cov_window: int = 15, truncation_correction: bool = True) -> Joints2D:
    """Joints, confidences and covariances in image px from heatmaps (N, J, h, w) and their crops' heatmap ->
    image affine maps (N, 2, 3).

    Confidence is the peak value clipped to [0, 1] (a feedback-fused heatmap can exceed 1, see
    `feedback.fuse`); joints whose peak is not above `valid_threshold` get confidence 0 (absent).
    """
    heatmaps = _as_heatmaps(heatmaps)
    index, refined, value = peaks(heatmaps)
    cov = covariances(heatmaps, index, refined, value, threshold=cov_threshold, window=cov_window,
                      truncation_correction=truncation_correction)
    joints = apply_affine(image_from_heatmap, refined)
    cov = transform_covariance(image_from_heatmap, cov)
    conf = np.where(value > valid_threshold, np.clip(value, 0.0, 1.0), 0.0)
    return Joints2D(joints, conf, cov)
