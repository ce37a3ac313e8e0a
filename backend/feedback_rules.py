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
from edgepose.device.feedback import PROTECT_SIGMAS, heatmap_covariance
from edgepose.proto.config import parse_sensor_config

from .jit import kernel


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


def fuse_joints(det_joints: np.ndarray, det_cov: np.ndarray, det_conf: np.ndarray, fb_joints: np.ndarray,
                fb_cov: np.ndarray, fb_conf: np.ndarray, cell: np.ndarray,
                rules: SensorFeedbackRules) -> "FusedJoints":
    """The rules (module docstring) on N joints present in both: positions (N, 2), packed covariances
    (N, 3), confidences (N,) of the detection and of the feedback, `cell` image px per heatmap px (N,)."""
    c_f = _floored_and_capped(fb_cov, cell, rules)
    joints, cov, conf = np.empty_like(det_joints, dtype=np.float64), np.empty((len(cell), 3)), np.empty(len(cell))
    _fuse(np.ascontiguousarray(det_joints, dtype=np.float64), np.ascontiguousarray(det_cov, dtype=np.float64),
          np.ascontiguousarray(det_conf, dtype=np.float64), np.ascontiguousarray(fb_joints, dtype=np.float64),
          c_f, np.ascontiguousarray(fb_conf, dtype=np.float64), np.ascontiguousarray(cell, dtype=np.float64),
          rules.valid_threshold, rules.protect_conf, rules.protect_sigmas * rules.match_sigma_px,
          float(rules.snap_px), rules.conf_share, joints, cov, conf)
    return FusedJoints(joints, cov, conf)


@kernel
def _inverse(a: float, b: float, c: float) -> tuple:
    """The inverse of the packed symmetric 2x2 matrix (xx a, xy b, yy c), packed: the adjugate over the
    determinant."""
    inv_det = 1.0 / (a * c - b * b)
    return c * inv_det, b * -inv_det, a * inv_det


@kernel
def _fuse(det_joints, det_cov, det_conf, fb_joints, c_f, fb_conf, cell, valid, protect_conf, protect_px, snap_px,
          share, joints, cov, conf) -> None:
    """`fuse_joints` joint by joint into joints, cov, conf (the feedback's covariances `c_f` already floored
    and capped). A loop rather than numpy: a 64-camera frame set fuses about 10,000 joints, and the rules' thirty
    array operations with their temporaries cost several ms there."""
    for i in range(len(cell)):
        dx, dy, fx, fy = det_joints[i, 0], det_joints[i, 1], fb_joints[i, 0], fb_joints[i, 1]
        d0, d1, d2 = _inverse(det_cov[i, 0] + 1e-9, det_cov[i, 1], det_cov[i, 2] + 1e-9)
        f0, f1, f2 = _inverse(c_f[i, 0], c_f[i, 1], c_f[i, 2])
        p0, p1, p2 = _inverse(d0 + f0, d1 + f1, d2 + f2)
        y0 = (d0 * dx + d1 * dy) + (f0 * fx + f1 * fy)
        y1 = (d1 * dx + d2 * dy) + (f1 * fx + f2 * fy)
        peak_x, peak_y = p0 * y0 + p1 * y1, p1 * y0 + p2 * y1
        seen = det_conf[i] > valid
        ax, ay = fx - dx, fy - dy
        reach = protect_px * cell[i]
        kept = (ax * ax + ay * ay > reach * reach) and det_conf[i] > protect_conf
        # The detection's closest point within the snap's square window about the peak (the peak itself for a
        # joint the net would not see); a protected joint gets no feedback: it stays, F 0 there.
        if kept:
            px, py = dx, dy
        else:
            radius = snap_px * cell[i] if seen else 0.0
            px = min(max(dx, peak_x - radius), peak_x + radius)
            py = min(max(dy, peak_y - radius), peak_y + radius)
        joints[i, 0], joints[i, 1] = px, py
        mx, my = px - dx, py - dy
        if seen or kept:
            cov[i, 0], cov[i, 1], cov[i, 2] = det_cov[i, 0] + mx * mx, det_cov[i, 1] + mx * my, det_cov[i, 2] + my * my
        else:
            cov[i, 0], cov[i, 1], cov[i, 2] = c_f[i, 0], c_f[i, 1], c_f[i, 2]
        if not seen:
            conf[i] = det_conf[i]
            continue
        ex, ey = px - fx, py - fy
        shown = 0.0 if kept else fb_conf[i] * np.exp(-0.5 * (f0 * ex * ex + 2.0 * f1 * ex * ey + f2 * ey * ey))
        level = det_conf[i] * np.exp(-0.5 * (d0 * mx * mx + 2.0 * d1 * mx * my + d2 * my * my))
        conf[i] = min(max(level + share * shown * (1.0 - level), 0.0), 1.0)


class FusedJoints(NamedTuple):
    """`fuse_joints`' result: positions (N, 2), packed covariances (N, 3), confidences (N,)."""

    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray
