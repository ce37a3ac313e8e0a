"""Heatmaps -> joints, confidences and covariances in image px, vectorised over crops x joints.

Heatmaps are float arrays (N, J, h, w): N crops, J joint channels (COCO-17 order), h x w heatmap px.
Joint = argmax moved a quarter pixel toward the higher neighbour on each axis; confidence = peak value;
covariance by the paper's eq. 2 from a (2r + 1)^2 window about the peak, gathered per joint rather than
masking whole maps. The results are mapped to image px through each crop's heatmap -> image affine.
"""
import functools
from typing import NamedTuple, Optional, Tuple

import cv2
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
        raise ValueError(f"heatmaps must have shape (crops, joints, h, w) with h, w >= 2, "
                         f"got {heatmaps.shape}")
    return heatmaps


def peaks(heatmaps: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer peak (N, J, 2) as x, y; quarter-pixel refined peak (N, J, 2) in heatmap px; peak value (N, J).

    On the map's border the shift across it is 0. (Written for few numpy calls: on small arrays their
    overhead, not the arithmetic, is the cost.)
    """
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    flat = heatmaps.reshape(n * j, h * w)
    arg = flat.argmax(axis=1)
    index = np.empty((n * j, 2), dtype=np.int64)
    index[:, 1], index[:, 0] = np.divmod(arg, w)
    # Peak, right, left, down, up in one gather; an index off the map is clamped and its shift zeroed below.
    start = arg + np.arange(0, n * j * h * w, h * w)
    near = flat.reshape(-1).take(start[:, None] + np.array([0, 1, -1, w, -w]), mode="clip").astype(np.float64)
    inside = (index > 0) & (index < np.array([w - 1, h - 1]))
    refined = index + 0.25 * np.sign(near[:, 1::2] - near[:, 2::2]) * inside
    return index.reshape(n, j, 2), refined.reshape(n, j, 2), near[:, 0].reshape(n, j)


@functools.lru_cache(maxsize=8)
def _moment_table(size: int, window: int, transpose: bool) -> np.ndarray:
    """Window moment vectors for one axis of `size` px: table[p, k] (size, 3) holds [1, d, d^2] at each
    pixel, d its offset from a peak at p + (k - 1) / 4, and 0 beyond `window` px of p (or (3, size) with
    `transpose`). A lookup per joint then replaces building these vectors (few, cheap numpy calls)."""
    pixel = np.arange(size, dtype=np.float64)
    peak = np.arange(size, dtype=np.float64)[:, None, None]
    d = pixel - peak - (np.arange(3)[None, :, None] - 1) * 0.25
    inside = np.broadcast_to(np.abs(pixel - peak) <= window, d.shape)
    table = np.stack([inside * 1.0, inside * d, inside * d * d], axis=-1).astype(np.float32)
    return np.ascontiguousarray(table.transpose(0, 1, 3, 2) if transpose else table)


def covariances(heatmaps: np.ndarray, index: np.ndarray, refined: np.ndarray, value: np.ndarray,
                threshold: float = 0.05, window: int = 15, truncation_correction: bool = True) -> np.ndarray:
    """Covariance (N, J, 3) xx, xy, yy in heatmap px^2 of each joint's heatmap about its refined peak
    (`index`, `refined`, `value` as `peaks` gives them: refined = index + a quarter-pixel step per axis).

    Paper eq. 2: pixels above `threshold` within +-`window` px of the peak contribute their offset from the
    peak, weighted by their value. We normalise by the sum of the weights (not by the pixel count K, which
    would make a px^2 quantity scale with the heatmap's magnitude), so a Gaussian heatmap gives back its
    covariance up to the threshold's truncation. A Gaussian of peak p cut at level t keeps the region
    within Mahalanobis radius^2 c = 2 ln(p / t), whose weighted second moment is
    Sigma * (1 + r ln r / (1 - r)) with r = t / p; `truncation_correction` divides that factor out
    (about 16 % for p = 1, t = 0.05).
    A joint without contributing pixels gets a zero covariance.
    """
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    m = n * j
    # The window is separable, so its moments are my^T W mx: W the thresholded maps (M, h, w), mx (M, w, 3)
    # the columns [1, dx, dx^2] (0 outside the window) and my the same for rows. One threshold pass and two
    # small matrix products cost less in numpy than gathering per-joint windows (measured).
    weight = cv2.threshold(np.ascontiguousarray(heatmaps, dtype=np.float32).reshape(m * h, w), threshold, 0,
                           cv2.THRESH_TOZERO)[1].reshape(m, h, w)
    index = index.reshape(m, 2)
    step = np.minimum(np.maximum(np.rint(4 * (refined.reshape(m, 2) - index)).astype(np.int64) + 1, 0), 2)
    columns = _moment_table(w, window, False)[index[:, 0], step[:, 0]]
    rows = _moment_table(h, window, True)[index[:, 1], step[:, 1]]
    sums = np.matmul(np.matmul(rows, weight), columns).reshape(m, 9)
    # sums[:, 3a + b] = sum of w dy^a dx^b: total 0, xx 2, xy 4, yy 6.
    cov = sums[:, 2:7:2].astype(np.float64) / np.maximum(sums[:, :1], 1e-30)
    if truncation_correction:
        ratio = np.minimum(np.maximum(threshold / np.maximum(value.reshape(m), 1e-12), 1e-12), 1.0 - 1e-9)
        cov /= (1.0 + ratio * np.log(ratio) / (1.0 - ratio))[:, None]
    return cov.reshape(n, j, 3)


def postprocess(heatmaps: np.ndarray, image_from_heatmap: np.ndarray, valid_threshold: float = 0.3,
                cov_threshold: float = 0.05, cov_window: int = 15, truncation_correction: bool = True,
                cov_scale: float = 1.0, detected: Optional[np.ndarray] = None) -> Joints2D:
    """Joints, confidences and covariances in image px from heatmaps (N, J, h, w) and their crops' heatmap ->
    image affine maps (N, 2, 3).

    Confidence is the peak value clipped to [0, 1] (a feedback-fused heatmap can exceed 1, see
    `feedback.fuse`); joints whose peak is not above `valid_threshold` get confidence 0 (absent).
    `cov_scale` multiplies the covariances: eq. 2 measures the heatmap's spread, which a net's training
    target width sets as much as its error, so a net's spread-to-error ratio is calibrated once (1: as is).

    `detected`: for feedback-fused `heatmaps`, the detector's own heatmaps (same shape). The joint is then the
    fused peak, read against the detection: its covariance is eq. 2 on the detected heatmap about that peak,
    and its confidence the detected heatmap's value there when that is valid. The fused map's own values say
    little: eq. 5 is not renormalised, so every joint near its feedback peaks far above 1 (all confidences
    would clip to 1 and the DLT weights lose which views are reliable), and its spread mixes in the
    feedback's wide prediction blob (how uncertain the prediction was, not how well the fused peak is
    located); about a peak the feedback moved, the detected spread grows with the move, so disagreement
    still shows. A joint whose detected value is not valid there was put in by the feedback alone and
    keeps the fused peak's clipped value (feedback raises confidence, paper Sec. III-D).
    """
    heatmaps = _as_heatmaps(heatmaps)
    index, refined, value = peaks(heatmaps)
    spread, level, readout = heatmaps, value, value
    if detected is not None:
        spread = _as_heatmaps(detected)
        if spread.shape != heatmaps.shape:
            raise ValueError(f"detected heatmaps {spread.shape} do not match the fused ones {heatmaps.shape}")
        n, j, h, w = spread.shape
        flat = spread.reshape(n, j, h * w)
        level = flat.max(axis=-1).astype(np.float64)
        at_peak = np.take_along_axis(flat, (index[..., 1] * w + index[..., 0])[..., None], axis=-1)[..., 0]
        readout = np.where(at_peak > valid_threshold, at_peak, value)
    cov = covariances(spread, index, refined, level, threshold=cov_threshold, window=cov_window,
                      truncation_correction=truncation_correction)
    joints = apply_affine(image_from_heatmap, refined)
    cov = transform_covariance(image_from_heatmap, cov) * cov_scale
    conf = np.where(readout > valid_threshold, np.minimum(readout, 1.0), 0.0)
    return Joints2D(joints, conf, cov)
