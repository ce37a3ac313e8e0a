"""The sensor's rules for fusing feedback into a joint (edgepose.device.feedback, device.heatmaps.postprocess),
applied to recorded point detections, for the replay, which has no heatmaps to run eq. 5 on.

Per joint present in the detection (d, covariance C_d, confidence c) and the feedback (f, C_f, c_f), with a
heatmap px of the sensor's crop around the person as the unit of the sensor's distances:
- protection: a joint seen clearly (c above `feedback.protect_conf`) whose feedback is farther than
  protect_sigmas x `feedback.match_sigma_px` gets no feedback (unchanged);
- the fused peak: the product of the two Gaussians (eq. 5's product term), the feedback's covariance floored
  by `feedback.sigma_floor_px` and capped at `feedback.sigma_cap_px` as the sensor renders it;
- a joint the net sees (c above `heatmap.valid_threshold`) is placed at the detection's highest point within
  `feedback.snap_px` of the fused peak (the square window of device.heatmaps' snap): the detection itself when
  the peak is that close, so a detection that agrees with the prediction is left as it is; its covariance is
  the detection's spread about the placed point (C_d + e e^T, e the move), its confidence D + share F (1 - D)
  with D, F the detection's and the feedback's Gaussians there (`feedback.conf_share`);
- a joint below the threshold (the sensor would not see it; the recording's detector still reported it) is
  the fused peak with the feedback's covariance, as the sensor reads a joint that only the feedback shows,
  and keeps its recorded confidence.
"""
from typing import Any, Dict, NamedTuple, Optional

import numpy as np
from edgepose.device.feedback import heatmap_covariance
from edgepose.proto.config import parse_sensor_config


class SensorFeedbackRules(NamedTuple):
    """The sensor's constants the rules use (`sensor_feedback_rules` reads them from a sensor config)."""

    valid_threshold: float
    protect_conf: float
    protect_sigmas: float
    match_sigma_px: float
    snap_px: int
    conf_share: float
    sigma_floor_px: float
    sigma_cap_px: float
    crop_aspect: float
    crop_scale: float
    crop_min_px: float
    heatmap_rows: int
    max_age_s: float


PROTECT_SIGMAS = 3.0    # device.feedback.apply_feedback's protect_sigmas, which the sensor runs with
HEATMAP_ROWS = 64       # heatmap rows of the fetched pose net (BlazePose full: 64 x 64 over its crop)


def sensor_feedback_rules(config: Optional[Dict[str, Any]] = None) -> SensorFeedbackRules:
    """The rules of a sensor config (``proto.config.parse_sensor_config``; None: the defaults the sensors run)."""
    config = parse_sensor_config("{}") if config is None else config
    fb, crop = config["feedback"], config["crop"]
    return SensorFeedbackRules(valid_threshold=config["heatmap"]["valid_threshold"], protect_conf=fb["protect_conf"],
                               protect_sigmas=PROTECT_SIGMAS, match_sigma_px=fb["match_sigma_px"],
                               snap_px=fb["snap_px"], conf_share=fb["conf_share"],
                               sigma_floor_px=fb["sigma_floor_px"], sigma_cap_px=fb["sigma_cap_px"],
                               crop_aspect=crop["aspect"], crop_scale=crop["scale"], crop_min_px=crop["min_size_px"],
                               heatmap_rows=HEATMAP_ROWS,
                               max_age_s=fb["max_age_s"])


def heatmap_px(boxes: np.ndarray, rules: SensorFeedbackRules) -> np.ndarray:
    """Image px per heatmap px (N,) of the sensor's crop about each box (N, 4): the box padded to the crop
    aspect and enlarged (device.crops.crop_boxes), at least the sensor's smallest crop (a person of one joint
    has no extent), over the heatmap's rows."""
    width, height = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    side = np.maximum(rules.crop_scale * np.maximum(height, width / rules.crop_aspect), rules.crop_min_px)
    return side / rules.heatmap_rows


_IDENTITY = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])   # one crop's affine: covariances as they are


def _floored_and_capped(cov: np.ndarray, cell: np.ndarray, rules: SensorFeedbackRules) -> np.ndarray:
    """Feedback covariances (N, 3) packed, in image px^2, as the sensor renders them (device.feedback's
    `heatmap_covariance` in heatmap px of `cell` image px: plus sigma_floor^2, principal sigmas capped)."""
    in_cells = (cov / (cell ** 2)[:, None])[None]
    return heatmap_covariance(in_cells, _IDENTITY, rules.sigma_floor_px, rules.sigma_cap_px)[0] * (cell ** 2)[:, None]


def _inverse(cov: np.ndarray) -> np.ndarray:
    """Inverses of packed 2x2 covariances (N, 3), packed: the adjugate (yy, -xy, xx) over the determinant."""
    inv_det = 1.0 / (cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2)
    out = np.empty_like(cov)
    np.multiply(cov[:, 2], inv_det, out=out[:, 0])
    np.multiply(cov[:, 1], -inv_det, out=out[:, 1])
    np.multiply(cov[:, 0], inv_det, out=out[:, 2])
    return out


def _times(packed: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Products (N, 2) of packed symmetric 2x2 matrices (N, 3) and vectors (N, 2)."""
    return np.stack([packed[:, 0] * x[:, 0] + packed[:, 1] * x[:, 1],
                     packed[:, 1] * x[:, 0] + packed[:, 2] * x[:, 1]], axis=-1)


def _mahalanobis(x: np.ndarray, mean: np.ndarray, info: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances (N,) of points (N, 2) from means (N, 2) under packed inverses (N, 3)."""
    ex, ey = x[:, 0] - mean[:, 0], x[:, 1] - mean[:, 1]
    return info[:, 0] * ex * ex + 2.0 * info[:, 1] * ex * ey + info[:, 2] * ey * ey


def fuse_joints(det_joints: np.ndarray, det_cov: np.ndarray, det_conf: np.ndarray, fb_joints: np.ndarray,
                fb_cov: np.ndarray, fb_conf: np.ndarray, cell: np.ndarray,
                rules: SensorFeedbackRules) -> "FusedJoints":
    """The rules (module docstring) on N joints present in both: positions (N, 2), packed covariances
    (N, 3), confidences (N,) of the detection and of the feedback, `cell` image px per heatmap px (N,)."""
    c_f = _floored_and_capped(fb_cov, cell, rules)
    info_d, info_f = _inverse(det_cov + [1e-9, 0.0, 1e-9]), _inverse(c_f)
    peak = _times(_inverse(info_d + info_f), _times(info_d, det_joints) + _times(info_f, fb_joints))
    seen = det_conf > rules.valid_threshold
    apart = fb_joints - det_joints
    far = apart[:, 0] ** 2 + apart[:, 1] ** 2 > (rules.protect_sigmas * rules.match_sigma_px * cell) ** 2
    kept = far & (det_conf > rules.protect_conf)
    # The detection's closest point within the snap's square window about the peak (the peak itself for a
    # joint the net would not see); a protected joint gets no feedback: an unbounded window, F 0 there.
    radius = np.where(kept, np.inf, np.where(seen, rules.snap_px * cell, 0.0))[:, None]
    placed = np.clip(det_joints, peak - radius, peak + radius)
    move = placed - det_joints
    cov = np.where((seen | kept)[:, None], det_cov + move[:, [0, 0, 1]] * move[:, [0, 1, 1]], c_f)
    shown = np.where(kept, 0.0, fb_conf) * np.exp(-0.5 * _mahalanobis(placed, fb_joints, info_f))
    level = det_conf * np.exp(-0.5 * _mahalanobis(placed, det_joints, info_d))
    conf = np.where(seen, np.clip(level + rules.conf_share * shown * (1.0 - level), 0.0, 1.0), det_conf)
    return FusedJoints(placed, cov, conf)


class FusedJoints(NamedTuple):
    """`fuse_joints`' result: positions (N, 2), packed covariances (N, 3), confidences (N,)."""

    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray
