"""Heatmaps -> joints, confidences and covariances in image px, vectorised over crops x joints.

Heatmaps are float arrays (N, J, h, w): N crops, J joint channels (COCO-17 order), h x w heatmap px.
Joint = argmax moved a quarter pixel toward the higher neighbour on each axis; confidence = peak value;
covariance by the paper's eq. 2 from a (2r + 1)^2 window about the peak, gathered per joint rather than
masking whole maps. Joints and covariances are mapped to image px together, by one product per crop
(`crops.joint_maps`): the crop's heatmap -> image affine on the joint, A C A^T on its covariance.
"""
import functools
from typing import NamedTuple, Optional, Tuple

import cv2
import numpy as np

from .argmax import first_argmax
from .crops import joint_maps
from .feedback import FeedbackJoints


class Joints2D(NamedTuple):
    """Per-crop joints in image px (N, J, 2), confidence in [0, 1] with 0 = absent (N, J), and
    covariance xx, xy, yy in px^2 (N, J, 3). (From `postprocess`, joints and cov are views onto one array.)"""

    joints: np.ndarray
    conf: np.ndarray
    cov: np.ndarray


def _as_heatmaps(heatmaps: np.ndarray) -> np.ndarray:
    heatmaps = np.asarray(heatmaps)
    if heatmaps.ndim != 4 or min(heatmaps.shape[2:]) < 2:
        raise ValueError(f"heatmaps must have shape (crops, joints, h, w) with h, w >= 2, "
                         f"got {heatmaps.shape}")
    return heatmaps


@functools.lru_cache(maxsize=8)
def _peak_tables(m: int, h: int, w: int) -> Tuple[np.ndarray, np.ndarray]:
    """Lookups for `m` maps of h x w px, one row per quantity and one column per map or pixel. Flat offsets
    (11, m) of each map's origin plus its peak and the neighbours the peak steps toward (right, down, itself,
    right, down) and away from (left, up, itself, left, up). Per flat pixel index (10, h * w): its x, y, a 1
    (homogeneous coordinates for `postprocess`'s one product to image px) and moment-table rows 3x + 1,
    3w + 3y + 1 (`_Windows.moments`), then their step sizes: 1/4 on x, y and 1 on the rows where a step along
    that axis stays on the map, else 0, and 0 for the 1. One take, one difference and a sign then give every
    refinement at once (numpy's per-call overhead, not the arithmetic, is the cost here)."""
    offsets = np.array([0, 1, w, 0, 1, w, -1, -w, 0, -1, -w])[:, None] + np.arange(0, m * h * w, h * w)
    y, x = np.divmod(np.arange(h * w), w)
    grid = np.stack([x, y])
    inside = (grid > 0) & (grid < np.array([[w - 1], [h - 1]]))
    rows = 3 * grid + np.array([[1], [3 * w + 1]])
    one, fixed = np.ones((1, h * w)), np.zeros((1, h * w))
    return offsets, np.concatenate([grid, one, rows, 0.25 * inside, fixed, inside]).astype(np.float64)


def _peaks(flat: np.ndarray, h: int, w: int, arg: Optional[np.ndarray] = None) -> Tuple[np.ndarray, ...]:
    """Peaks of maps `flat` (M, h * w): per map its peak's x, y, 1 and moment-table rows (5, M) float64 as
    `_peak_tables` has them, the same after the quarter-pixel step toward the higher neighbour (rows still
    whole numbers), its peak value (M,) float64 and its peak's flat index in `flat` (M,). `arg` (M,): the
    pixel of each map to take instead of its argmax."""
    offsets, pixel = _peak_tables(len(flat), h, w)
    arg = first_argmax(flat, h, w) if arg is None else arg
    index = offsets + arg  # into flat.ravel()
    near = flat.take(index, mode="clip").astype(np.float64)
    at = pixel.take(arg, axis=1)
    # sign(toward - away) is exactly -1, 0 or 1 (so is the float32 difference's), so the steps stay exact.
    stepped = np.sign(near[1:6] - near[6:])
    stepped *= at[5:]
    stepped += at[:5]
    return at[:5], stepped, near[0], index[0]


def peaks(heatmaps: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer peak (N, J, 2) as x, y; quarter-pixel refined peak (N, J, 2) in heatmap px; peak value (N, J).

    On the map's border the shift across it is 0. (Written for few numpy calls: on small arrays their
    overhead, not the arithmetic, is the cost.)
    """
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    at, stepped, value = _peaks(heatmaps.reshape(n * j, h * w), h, w)[:3]
    return at[:2].T.astype(np.int64).reshape(n, j, 2), stepped[:2].T.reshape(n, j, 2), value.reshape(n, j)


def _window_view(maps: np.ndarray, ky: int, kx: int) -> np.ndarray:
    """Every ky x kx window of the C-contiguous float32 maps (M, h, w) as one strided view (V, ky, kx) onto
    them: window i starts at flat pixel i, so map m's window at row y, column x is view[m h w + y w + x]
    (only windows that lie inside their map are meant). Indexing it with an array of such starts takes those
    windows out (a copy) without a per-window Python loop. (Arguments by position: shape, dtype, buffer,
    offset, strides; numpy's keyword parsing here costs more than the rest, 1.9 us against 0.8.)"""
    w = maps.shape[-1]
    return np.ndarray((maps.size - (ky - 1) * w - (kx - 1), ky, kx), np.float32, maps, 0, (4, 4 * w, 4))


def _snapped(flat: np.ndarray, peak: np.ndarray, h: int, w: int, radius: int) -> np.ndarray:
    """Per map of `flat` (M, h * w) the pixel (index in its map) of its highest value within `radius` px of
    each map's `peak` (flat index into `flat`, as `_peaks` gives it; the window moved inside the map at its
    borders): the detection's own mode next to where the fused map peaks."""
    m = len(flat)
    tables = _window_tables(m, h, w, radius)
    maps = np.ascontiguousarray(flat, dtype=np.float32).reshape(m, h, w)
    local = _window_view(maps, tables.ky, tables.kx)[tables.origins.take(peak)].reshape(m, -1).argmax(axis=1)
    return tables.in_map.take(peak) + tables.pixels.take(local)


def _centroids(flat: np.ndarray, peak: np.ndarray, h: int, w: int, radius: int) -> Tuple[np.ndarray, np.ndarray]:
    """Per map of `flat` (M, h * w) float32 the weighted mean x, y (M, 2) in heatmap px of its (2 radius + 1)^2
    window about `peak` (flat index into `flat`; the window moved inside the map at its borders), each pixel
    weighted by its value less the window's lowest, and whether the window had any weight (M,) (a flat window has
    none). (Few numpy calls: on these few values their overhead is the cost.)"""
    m = len(flat)
    tables = _window_tables(m, h, w, radius)
    weight = _window_view(flat.reshape(m, h, w), tables.ky, tables.kx)[tables.origins.take(peak)].reshape(m, -1)
    weight -= cv2.reduce(weight, 1, cv2.REDUCE_MIN)  # each window's lowest (M, 1): OpenCV's is the fast one
    sums = np.dot(weight, _centroid_table(tables.ky, tables.kx))  # (M, 3): the weights' total, x and y moments
    inside = sums[:, 0] > _TINY_WEIGHT
    sums[:, 0] += _TINY
    return _window_corners(m, h, w, radius).take(peak, axis=0) + sums[:, 1:] / sums[:, :1], inside


@functools.lru_cache(maxsize=8)
def _centroid_table(ky: int, kx: int) -> np.ndarray:
    """(ky * kx, 3) float32: per window pixel 1, its column and its row in the window (`_centroids`' moments)."""
    row, column = np.divmod(np.arange(ky * kx), kx)
    return np.stack([np.ones(ky * kx), column, row], axis=1).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _window_corners(m: int, h: int, w: int, radius: int) -> np.ndarray:
    """(m * h * w, 2) float64: for a peak at each flat pixel of m maps, the column and row of its window's first
    pixel (`_window_tables`)."""
    row, column = np.divmod(_window_tables(m, h, w, radius).in_map, w)
    return np.stack([column, row], axis=1).astype(np.float64)


def _window_size(size: int, window: int) -> int:
    return min(2 * window + 1, size)


# Constants as 0-d arrays of the operands' dtype: numpy takes them faster than Python floats, and these
# calls are on a few values, where the call's overhead is the cost.
_TINY_WEIGHT = 1e-12
_ONE = np.array(1.0)
_ABOVE_ONE = np.array(1.0 + 1e-9)
_TINY = np.array(1e-30, dtype=np.float32)

# Moment rows k = 0..3 of the window sums: sum of w dy^a dx^b for (a, b) = (0, 0) total, (0, 2) xx, (1, 1) xy,
# (2, 0) yy; the row table holds dy^a, the column table dx^b. Four rows suit BLAS's kernels better than three.
_ROW_POWERS = (0, 0, 1, 2)
_COLUMN_POWERS = (0, 2, 1, 0)


def _moment_table(size: int, window: int, powers: Tuple[int, ...]) -> np.ndarray:
    """Window moment vectors for one axis of `size` px, float32 (3 size, len(powers), k): table[3 p + s] row
    i holds d^powers[i] at the k = `_window_size` pixels of the window kept about a peak at pixel p (see
    `_window_tables`), d their offset from p + (s - 1) / 4, and 0 where they lie beyond `window` px of p. A
    lookup per joint then replaces building these vectors (few, cheap numpy calls)."""
    size_kept = _window_size(size, window)
    peak = np.arange(size, dtype=np.float64)[:, None, None]
    pixel = np.clip(peak - window, 0, size - size_kept) + np.arange(size_kept)
    d = pixel - peak - (np.arange(3)[None, :, None] - 1) * 0.25
    inside = np.broadcast_to(np.abs(pixel - peak) <= window, d.shape)
    table = np.stack([inside * 1.0, inside * d, inside * d * d], axis=2).astype(np.float32)
    return np.ascontiguousarray(table[:, :, list(powers)].reshape(3 * size, len(powers), size_kept))


class _Windows(NamedTuple):
    """Everything about the eq. 2 windows of `m` maps of h x w px that depends only on the shape (cached)."""

    ky: int               # window rows and columns kept (`_window_size`)
    kx: int
    origins: np.ndarray   # (m * h * w,) flat offset of the window's first pixel for a peak at each flat pixel
                          # of the m maps (one lookup at the peaks' flat indices, no per-map offset to add)
    moments: np.ndarray   # (3 w + 3 h, 4, max(kx, ky)): column moments dx^b (`_COLUMN_POWERS`), then row
                          # moments dy^a (`_ROW_POWERS`), each zero-padded to the longer side (one lookup)
    ones: np.ndarray      # (kx,) float32 ones: the sums over x as one matrix-vector product
    in_map: np.ndarray    # (m * h * w,) `origins` less their map's offset: the window's first pixel in its map
    pixels: np.ndarray    # (ky * kx,) each window pixel's offset from the window's first pixel in a map


@functools.lru_cache(maxsize=8)
def _window_tables(m: int, h: int, w: int, window: int) -> _Windows:
    """The window about a peak is the rectangle of `_window_size` rows and columns about it, moved inside the
    map at its borders (the moment tables zero what lies beyond `window` px)."""
    ky, kx = _window_size(h, window), _window_size(w, window)
    y, x = np.divmod(np.arange(h * w), w)
    in_map = np.tile(np.clip(y - window, 0, h - ky) * w + np.clip(x - window, 0, w - kx), m)
    origins = np.repeat(np.arange(0, m * h * w, h * w), h * w) + in_map
    row, column = np.divmod(np.arange(ky * kx), kx)
    size = max(kx, ky)
    moments = np.zeros((3 * (w + h), 4, size), dtype=np.float32)
    moments[:3 * w, :, :kx] = _moment_table(w, window, _COLUMN_POWERS)
    moments[3 * w:, :, :ky] = _moment_table(h, window, _ROW_POWERS)
    return _Windows(ky, kx, origins, moments, np.ones(kx, np.float32), in_map, row * w + column)


def _covariances(heatmaps: np.ndarray, rows: np.ndarray, peak: np.ndarray, value: np.ndarray, threshold: float,
                 window: int, truncation_correction: bool, out: Optional[np.ndarray] = None) -> np.ndarray:
    """`covariances` (N * J, 3) of heatmaps (N, J, h, w) with each joint's moment-table rows (2, N * J) for x, y
    (3 index + 1 + quarter step, y's after x's 3 w, see `_peak_tables`), its peak's flat index in the
    heatmaps (N * J,) and peak values (N * J,); written into `out` (N * J, 3) float64 when given."""
    n, j, h, w = heatmaps.shape
    m = n * j
    tables = _window_tables(m, h, w, window)
    ky, kx = tables.ky, tables.kx
    # The window is separable, so its moments are sums over x of (my W)[k, x] mx[k, x]: W the thresholded
    # window (M, ky, kx) about each peak, my (M, 4, ky) its rows' dy^a and mx (M, 4, kx) its columns' dx^b
    # (0 beyond the window). Taking the windows out of the maps first (one strided view, one index) leaves the
    # threshold and the products a third of the pixels; numpy's per-call overhead, not the arithmetic, is
    # most of the rest (one BLAS product per joint, the sums over x then one product for all joints).
    weight = _window_view(np.ascontiguousarray(heatmaps, dtype=np.float32), ky, kx)[tables.origins.take(peak)]
    flat = weight.reshape(1, -1)  # one row: OpenCV then skips its parallel-loop set-up
    cv2.threshold(flat, threshold, 0, cv2.THRESH_TOZERO, flat)  # in place (dst by position: 0.4 us less)
    moments = tables.moments.take(rows, axis=0)
    products = np.matmul(moments[1, :, :, :ky], weight)
    products *= moments[0, :, :, :kx]
    sums = np.dot(products.reshape(-1, kx), tables.ones).reshape(m, 4)
    total = np.maximum(sums[:, 0], _TINY)
    if truncation_correction:
        total = total * _truncation_factor(value, threshold)  # float64
    else:
        total = total.astype(np.float64)
    return np.divide(sums[:, 1:], total[:, None], out=out)


def _truncation_factor(value: np.ndarray, threshold: float) -> np.ndarray:
    """1 + r ln r / (1 - r) with r = threshold / value (see `covariances`), float64, written as
    1 - ln q / (q - 1) with q = value / threshold held above 1 (a peak not above the threshold has no
    contributing pixels: its covariance is 0 whatever the factor, which only has to stay finite and positive).
    Few numpy calls, each on these few values costing its overhead, not its arithmetic."""
    if threshold <= 0.0:
        return np.ones(value.shape)  # nothing truncated: the factor's limit r -> 0
    q = value / threshold
    np.maximum(q, _ABOVE_ONE, out=q)
    factor = np.log(q)
    factor /= q - _ONE
    return _ONE - factor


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
    index = index.reshape(n * j, 2)
    step = np.minimum(np.maximum(np.rint(4 * (refined.reshape(n * j, 2) - index)).astype(np.int64), -1), 1)
    rows = (3 * index + [1, 3 * w + 1] + step).T
    peak = index[:, 1] * w + index[:, 0] + np.arange(0, n * j * h * w, h * w)
    cov = _covariances(heatmaps, rows, peak, value.reshape(n * j), threshold, window, truncation_correction)
    return cov.reshape(n, j, 3)


def _detected_peak(flat: np.ndarray, known: Optional[np.ndarray]) -> np.ndarray:
    """Each detected map's peak value (M,) float64 of maps `flat` (M, h * w): `known` (feedback found them
    already, `FeedbackJoints.detected_peak`) when given."""
    if known is None:
        return np.maximum.reduce(flat, axis=1).astype(np.float64)
    if known.size != len(flat):
        raise ValueError(f"feedback's detected peaks {known.shape} do not match the {len(flat)} detected maps")
    return known.reshape(len(flat))


def postprocess(heatmaps: np.ndarray, image_from_heatmap: np.ndarray, valid_threshold: float = 0.3,
                cov_threshold: float = 0.05, cov_window: int = 15, truncation_correction: bool = True,
                cov_scale: float = 1.0, detected: Optional[np.ndarray] = None,
                feedback: Optional[FeedbackJoints] = None, conf_share: float = 0.5, snap_px: int = 0,
                centroid_px: int = 0) -> Joints2D:
    """Joints, confidences and covariances in image px from heatmaps (N, J, h, w) and their crops' heatmap ->
    image affine maps (N, 2, 3).

    Confidence is the peak value clipped to [0, 1]; joints whose peak is not above `valid_threshold` get
    confidence 0 (absent). `cov_scale` multiplies the covariances: eq. 2 measures the heatmap's spread,
    which a net's training target width sets as much as its error, so a net's spread-to-error ratio is
    calibrated once (1: as is).

    `detected` and `feedback`: for feedback-fused `heatmaps` (eq. 5), the detector's own heatmaps (same
    shape) and what the feedback said (`feedback.apply_feedback`'s `joints`, whose `detected_peak`, the
    detected maps' peak values, spares finding them again). The joint is the fused peak, read
    against the detection, because the fused map's own values say little: eq. 5 is not renormalised, so
    every joint near its feedback peaks far above 1, and its spread is the feedback's blob. With D the
    detected value at the fused peak and F the feedback map's there (recovered from eq. 5), confidence is
    D + share F (1 - D) (share: `conf_share`, in [0, 1)): feedback raises a real detection (D above the
    threshold), never to 1 unless D is 1.
    A joint the net does not see (D not above the threshold) is the feedback's alone: its confidence is
    that and at most the feedback joint's own, and its covariance the feedback's (never 0). So an echo, the
    backend's prediction coming back without a detection, loses a factor `share` per round and fades out.
    A detected joint's covariance is eq. 2 on the detected heatmap about the fused peak: about a peak the
    feedback moved, the detected spread grows with the move, so disagreement still shows.
    With `snap_px` > 0 the feedback chooses and the detection places: a joint the net sees is taken at the
    detected map's highest pixel within `snap_px` heatmap px of the fused peak (its quarter-pixel step,
    confidence and covariance read there). The fused peak sits between the detection and the prediction, so
    without it the published joint carries part of the backend's own prediction back as a measurement (an
    echo the backend counts twice); the mode the feedback picked (the right one of two, the limb it expects)
    stays. Joints the net does not see keep the fused peak.
    With `centroid_px` > 0 a joint the net sees is placed at the weighted mean of the (2 centroid_px + 1)^2
    heatmap px about its peak (`_centroids`, on the detected map when fused) instead of the quarter-pixel step:
    at stride 4 a cell spans about 16 image px of a person 1000 px tall, and the step rounds every joint to a
    quarter of it, where the blob's own centre of mass resolves it. The covariance stays about the stepped peak.
    """
    heatmaps = _as_heatmaps(heatmaps)
    n, j, h, w = heatmaps.shape
    _, stepped, value, peak = _peaks(heatmaps.reshape(n * j, h * w), h, w)
    spread, level, readout = heatmaps, value, value
    if detected is not None:
        if feedback is None:
            raise ValueError("postprocess with detected= needs feedback= (apply_feedback's joints) too")
        if not 0.0 <= conf_share < 1.0:
            raise ValueError(f"conf_share must be in [0, 1), got {conf_share} (feedback.conf_share)")
        spread = _as_heatmaps(detected)
        if spread.shape != heatmaps.shape or feedback.conf.shape != (n, j) or feedback.cov.shape != (n, j, 3):
            raise ValueError(f"detected heatmaps {spread.shape}, feedback conf {feedback.conf.shape} and cov "
                             f"{feedback.cov.shape} do not match the fused heatmaps {heatmaps.shape}")
        flat = spread.reshape(n * j, h * w)
        level = _detected_peak(flat, feedback.detected_peak)
        if snap_px > 0:
            _, snapped, at_mode, mode = _peaks(flat, h, w, _snapped(flat, peak, h, w, snap_px))
            seen = at_mode > valid_threshold
            stepped, peak = np.where(seen, snapped, stepped), np.where(seen, mode, peak)
            value = heatmaps.reshape(-1).take(peak).astype(np.float64)
        at_peak = flat.take(peak).astype(np.float64)
        # Zero gains (alpha = beta = 0: feedback weighs nothing) leave the map as detected: F reads 0, not 0 / 0.
        weight = np.maximum(feedback.additive + feedback.multiplicative * at_peak, _TINY_WEIGHT)
        shown = np.minimum(np.maximum((value - at_peak) / weight, 0.0), _ONE)
        readout = at_peak + conf_share * shown * (1.0 - at_peak)
        unseen = at_peak <= valid_threshold
        fb_conf = feedback.conf.reshape(n * j)
        readout = np.where(unseen, np.minimum(readout, fb_conf), readout)
    if centroid_px > 0:
        centre, weighed = _centroids(np.ascontiguousarray(spread, dtype=np.float32).reshape(n * j, h * w), peak,
                                     h, w, centroid_px)
        placed = weighed if detected is None else weighed & ~unseen
        stepped[:2] = np.where(placed, centre.T, stepped[:2])
    maps = joint_maps(image_from_heatmap, cov_scale, "image_from_heatmap")
    if len(maps) != n:
        raise ValueError(f"image_from_heatmap must have shape ({n}, 2, 3), one affine per crop, "
                         f"got {np.shape(image_from_heatmap)}")
    heatmap_px = np.empty((n * j, 6))  # per joint x, y, 1 (from `_peaks`), xx, xy, yy in heatmap px
    heatmap_px[:, :3] = stepped[:3].T
    _covariances(spread, stepped[3:].astype(np.intp), peak, level, cov_threshold, cov_window, truncation_correction,
                 out=heatmap_px[:, 3:])
    if detected is not None:
        heatmap_px[unseen, 3:] = feedback.cov.reshape(n * j, 3)[unseen]
    image_px = np.matmul(heatmap_px.reshape(n, j, 6), maps)  # joints and covariances: views onto it
    # Zero at or below the threshold, then clipped at 1: where(readout > threshold, min(readout, 1), 0).
    conf = np.minimum(cv2.threshold(readout.reshape(n, j), valid_threshold, 0, cv2.THRESH_TOZERO)[1], _ONE)
    return Joints2D(image_px[..., :2], conf, image_px[..., 2:])
