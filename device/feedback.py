"""Semantic feedback on the sensor (paper Sec. III-D): freshness, matching to crops, rendering, fusion (eq. 5).

The backend sends each sensor the predicted skeletons reprojected into its view: joints (P, J, 2) and
covariances (P, J, 3) in image px, confidences (P, J) with 0 = absent. They are matched to the current crops,
rendered as Gaussians into each matched crop's heatmap space and fused with the detected heatmaps.
"""
import math
from dataclasses import dataclass
from typing import Tuple

import numpy as np

from .crops import apply_affine, crop_boxes, keypoint_boxes, match_boxes, transform_covariance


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
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError("feedback gain {} must be a finite number >= 0, got {!r}".format(name, value))
        if self.alpha + self.beta >= 1:
            raise ValueError("feedback gains need alpha + beta < 1, got alpha={} + beta={} = {}; lower one of them"
                             .format(self.alpha, self.beta, self.alpha + self.beta))

    @property
    def scale(self) -> float:
        """s = 1 / (1 - alpha - beta), which makes positive feedback never lower a heatmap value."""
        return 1.0 / (1.0 - self.alpha - self.beta)


def fuse(detected: np.ndarray, feedback: np.ndarray, gains: FeedbackGains) -> np.ndarray:
    """Eq. 5: s ((1 - a - b) H_det + a H_fb + b H_fb * H_det), computed as H_det + s H_fb (a + b H_det).

    The result is not renormalised: where feedback agrees with the detection it exceeds 1 (up to s), which
    keeps the peak where both agree and the covariance's shape (its threshold correction scales with the
    peak). Confidences are clipped to [0, 1] when joints are read (`heatmaps.postprocess`), so a joint with
    feedback is never less confident than without, and a channel without feedback (H_fb = 0) is unchanged.
    """
    s = gains.scale
    out = detected * (s * gains.beta) + s * gains.alpha
    out *= feedback
    out += detected
    return out


def feedback_age_ns(target_ns: int, capture_ns: int) -> int:
    """Age of feedback predicted for `target_ns` when used on a frame captured at `capture_ns`."""
    return int(capture_ns) - int(target_ns)


def is_fresh(target_ns: int, capture_ns: int, max_age_s: float = 1.0) -> bool:
    """Whether feedback for `target_ns` may be used on a frame captured at `capture_ns`: not older than
    `max_age_s` and not stamped after the capture (a clock or sender fault)."""
    return 0 <= feedback_age_ns(target_ns, capture_ns) <= max_age_s * 1e9


def match_feedback(crops: np.ndarray, joints: np.ndarray, conf: np.ndarray, min_iou: float = 0.4,
                   aspect: float = 0.75, scale: float = 1.25) -> Tuple[np.ndarray, np.ndarray]:
    """Match feedback persons to crops by Hungarian on 1 - IoU; returns index arrays (crop, person).

    Each feedback person's box is the box of its present joints (conf > 0) padded and enlarged like a crop,
    so that it compares like for like with crops (which are padded to the model aspect and enlarged).
    Persons with fewer than two present joints have no extent and are not matched.
    """
    boxes, count = keypoint_boxes(joints, conf, threshold=0.0)
    usable = np.flatnonzero(count >= 2)
    ic, ip = match_boxes(crops, crop_boxes(boxes[usable], aspect=aspect, scale=scale), min_iou)
    return ic, usable[ip]


def heatmap_covariance(cov: np.ndarray, heatmap_from_image: np.ndarray, sigma_floor: float = 1.5,
                       sigma_cap: float = 10.0) -> np.ndarray:
    """Image covariances (N, J, 3) mapped to heatmap px^2 by each crop's affine (N, 2, 3) (A C A^T), plus
    sigma_floor^2 I, with each principal sigma capped at `sigma_cap` (both in heatmap px)."""
    if not 0 < sigma_floor <= sigma_cap:
        raise ValueError("feedback sigmas need 0 < sigma_floor <= sigma_cap, got {} and {}"
                         .format(sigma_floor, sigma_cap))
    mapped = transform_covariance(heatmap_from_image, cov)
    hxx, hxy, hyy = np.moveaxis(mapped, -1, 0)
    # Eigen-decomposition of the symmetric 2x2 in closed form, so the cap is applied on principal axes;
    # clipping from below too keeps a malformed (not positive semi-definite) input renderable.
    mean = 0.5 * (hxx + hyy) + sigma_floor ** 2
    radius = np.hypot(0.5 * (hxx - hyy), hxy)
    angle = 0.5 * np.arctan2(2 * hxy, hxx - hyy)
    big, small = (np.clip(mean + sign * radius, sigma_floor ** 2, sigma_cap ** 2) for sign in (1, -1))
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([big * c * c + small * s * s, (big - small) * s * c, big * s * s + small * c * c], axis=-1)


def render(centres: np.ndarray, cov: np.ndarray, amplitude: np.ndarray, hw: Tuple[int, int]) -> np.ndarray:
    """Gaussians amplitude * exp(-d^T C^-1 d / 2) (N, J, h, w) float32 at centres (N, J, 2) in heatmap px with
    covariances (N, J, 3) (positive definite); a joint of amplitude 0 renders as zeros."""
    h, w = hw
    xx, xy, yy = np.moveaxis(cov, -1, 0)
    det = xx * yy - xy * xy
    dx = (np.arange(w)[None, None, :] - centres[..., :1]).astype(np.float32)
    dy = (np.arange(h)[None, None, :] - centres[..., 1:]).astype(np.float32)
    ix = (-0.5 * yy / det)[..., None].astype(np.float32) * dx * dx
    iy = (-0.5 * xx / det)[..., None].astype(np.float32) * dy * dy
    ixy = (xy / det)[..., None].astype(np.float32) * dy
    out = ixy[..., :, None] * dx[..., None, :]
    out += ix[..., None, :]
    out += iy[..., :, None]
    np.exp(out, out=out)
    out *= amplitude[..., None, None].astype(np.float32)
    return out


def present_feedback(joints: np.ndarray, cov: np.ndarray, conf: np.ndarray,
                     num_joints: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked float64 copies of feedback arrays (P, J, 2), (P, J, 3), (P, J); a joint with a non-finite value
    is marked absent (conf 0, zero position and covariance) so that it cannot poison a heatmap."""
    joints, cov, conf = (np.asarray(x, dtype=np.float64) for x in (joints, cov, conf))
    p = conf.shape[0] if conf.ndim == 2 else -1
    if conf.shape != (p, num_joints) or joints.shape != (p, num_joints, 2) or cov.shape != (p, num_joints, 3):
        raise ValueError("feedback needs joints (P, {0}, 2), cov (P, {0}, 3), conf (P, {0}), got {1}, {2}, {3}"
                         .format(num_joints, joints.shape, cov.shape, conf.shape))
    present = (conf > 0) & np.isfinite(conf) & np.isfinite(joints).all(-1) & np.isfinite(cov).all(-1)
    return (np.where(present[..., None], joints, 0.0), np.where(present[..., None], cov, 0.0),
            np.where(present, np.clip(conf, 0.0, 1.0), 0.0))


def apply_feedback(heatmaps: np.ndarray, crops: np.ndarray, heatmap_from_image: np.ndarray,
                   joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, gains: FeedbackGains,
                   min_iou: float = 0.4, sigma_floor: float = 1.5, sigma_cap: float = 10.0,
                   aspect: float = 0.75, scale: float = 1.25) -> Tuple[np.ndarray, np.ndarray]:
    """Fuse feedback persons (joints, cov, conf in image px) into the heatmaps (N, J, h, w) of their crops.

    Returns the heatmaps (fused where a crop has matched feedback, else as given; a new array) and, per crop,
    the index of the feedback person used (-1 for none). Each matched person's joints are rendered with
    amplitude = their feedback confidence in [0, 1]. Raises ValueError for arrays of the wrong shape.
    """
    out = np.array(heatmaps, dtype=np.float32)
    joints, cov, conf = present_feedback(joints, cov, conf, out.shape[1])
    ic, ip = match_feedback(crops, joints, conf, min_iou=min_iou, aspect=aspect, scale=scale)
    used = np.full(len(out), -1, dtype=np.int64)
    if len(ic) == 0:
        return out, used
    affine = np.asarray(heatmap_from_image, dtype=np.float64)[ic]
    centres = apply_affine(affine, joints[ip])
    hm_cov = heatmap_covariance(cov[ip], affine, sigma_floor=sigma_floor, sigma_cap=sigma_cap)
    rendered = render(centres, hm_cov, conf[ip], out.shape[2:])
    out[ic] = fuse(out[ic], rendered, gains)
    used[ic] = ip
    return out, used
