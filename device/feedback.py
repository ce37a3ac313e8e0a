"""Semantic feedback on the sensor (paper Sec. III-D): freshness, matching to crops, rendering, eq. 5 fusion.

The backend sends each sensor the predicted skeletons reprojected into its view: joints (P, J, 2) and
covariances (P, J, 3) in image px, confidences (P, J) with 0 = absent. They are matched to the current crops,
rendered as Gaussians into each matched crop's heatmap space and fused with the detected heatmaps.
"""
import functools
import math
import numbers
import sys
from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import cv2
import numpy as np
from edgepose.proto.joints import FLIP, JOINT_INDEX

from .argmax import first_argmax
from .boxes import as_boxes, iou_rows
from .crops import assign_rows, crop_box_rows, crop_boxes, joint_maps, keypoint_boxes, match_boxes, transform_covariance


@dataclass(frozen=True)
class FeedbackGains:
    """Gains of eq. 5: alpha weighs the feedback heatmap, beta the product of feedback and detection.

    Both >= 0 and alpha + beta < 1 (the scale 1 / (1 - alpha - beta) must stay finite and positive).
    Defaults are the authors' later sensor code's; the paper's H3.6M values are 0.15, 0.75.
    """

    alpha: float = 0.056
    beta: float = 0.876

    def __post_init__(self) -> None:
        for name in ("alpha", "beta"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, numbers.Real) and math.isfinite(value) and value >= 0):
                raise ValueError(f"feedback gain {name} must be a finite number >= 0, got {value!r}")
        if self.alpha + self.beta >= 1:
            raise ValueError(f"feedback gains need alpha + beta < 1, got alpha={self.alpha} + "
                             f"beta={self.beta} = {self.alpha + self.beta}; lower one of them")

    @property
    def scale(self) -> float:
        """s = 1 / (1 - alpha - beta), which makes positive feedback never lower a heatmap value."""
        return 1.0 / (1.0 - self.alpha - self.beta)


def fuse(detected: np.ndarray, feedback: np.ndarray, gains: FeedbackGains) -> np.ndarray:
    """Eq. 5: s ((1 - a - b) H_det + a H_fb + b H_fb * H_det), computed as H_det + H_fb (s a + s b H_det)
    into one new float32 array (maps of any shape, the same for both).

    The result is not renormalised: where feedback agrees with the detection it exceeds 1 (up to s), which
    keeps the peak where both agree and the covariance's shape (its threshold correction scales with the
    peak). Joints are read from it against the detected heatmaps (`heatmaps.postprocess(..., detected=)`:
    confidence and covariance from the detection at the fused peak), and a channel without feedback
    (H_fb = 0) is unchanged.
    """
    scaled = np.multiply(feedback, _feedback_scale(gains), dtype=np.float32)
    return _fuse_scaled(np.ascontiguousarray(scaled), detected, gains)


def _feedback_scale(gains: FeedbackGains) -> float:
    """The factor `_fuse_scaled` wants the feedback maps multiplied by: s b (s a when b = 0)."""
    return gains.scale * (gains.beta or gains.alpha)


def _fuse_scaled(scaled: np.ndarray, detected: np.ndarray, gains: FeedbackGains) -> np.ndarray:
    """`fuse` of feedback maps given as `scaled` = s b H_fb (C-contiguous float32; s a H_fb when b = 0) as
    H_det + scaled (a / b + H_det): two OpenCV passes on 2-D views, a new array. The render folds the factor
    into its exponent for free, which spares a pass over the maps (numpy would take four)."""
    if scaled.size == 0:
        return scaled
    det = np.ascontiguousarray(detected, dtype=np.float32).reshape(-1, scaled.shape[-1])
    flat = scaled.reshape(det.shape)
    if gains.beta == 0:
        return cv2.add(flat, det).reshape(scaled.shape)
    out = cv2.scaleAdd(flat, gains.alpha / gains.beta, det)
    cv2.accumulateProduct(flat, det, out)
    return out.reshape(scaled.shape)


def feedback_age_ns(target_ns: int, capture_ns: int) -> int:
    """Age of feedback predicted for `target_ns` when used on a frame captured at `capture_ns`."""
    return int(capture_ns) - int(target_ns)


def is_fresh(target_ns: int, capture_ns: int, max_age_s: float = 1.0, max_ahead_s: float = 0.0) -> bool:
    """Whether feedback for `target_ns` may be used on a frame captured at `capture_ns`: not older than
    `max_age_s` and not stamped more than `max_ahead_s` after the capture (a clock or sender fault). A small
    `max_ahead_s` accepts a prediction that lands a hair after the capture: the backend aims at the next
    frame with a horizon learnt from past frames, and the next frame may come that much early (jitter)."""
    return -max_ahead_s * 1e9 <= feedback_age_ns(target_ns, capture_ns) <= max_age_s * 1e9


def match_feedback(crops: np.ndarray, joints: np.ndarray, conf: np.ndarray, min_iou: float = 0.4,
                   aspect: float = 0.75, scale: float = 1.25,
                   agreement: Optional[np.ndarray] = None, min_agreement: float = 0.4,
                   ) -> Tuple[np.ndarray, np.ndarray]:
    """Match feedback persons to crops by Hungarian; returns index arrays (crop, person), sorted by crop (as
    `match_boxes` gives them).

    Each feedback person's box is the box of its present joints (conf > 0) padded and enlarged like a crop,
    so that it compares like for like with crops (which are padded to the model aspect and enlarged); pairs
    below `min_iou` are never matched. Persons with fewer than two present joints have no extent and are not
    matched: their boxes have no area (NaN without joints), so IoU 0 with every crop, which a positive minimum
    rejects. With `agreement` (crops, persons) from `joint_agreement` (NaN: no evidence), the cost of a pair
    is 1 - its agreement, and a pair below `min_agreement` is rejected: in a crowd every crop holds several
    persons and box overlap alone pairs a crop with whichever is nearer its centre, not with the one the net
    sees in it. Pairs without evidence fall back to 1 - IoU.
    """
    persons = keypoint_boxes(joints, conf, threshold=0.0)
    if agreement is None:
        return match_boxes(crops, crop_boxes(persons, aspect=aspect, scale=scale), max(min_iou, sys.float_info.min))
    # Pair by pair in Python floats: crops and persons are few (see `boxes`).
    overlap = iou_rows(as_boxes(crops, "crops").tolist(), crop_box_rows(persons.tolist(), aspect, scale))
    shape = (len(overlap), len(persons))
    if 0 in shape:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    agreement = np.asarray(agreement, dtype=np.float64)
    if agreement.shape != shape:
        raise ValueError(f"agreement must have shape (crops, persons) = {shape}, got {agreement.shape}")
    lowest, allowed, cost = max(min_iou, sys.float_info.min), [], []
    for overlaps, agreements in zip(overlap, agreement.tolist()):
        allowed.append([box_iou >= lowest and (not math.isfinite(agree) or agree >= min_agreement)
                        for box_iou, agree in zip(overlaps, agreements)])
        cost.append([(1.0 - (agree if math.isfinite(agree) else box_iou)) if ok else 2.0
                     for box_iou, agree, ok in zip(overlaps, agreements, allowed[-1])])
    pairs = [(c, q) for c, q in zip(*assign_rows(cost)) if allowed[c][q]]
    return np.array([c for c, _ in pairs], dtype=np.int64), np.array([q for _, q in pairs], dtype=np.int64)


def detected_peaks(heatmaps: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Each map's peak (N, J, 2) x, y in heatmap px (whole px) and value (N, J) float64."""
    n, j, h, w = heatmaps.shape
    flat = heatmaps.reshape(n * j, h * w)
    at = first_argmax(flat, h, w)
    origins, pixels = _pixel_tables(n * j, h, w)
    value = flat.take(at + origins).astype(np.float64).reshape(n, j)
    return pixels.take(at, axis=0).reshape(n, j, 2), value


@functools.lru_cache(maxsize=8)
def _pixel_tables(m: int, h: int, w: int) -> Tuple[np.ndarray, np.ndarray]:
    """For `m` maps of h x w px: each map's flat origin (m,) and each flat pixel's x, y (h * w, 2) float64."""
    y, x = np.divmod(np.arange(h * w), w)
    return np.arange(0, m * h * w, h * w), np.stack([x, y], axis=-1).astype(np.float64)


def joint_agreement(peaks: Tuple[np.ndarray, np.ndarray], maps: np.ndarray, rows: np.ndarray, conf: np.ndarray,
                    sigma_px: float = 3.0, min_evidence: float = 1.0) -> np.ndarray:
    """How well each crop's own detection agrees with each feedback person (crops, persons) in [0, 1], NaN
    where there is too little evidence to say.

    The detection's joints are the `detected_peaks` (positions, values) of the crops' heatmaps (the net's,
    before any fusion); the persons' joints (rows (P, J, 6) of `present_feedback`, confidences (P, J)) are
    mapped into each crop's heatmap px by its `joint_maps` (N, 6, 5). Per pair: the mean of exp(-d^2 / 2 sigma_px^2) over the
    joints, d their distance in heatmap px, weighted by detected peak value x feedback confidence; NaN when
    those weights sum below `min_evidence` (about that many joints seen confidently by both). Peaks with
    leading axes (..., N, J, 2), (..., N, J) (several readings of each crop's detection, e.g. as seen and
    mirrored) give (..., N, P), each reading's as if alone."""
    detected, value = peaks
    predicted = np.matmul(rows, maps[:, None])[..., :2]  # (N, P, J, 2), as `apply_feedback` maps them
    offset = predicted - detected[..., None, :, :]
    offset *= offset
    weight = np.minimum(np.maximum(value, 0.0), 1.0)[..., None, :] * conf
    return _agreement(np.add.reduce(offset, axis=-1), weight, sigma_px, min_evidence)


def _agreement(distance2: np.ndarray, weight: np.ndarray, sigma_px: float, min_evidence: float) -> np.ndarray:
    """`joint_agreement` (...) from the squared distances (..., J) in heatmap px of each detected joint to its
    feedback joint and their weights (..., J) (detected peak value x feedback confidence)."""
    # Ufuncs called directly (not np.clip, np.sum, np.errstate): on these few values their wrappers cost more.
    close = np.exp(distance2 * (-0.5 / sigma_px ** 2))
    close *= weight
    evidence = np.add.reduce(weight, axis=-1)
    return np.divide(np.add.reduce(close, axis=-1), evidence, out=np.full(evidence.shape, np.nan),
                     where=evidence >= min_evidence)


def heatmap_covariance(cov: np.ndarray, heatmap_from_image: np.ndarray, sigma_floor: float = 1.5,
                       sigma_cap: float = 10.0) -> np.ndarray:
    """Image covariances (N, J, 3) mapped to heatmap px^2 by each crop's affine (N, 2, 3) (A C A^T), plus
    sigma_floor^2 I, with each principal sigma capped at `sigma_cap` (both in heatmap px)."""
    return _floor_and_cap(transform_covariance(heatmap_from_image, cov), sigma_floor, sigma_cap)


def _floor_and_cap(mapped: np.ndarray, sigma_floor: float, sigma_cap: float) -> np.ndarray:
    """`heatmap_covariance` of covariances already in heatmap px^2 (..., 3), changed in place (the result is
    `mapped` itself unless a sigma is capped)."""
    if not 0 < sigma_floor <= sigma_cap:
        raise ValueError(f"feedback sigmas need 0 < sigma_floor <= sigma_cap, "
                         f"got {sigma_floor} and {sigma_cap}")
    low, high = sigma_floor ** 2, sigma_cap ** 2
    mapped[..., ::2] += low
    # Principal variances mean +- radius (closed form for 2x2); both lie in [low, high] when
    # |mean - (low + high) / 2| + radius <= (high - low) / 2. Capping them keeps the eigenvectors, so the
    # result is alpha I + beta C for the alpha, beta that send C's eigenvalues to the capped ones. Clipping
    # from below too keeps a malformed (not positive semi-definite) input renderable.
    mean = mapped[..., 0] + mapped[..., 2]
    mean *= 0.5
    radius = np.hypot(mapped[..., 0] - mean, mapped[..., 1])
    worst = np.maximum.reduce(np.abs(mean - 0.5 * (low + high)) + radius, axis=None) if mapped.size else 0.0
    if worst <= 0.5 * (high - low):  # NaN: False
        return mapped
    big = np.minimum(np.maximum(mean + radius, low), high)
    small = np.minimum(np.maximum(mean - radius, low), high)
    beta = (big - small) / np.maximum(2 * radius, 1e-12)
    alpha = big - beta * (mean + radius)
    out = mapped * beta[..., None]
    out[..., 0] += alpha
    out[..., 2] += alpha
    return out


@functools.lru_cache(maxsize=4)
def _arange(size: int) -> np.ndarray:
    return np.arange(size, dtype=np.float64)


_HALF_INVERSE = np.array([-0.5, 1.0, -0.5])  # -d^T C^-1 d / 2 = [yy, xy, xx] / det times these . [dx^2, dx dy, dy^2]


def render(centres: np.ndarray, cov: np.ndarray, amplitude: np.ndarray, hw: Tuple[int, int]) -> np.ndarray:
    """Gaussians amplitude * exp(-d^T C^-1 d / 2) (N, J, h, w) float32 at centres (N, J, 2) in heatmap px with
    covariances (N, J, 3) (positive definite); a joint of amplitude 0 renders as zeros.

    The exponent a dx^2 + b dx dy + c dy^2 + ln(amplitude) is a rank-3 product [1, dy, dy^2]
    [a dx^2 + ln(amplitude), b dx, c]^T, so one matrix product builds it with the amplitude folded in; it is
    clamped at -60 (cv2.exp is fast only above about -87, and exp(-60) is far below float32 resolution of
    any peak), then one `cv2.exp` (several times faster than numpy's) on the whole block.
    """
    h, w = hw
    m = centres.shape[:-1]
    amplitude = np.asarray(amplitude, dtype=np.float64)
    grid = _arange(h + w)
    # powers[..., k, :] = d^k, d the offset from the centre: along y for the first h, along x for the last w.
    powers = np.empty(m + (3, h + w), dtype=np.float32)
    powers[..., 0, :] = 1.0
    np.subtract(grid[:h], centres[..., 1:], out=powers[..., 1, :h])
    np.subtract(grid[:w], centres[..., :1], out=powers[..., 1, h:])
    # The squares into a new array, then copied: an output in the inputs' own array is copied from first.
    offsets = powers[..., 1, :]
    powers[..., 2, :] = offsets * offsets
    coef = cov[..., ::-1] * (_HALF_INVERSE / (cov[..., 0] * cov[..., 2] - cov[..., 1] * cov[..., 1])[..., None])
    columns = np.multiply(powers[..., ::-1, h:], coef[..., None], out=np.empty(m + (3, w), dtype=np.float32))
    columns[..., 0, :] += np.log(np.maximum(amplitude, 1e-30))[..., None]
    out = np.matmul(powers[..., :h].swapaxes(-1, -2), columns)
    flat = out.reshape(-1, h * w)  # one row per map: long contiguous rows for OpenCV
    cv2.max(flat, -60.0, dst=flat)
    cv2.exp(flat, dst=flat)
    if np.count_nonzero(amplitude) < amplitude.size:
        out[amplitude == 0] = 0.0
    return out


def present_feedback(joints: np.ndarray, cov: np.ndarray, conf: np.ndarray,
                     num_joints: int) -> Tuple[np.ndarray, np.ndarray]:
    """Feedback arrays (P, J, 2), (P, J, 3), (P, J) checked and stacked as joint rows (P, J, 6) float64 of
    x, y, 1, xx, xy, yy (the rows `crops.joint_maps` maps) and confidences (P, J) in [0, 1]; a joint with a
    non-finite value is marked absent (conf 0, zero position and covariance) so that it cannot poison a
    heatmap."""
    joints, cov, conf = np.asarray(joints), np.asarray(cov), np.asarray(conf, dtype=np.float64)
    p = conf.shape[0] if conf.ndim == 2 else -1
    if conf.shape != (p, num_joints) or joints.shape != (p, num_joints, 2) or cov.shape != (p, num_joints, 3):
        raise ValueError(f"feedback needs joints (P, {num_joints}, 2), cov (P, {num_joints}, 3), "
                         f"conf (P, {num_joints}), got {joints.shape}, {cov.shape}, {conf.shape}")
    rows = np.concatenate((joints, _ones(p, num_joints), cov), axis=-1)  # float64, as the ones are
    # A finite sum says every value is finite (an overflowing one only takes the slower exact path). Ufuncs
    # called directly here and below (not .sum, np.clip, np.sum): on these few values their wrappers cost more.
    if math.isfinite(np.add.reduce(rows, axis=None) + np.add.reduce(conf, axis=None)):
        return rows, np.minimum(np.maximum(conf, 0.0), 1.0)
    present = (conf > 0) & np.isfinite(conf) & np.isfinite(rows).all(-1)
    rows[~present] = _ABSENT_ROW
    return rows, np.where(present, np.clip(conf, 0.0, 1.0), 0.0)


@functools.lru_cache(maxsize=8)
def _ones(p: int, j: int) -> np.ndarray:
    """Ones (p, j, 1) float64, the homogeneous column of `present_feedback`'s rows (read only)."""
    return np.ones((p, j, 1))


# How far (in `match_sigma`s) a clearly seen joint may be from its feedback before the feedback is withheld.
PROTECT_SIGMAS = 3.0

_ABSENT_ROW = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # a joint row at the origin with zero covariance


def apply_feedback(heatmaps: np.ndarray, crops: np.ndarray, heatmap_from_image: np.ndarray,
                   joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, gains: FeedbackGains,
                   min_iou: float = 0.4, sigma_floor: float = 1.5, sigma_cap: float = 10.0,
                   aspect: float = 0.75, scale: float = 1.25, match_sigma: Optional[float] = 3.0,
                   min_agreement: float = 0.4, protect_conf: Optional[float] = None,
                   protect_sigmas: float = PROTECT_SIGMAS, unflip_threshold: float = 0.0) -> "Applied":
    """Fuse feedback persons (joints, cov, conf in image px) into the heatmaps (N, J, h, w) of the crops
    (N, 4) they match; the caller has checked freshness (`fuse_feedback` does both).

    Returns the heatmaps (as given when nothing is fused, else a new float32 array), per crop the index
    of the feedback person used (-1: none) and the matched joints' confidences and covariances
    (`FeedbackJoints`). Each matched person's joints are rendered with amplitude = their feedback
    confidence in [0, 1]. With `match_sigma` (heatmap px) persons are matched to crops by how well they
    agree with each crop's own detection (`joint_agreement`, at least `min_agreement`), else (None) by box
    overlap alone. With `protect_conf`, a matched joint whose detected peak is above it and farther than
    `protect_sigmas` x `match_sigma` from the feedback's joint gets no feedback (amplitude 0): where the
    feedback is confident, eq. 5 lifts even a faint peak there (another person's joint, s b F H_det, plus
    s a F) above a clear detection, so a wrong prediction (the backend's pose after a mix-up in a crowd)
    would move joints the net sees clearly onto it and keep itself alive; a joint the net is unsure of (an
    occluded, misplaced peak is weaker) is still corrected. Raises ValueError for feedback arrays of the
    wrong shape, and for `protect_conf` without `match_sigma` (its distance's unit).
    With `unflip_threshold` > 0, a crop whose net saw its person mirrored (`mirrored_crops`, joints above that
    peak value) has its left and right channels swapped before the fusion and the joints it placed from the
    facing it got wrong (head and hips) dropped; `Applied.detected` are the detected heatmaps so corrected (read
    the fused joints against them).
    """
    if protect_conf is not None and match_sigma is None:
        raise ValueError(f"feedback protection (protect_conf {protect_conf}) measures its distance in match sigmas: "
                         "give match_sigma too, or protect_conf=None")
    n, j = heatmaps.shape[:2]
    rows, conf = present_feedback(joints, cov, conf, j)
    # Every person's joints and covariances in every crop's heatmap px (N, P, J, 5), in one product.
    in_crops = np.matmul(rows, joint_maps(heatmap_from_image, name="heatmap_from_image")[:, None])
    seen = None
    if len(rows) and (match_sigma is not None or unflip_threshold > 0):
        seen = _detection_against(heatmaps, in_crops[..., :2], both_sides=unflip_threshold > 0)
    agreement = None if match_sigma is None or seen is None else seen.agreement(conf, match_sigma)
    ic, ip = match_feedback(crops, rows[..., :2], conf, min_iou=min_iou, aspect=aspect, scale=scale,
                            agreement=agreement, min_agreement=min_agreement)
    additive, multiplicative = gains.scale * gains.alpha, gains.scale * gains.beta
    if len(ic) == 0:
        said = FeedbackJoints(np.zeros((n, j)), np.zeros((n, j, 3)), additive, multiplicative)
        return Applied(heatmaps, np.full(n, -1, dtype=np.int64), said)
    mapped = in_crops[ic, ip]  # the matched persons' centres and covariances in their crops (a copy)
    hm_cov = _floor_and_cap(mapped[..., 2:], sigma_floor, sigma_cap)  # floors mapped's in place
    amplitude = conf.take(ip, axis=0)
    mirrored = None
    if unflip_threshold > 0:
        mirrored = _mirrored(seen.value[ic], seen.distance2[ic, ip], amplitude > 0, unflip_threshold)
        if np.logical_or.reduce(mirrored):
            heatmaps = np.array(heatmaps, dtype=np.float32)
            turned = ic[mirrored]
            heatmaps[turned] = heatmaps[turned][:, list(FLIP)]
            heatmaps[turned[:, None], _BY_FACING] = 0.0  # nor fused: absent (see `mirrored_crops`)
            amplitude = np.where(mirrored[:, None] & _IS_BY_FACING, 0.0, amplitude)
        else:
            mirrored = None
    if protect_conf is not None and seen is not None:
        # A joint the net sees clearly (peak above protect_conf) keeps it where the feedback is far from it.
        distance2, value = seen.fused(ic, ip, mirrored)
        far = distance2 > (protect_sigmas * match_sigma) ** 2
        amplitude = np.where(far & (value > protect_conf), 0.0, amplitude)
    scaled = render(mapped[..., :2], hm_cov, amplitude * _feedback_scale(gains), heatmaps.shape[2:])
    peak = None if seen is None else seen.peak(ic, mirrored)
    if len(ic) == n:  # the usual case: every crop has feedback (ic is 0 .. N-1, ip is per crop)
        said = FeedbackJoints(amplitude, mapped[..., 2:], additive, multiplicative, peak)
        return Applied(_fuse_scaled(scaled, heatmaps, gains), ip, said, heatmaps)
    said = FeedbackJoints(np.zeros((n, j)), np.zeros((n, j, 3)), additive, multiplicative, peak)
    said.conf[ic] = amplitude
    said.cov[ic] = mapped[..., 2:]
    used = np.full(n, -1, dtype=np.int64)
    used[ic] = ip
    out = np.array(heatmaps, dtype=np.float32)
    out[ic] = _fuse_scaled(scaled, out[ic], gains)
    return Applied(out, used, said, heatmaps)


class _Detection(NamedTuple):
    """Each crop's detection as its net saw it, read against every feedback person: the detected peaks' values
    (N, S, J) and squared distances (N, P, S, J) in heatmap px to each person's joints, for S readings of the
    detection: as seen and (S = 2) mirrored (joint j read at channel FLIP[j])."""

    value: np.ndarray
    distance2: np.ndarray

    def agreement(self, conf: np.ndarray, sigma_px: float, min_evidence: float = 1.0) -> np.ndarray:
        """`joint_agreement` (N, P) of the better reading for persons of confidences (P, J): a net that saw
        the person mirrored still saw that person."""
        weight = np.minimum(np.maximum(self.value, 0.0), 1.0)[:, None] * conf[:, None]
        both = _agreement(self.distance2, weight, sigma_px, min_evidence)  # (N, P, S)
        return np.fmax.reduce(both, axis=-1) if both.shape[-1] > 1 else both[..., 0]

    def fused(self, ic: np.ndarray, ip: np.ndarray, mirrored: Optional[np.ndarray]) -> Tuple[np.ndarray, ...]:
        """Squared distances and peak values (K, J) of the detection the fusion takes in the matched crops `ic`
        (their channels swapped where `mirrored` (K,), None: none) to their persons `ip`."""
        distance2, value = self.distance2[ic, ip], self.value.take(ic, axis=0)
        if mirrored is None:
            return distance2[:, 0], value[:, 0]
        side = mirrored.astype(np.intp)
        rows = np.arange(len(ic))
        return distance2[rows, side], value[rows, side]

    def peak(self, ic: np.ndarray, mirrored: Optional[np.ndarray]) -> np.ndarray:
        """Each detected map's peak value (N, J) after the mirrored crops' swap (what postprocess reads): their
        joints placed by facing are dropped, zero maps (see `mirrored_crops`)."""
        if mirrored is None:
            return self.value[:, 0]
        turned = ic[mirrored]
        side = np.zeros(len(self.value), dtype=np.intp)
        side[turned] = 1
        peak = self.value[np.arange(len(side)), side]
        peak[turned[:, None], _BY_FACING] = 0.0
        return peak


def _detection_against(heatmaps: np.ndarray, predicted: np.ndarray, both_sides: bool) -> _Detection:
    """`_Detection` of the crops' heatmaps (N, J, h, w) against the persons' joints in their heatmap px
    (N, P, J, 2), read as seen and, with `both_sides`, mirrored."""
    positions, value = detected_peaks(heatmaps)
    if both_sides:
        positions, value = positions.take(_SIDES, axis=1), value.take(_SIDES, axis=1)  # (N, 2, J, 2), (N, 2, J)
    else:
        positions, value = positions[:, None], value[:, None]
    return _Detection(value, _distance2(positions, predicted))


def _distance2(positions: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Squared distances (N, P, S, J) of detected joints (N, S, J, 2) to predicted ones (N, P, J, 2)."""
    offset = predicted[:, :, None] - positions[:, None]
    offset *= offset
    return offset[..., 0] + offset[..., 1]


_LATERAL = np.array([j for j, mirror in enumerate(FLIP) if mirror != j])
_SIDES = np.array([list(range(len(FLIP))), list(FLIP)])  # (2, J): each joint's channel as seen and mirrored
_OWN_AND_MIRROR = _SIDES[:, _LATERAL]  # (2, L): each left or right joint and its mirror joint
# Where, in a crop's squared distances as seen and mirrored (2 J,) flat, each lateral joint's peak is compared
# with the feedback of its own joint (its own, as seen) and of its mirror joint (the mirror's, mirrored).
_OWN_AND_MIRROR_FLAT = np.stack([_LATERAL, len(FLIP) + _OWN_AND_MIRROR[1]])
# The joints a net places from which way it believes the person faces: the head's (from the head's orientation) and
# the hips (joint centres inside the pelvis, placed from its front or its back; see `mirrored_crops`).
_BY_FACING = np.array([JOINT_INDEX[name] for name in ("nose", "left_eye", "right_eye", "left_ear", "right_ear",
                                                      "left_hip", "right_hip")])
_IS_BY_FACING = np.isin(np.arange(len(FLIP)), _BY_FACING)


def mirrored_crops(peaks: Tuple[np.ndarray, np.ndarray], centres: np.ndarray, present: np.ndarray, threshold: float,
                   ratio: float = 0.5) -> np.ndarray:
    """Per crop (N,) whether its net saw the person mirrored: over the left and right joints whose detected
    peak (`detected_peaks` of the crops: positions (N, J, 2), values (N, J)) is above `threshold` and whose
    feedback is `present` (N, J), with the feedback's centres (N, J, 2) in heatmap px, the sum of distances of
    each peak to the feedback of its mirror joint is below `ratio` times that to its own. A net seeing a
    person from behind can swap the sides of the whole body; the other views, through the feedback, know
    which is which. One decision per person keeps the sides consistent (fusing a mirrored detection joint by
    joint can put both ankles on one). Such a net got the facing wrong (a front taken for a back, or the
    reverse): its limbs' joints are where they are with the sides' names swapped, but the head's (nose, eyes,
    ears) it placed from a head turned the wrong way round, and the hips from the pelvis seen from the wrong
    side, so `apply_feedback` drops those rather than swapping them. On the Pose2Sim demo's cam02 (31 frames
    its net saw mirrored) the face sat on the back of the head, 35 px off; swapped back, the ears were 27 px
    off against 21 in the crops seen right, the hips 23 against 14 (20 px low, as BlazePose puts hips seen
    from behind), the limbs 11 against 14."""
    positions, value = peaks
    distance2 = _distance2(positions.take(_SIDES, axis=1), centres[:, None])[:, 0]  # (N, 2, J)
    return _mirrored(value[:, None], distance2, present, threshold, ratio)


def _mirrored(value: np.ndarray, distance2: np.ndarray, present: np.ndarray, threshold: float,
              ratio: float = 0.5) -> np.ndarray:
    """`mirrored_crops` from the detection's peak values (N, S, J) and squared distances (N, 2, J) of each joint
    to its feedback as seen (joint j's peak) and mirrored (channel FLIP[j]'s peak), as `_Detection` has them:
    a lateral joint's distance to the feedback of its mirror joint is the mirrored reading's at that joint."""
    usable = (value[:, 0] > threshold) & present
    both = usable.take(_OWN_AND_MIRROR[0], axis=1) & usable.take(_OWN_AND_MIRROR[1], axis=1)  # (N, L)
    # Each lateral peak's distance to the feedback of its own joint and of its mirror joint (N, 2, L).
    distances = np.sqrt(distance2.reshape(len(value), -1).take(_OWN_AND_MIRROR_FLAT, axis=1))
    own, swapped = np.add.reduce(np.where(both[:, None], distances, 0.0), axis=-1).T
    return (np.add.reduce(both, axis=1) >= 4) & (swapped < ratio * own)


class FeedbackJoints(NamedTuple):
    """What the feedback fused into each crop says per joint, for reading joints off the fused heatmaps
    (`heatmaps.postprocess(..., detected=, feedback=)`): the matched person's confidences (N, J) (0: no
    feedback for that crop or joint), their covariances (N, J, 3) in heatmap px plus sigma_floor^2 (never 0,
    and not capped: no more certain than the backend's prediction), and eq. 5's factors on the rendered
    feedback map F in H = H_det + F (s a + s b H_det)."""

    conf: np.ndarray
    cov: np.ndarray
    additive: float
    multiplicative: float
    detected_peak: Optional[np.ndarray] = None  # each detected map's peak value (N, J) float64; None: not known


class Applied(NamedTuple):
    """`apply_feedback`'s result: the heatmaps (N, J, h, w), per crop the feedback person used (N,) (-1:
    none), what the feedback says per joint (`FeedbackJoints`) and the detected heatmaps the fusion took
    (mirrored crops' sides swapped; None: as given)."""

    heatmaps: np.ndarray
    person: np.ndarray
    joints: FeedbackJoints
    detected: Optional[np.ndarray] = None


class Fused(NamedTuple):
    """Heatmaps after feedback (N, J, h, w), the feedback person used per crop (N,) (-1: none) and the
    feedback's age in ns when any crop used it (for `Frame2D.feedback_age_ns`), else None."""

    heatmaps: np.ndarray
    person: np.ndarray
    age_ns: Optional[int]


def fuse_feedback(heatmaps: np.ndarray, crops: np.ndarray, heatmap_from_image: np.ndarray,
                  joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, target_ns: int, capture_ns: int,
                  gains: FeedbackGains, max_age_s: float = 1.0, **options: float) -> Fused:
    """`apply_feedback` for feedback predicted for `target_ns` on a frame captured at `capture_ns`: stale
    feedback (see `is_fresh`) changes nothing. `options` are apply_feedback's keyword arguments."""
    if not is_fresh(target_ns, capture_ns, max_age_s=max_age_s):
        return Fused(heatmaps, np.full(len(heatmaps), -1, dtype=np.int64), None)
    applied = apply_feedback(heatmaps, crops, heatmap_from_image, joints, cov, conf, gains, **options)
    out, used = applied.heatmaps, applied.person
    return Fused(out, used, feedback_age_ns(target_ns, capture_ns) if np.any(used >= 0) else None)
