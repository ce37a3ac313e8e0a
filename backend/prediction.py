"""Prediction and feedback reprojection (paper Sec. III-D): per-joint linear velocity over the last frames,
extrapolated by the measured pipeline delay with extra isotropic noise, and the predicted 3D Gaussians
reprojected into each camera by the unscented transform through the full (distorted) camera model.

The delay: a sensor reports in Frame2D.feedback_age_ns the age of the feedback it used, capture time of its
frame minus the feedback's target_ns (edgepose.device.feedback), and uses only feedback whose target is not
in the future. The horizon that feedback needed was therefore age + the delay it was predicted with, which
is what DelayEstimator collects. Feedback predicted too far ahead is never used and reports nothing, so
when a sensor's samples run out the estimate falls back to the backend's own latency measured by the clock
(frame-set capture to now), a lower bound from which the ages pull it up again.
"""
from collections import deque
from typing import Deque, Dict, NamedTuple, Optional, Tuple

import numpy as np
from edgepose.proto.wire import Persons2D

from . import covariances, unscented


class Prediction(NamedTuple):
    """Predicted persons: means (P, J, 3) m, packed covariances (P, J, 6) m^2, confidences (P, J)."""

    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray


def joint_velocities(times_ns: np.ndarray, joints: np.ndarray, conf: np.ndarray,
                     frames: int = 3) -> np.ndarray:
    """Per-joint velocities (P, J, 3) in m/s from histories, oldest first: times (P, H) ns, joints
    (P, H, J, 3), conf (P, H, J). The mean of the finite-difference velocities over the last `frames`
    intervals in which the joint was seen at both ends; zero where there is none (padding: conf 0)."""
    if frames < 1:
        raise ValueError(f"prediction.velocity_frames is {frames!r}: expected an integer >= 1")
    times = np.asarray(times_ns, dtype=np.int64)
    joints = np.asarray(joints, dtype=np.float64)
    span = min(frames, times.shape[1] - 1)
    if span < 1:
        return np.zeros(joints.shape[:1] + joints.shape[2:])
    dt = np.diff(times[:, -span - 1:], axis=1) * 1e-9                              # (P, K)
    seen = np.asarray(conf)[:, -span - 1:] > 0
    both = seen[:, 1:] & seen[:, :-1] & (dt > 0)[..., None]                         # (P, K, J)
    step = np.diff(joints[:, -span - 1:], axis=1) / np.where(dt > 0, dt, 1.0)[..., None, None]
    total = np.where(both[..., None], step, 0.0).sum(axis=1)
    return total / np.maximum(both.sum(axis=1), 1)[..., None]


def predict(joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, velocity: np.ndarray, horizon_s,
            noise_m: float = 0.12) -> Prediction:
    """Constant-velocity prediction `horizon_s` ahead (scalar or (P,)) of joints (P, J, 3) with packed
    covariances (P, J, 6); the covariance grows by noise_m^2 on each axis. Absent joints stay absent."""
    horizon = np.broadcast_to(np.asarray(horizon_s, dtype=np.float64), np.shape(joints)[:1])
    present = np.asarray(conf) > 0
    mean = np.where(present[..., None], joints + velocity * horizon[:, None, None], 0.0)
    grown = np.asarray(cov, dtype=np.float64) + (noise_m ** 2) * np.array([1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    return Prediction(mean, np.where(present[..., None], grown, 0.0), np.where(present, conf, 0.0))


class DelayEstimator:
    """Running per-sensor estimate of the pipeline delay (the prediction horizon), in ns: the median of the
    sensor's recent horizon samples (feedback age + the delay that feedback was predicted with), else the
    median of the backend's recent clock-measured latency, else `default_s`. Samples older than
    `max_sample_age_s` are forgotten; at most `window` samples are kept per source."""

    def __init__(self, default_s: float = 0.1, window: int = 30, max_sample_age_s: float = 3.0,
                 max_delay_s: float = 1.0):
        if not 0 <= default_s <= max_delay_s:
            raise ValueError(f"prediction.default_delay_s is {default_s!r}: expected 0 to {max_delay_s}")
        self.default_ns = int(default_s * 1e9)
        self.max_ns = int(max_delay_s * 1e9)
        self.window = int(window)
        self.max_sample_age_ns = int(max_sample_age_s * 1e9)
        self._ages: Dict[str, Deque[Tuple[int, int]]] = {}
        self._latency: Deque[Tuple[int, int]] = deque(maxlen=self.window)
        self._published: Dict[str, int] = {}

    def observe_feedback_age(self, sensor_id: str, age_ns: Optional[int], now_ns: int) -> None:
        """A Frame2D's feedback_age_ns (None: no feedback used, nothing learnt). Out-of-range ages (< 0 or
        above max_delay_s) are ignored: a sensor never uses such feedback."""
        if age_ns is None or not 0 <= age_ns <= self.max_ns:
            return
        sample = age_ns + self._published.get(sensor_id, self.default_ns)
        self._ages.setdefault(sensor_id, deque(maxlen=self.window)).append((now_ns, min(sample, self.max_ns)))

    def observe_latency(self, capture_ns: int, now_ns: int) -> None:
        """The backend's own latency: a frame set captured at capture_ns is being processed at now_ns."""
        latency = now_ns - capture_ns
        if 0 <= latency <= self.max_ns:
            self._latency.append((now_ns, latency))

    def _recent_median(self, samples: Deque[Tuple[int, int]], now_ns: int) -> Optional[int]:
        values = [value for stamp, value in samples if now_ns - stamp <= self.max_sample_age_ns]
        return int(np.median(values)) if values else None

    def delay_ns(self, sensor_id: str, now_ns: int) -> int:
        """The horizon for the next feedback to `sensor_id`; remembered as the delay that feedback used."""
        estimate = self._recent_median(self._ages.get(sensor_id, ()), now_ns)
        if estimate is None:
            estimate = self._recent_median(self._latency, now_ns)
        if estimate is None:
            estimate = self.default_ns
        self._published[sensor_id] = estimate
        return estimate


def reproject(camera, joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, ids: np.ndarray,
              kappa: float = 0.5, min_sigma_m: float = 1e-3, margin: float = 0.25) -> Persons2D:
    """Predicted 3D persons -> the feedback Persons2D of one camera (an edgepose.proto.camera.Camera).

    Each joint's Gaussian is pushed through camera.project by the unscented transform (kappa), giving the
    2D mean and covariance (xx, xy, yy). A joint is absent (conf 0, zeros) when it was absent, when a sigma
    point is behind the camera, when its mean falls outside the image, or when its undistorted projection is
    farther than `margin` x the image size outside the image (where the distortion polynomial can fold points
    back into view). Persons with no joint left are dropped; boxes are the extent of the visible joints,
    scores their mean confidence, ids the given (global) ids."""
    joints = np.asarray(joints, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    if len(joints) == 0:
        return Persons2D.empty(joints.shape[1])
    full = covariances.floor_eigenvalues(covariances.unpack(cov), min_sigma_m ** 2)
    points, weights = unscented.sigma_points(joints, full, kappa)                   # (P, J, 7, 3)
    cam = camera.world_to_camera(points)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):            # masked below
        mean, cov2 = unscented.moments(camera.project(points), weights)
    pinhole = cam[..., 0, :2] / np.where(cam[..., 0, 2:] > 0, cam[..., 0, 2:], 1.0)
    pinhole = pinhole * np.diag(camera.K)[:2] + camera.K[:2, 2]
    size = np.asarray(camera.size, dtype=np.float64)
    near = np.all((pinhole >= -margin * size) & (pinhole <= (1.0 + margin) * size), axis=-1)
    visible = (conf > 0) & (cam[..., 2] > 0).all(-1) & near & camera.in_image(mean)
    visible &= np.isfinite(mean).all(-1) & np.isfinite(cov2).all((-1, -2))
    keep = visible.any(axis=1)
    visible = visible[keep]
    mean = np.where(visible[..., None], mean[keep], 0.0)
    packed = np.where(visible[..., None], covariances.pack(cov2[keep]), 0.0)
    out_conf = np.where(visible, conf[keep], 0.0)
    lower = np.where(visible[..., None], mean, np.inf).min(axis=1)
    upper = np.where(visible[..., None], mean, -np.inf).max(axis=1)
    boxes = np.concatenate([lower, upper], axis=1)
    scores = out_conf.sum(axis=1) / visible.sum(axis=1)
    return Persons2D(boxes, scores, np.asarray(ids, dtype=np.int64)[keep], mean, out_conf, packed)
