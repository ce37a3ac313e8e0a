"""Prediction and feedback reprojection (paper Sec. III-D): per-joint linear velocity over the last frames,
extrapolated by the measured pipeline delay with extra isotropic noise, and the predicted 3D Gaussians
reprojected into each camera by the unscented transform through the full (distorted) camera model.

The delay: a sensor reports in Frame2D.feedback_age_ns the age of the feedback it used, capture time of its
frame minus the feedback's target_ns (edgepose.device.feedback), and uses only feedback whose target is not
in the future. The horizon that feedback needed was therefore age + the delay it was predicted with (which
DelayEstimator remembers per target), and these are its samples. Feedback predicted too far ahead is never
used and reports nothing, so when a sensor's samples run out the estimate falls back to the backend's own
latency measured by the clock (frame-set capture to now), a lower bound from which the ages pull it up again.
"""
import statistics
from collections import deque
from typing import Deque, Dict, List, NamedTuple, Optional, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig, normalised_to_pixels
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


# Frame2D carries feedback_age in 10 us units (floored, and 0 for a prediction that landed a hair after the
# capture), so capture_ns - age lands within 10 us of the target the feedback was sent for.
AGE_RESOLUTION_NS = 10_000


class DelayEstimator:
    """Running per-sensor estimate of the pipeline delay (the prediction horizon), in ns: the median of the
    sensor's recent horizon samples (feedback age + the delay that feedback was predicted with), else the
    median of the backend's recent clock-measured latency, else `default_s`. Samples older than
    `max_sample_age_s` are forgotten; at most `window` samples are kept per source."""

    def __init__(self, default_s: float = 0.1, window: int = 30, max_sample_age_s: float = 3.0,
                 max_delay_s: float = 1.0):
        if not default_s >= 0 or not max_delay_s > 0:
            raise ValueError(f"delays default_s={default_s!r}, max_delay_s={max_delay_s!r}: expected >= 0, > 0")
        self.default_ns = int(default_s * 1e9)
        self.max_ns = int(max(max_delay_s, default_s) * 1e9)
        self.window = int(window)
        self.max_sample_age_ns = int(max_sample_age_s * 1e9)
        self._ages: Dict[str, Deque[Tuple[int, int]]] = {}
        self._latency: Deque[Tuple[int, int]] = deque(maxlen=self.window)
        self._sent: Dict[str, Deque[Tuple[int, int]]] = {}         # per sensor: (target_ns, delay_ns) sent

    def observe_feedback_age(self, sensor_id: str, capture_ns: int, age_ns: Optional[int], now_ns: int) -> None:
        """A Frame2D's capture_ns and feedback_age_ns (None: no feedback used, nothing learnt). The feedback
        it used was the one for target capture_ns - age_ns; ages out of range (< 0 or above max_delay_s)
        and feedback this estimator did not plan are ignored."""
        if age_ns is None or not 0 <= age_ns <= self.max_ns:
            return
        target = capture_ns - age_ns
        used = [delay for sent_target, delay in self._sent.get(sensor_id, ())
                if abs(target - sent_target) < AGE_RESOLUTION_NS]
        if used:
            sample = min(age_ns + used[-1], self.max_ns)
            self._ages.setdefault(sensor_id, deque(maxlen=self.window)).append((now_ns, sample))

    def observe_latency(self, capture_ns: int, now_ns: int) -> None:
        """The backend's own latency: a frame set captured at capture_ns is being processed at now_ns."""
        latency = now_ns - capture_ns
        if 0 <= latency <= self.max_ns:
            self._latency.append((now_ns, latency))

    def _recent_median(self, samples: Deque[Tuple[int, int]], now_ns: int) -> Optional[int]:
        values = [value for stamp, value in samples if now_ns - stamp <= self.max_sample_age_ns]
        return int(statistics.median(values)) if values else None   # a few dozen ints: far cheaper than numpy

    def plan(self, sensor_id: str, capture_ns: int, now_ns: int) -> Tuple[int, int]:
        """(target_ns, delay_ns) of the next feedback to `sensor_id` for a frame set captured at capture_ns;
        remembered, so that the age a sensor reports for it becomes a sample."""
        delay = self._recent_median(self._ages.get(sensor_id, ()), now_ns)
        if delay is None:
            delay = self._recent_median(self._latency, now_ns)
        if delay is None:
            delay = self.default_ns
        self._sent.setdefault(sensor_id, deque(maxlen=4 * self.window)).append((capture_ns + delay, delay))
        return capture_ns + delay, delay


def reproject(rig: CameraRig, joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, ids: np.ndarray,
              kappa: float = 0.5, min_sigma_m: float = 1e-3, margin: float = 0.25) -> List[Persons2D]:
    """Predicted 3D persons -> the feedback Persons2D of every camera of the rig, in rig order.

    joints (P, J, 3), cov (P, J, 6), conf (P, J) for all cameras, or with a leading camera axis (C, ...)
    when each camera has its own horizon; ids (P,). Each joint's Gaussian is pushed through the distorted
    projection by the unscented transform (kappa), all cameras at once, giving the 2D mean and covariance
    (xx, xy, yy). A joint is absent in a view (conf 0, zeros) when it was absent, when a sigma point is
    behind the camera, when its mean falls outside the image, or when its undistorted projection is
    farther than `margin` x the image size outside the image (where the distortion polynomial can fold
    points back into view). Persons with no joint left in a view are dropped from it; boxes are the extent
    of the visible joints, scores their mean confidence, ids the given (global) ids."""
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim == 4 and len(joints) != len(rig):
        raise ValueError(f"predictions for {len(joints)} cameras, the rig has {len(rig)}: give one per camera")
    count = joints.shape[-3]
    if count == 0:
        return [Persons2D.empty(joints.shape[-2]) for _ in rig]
    full = covariances.floor_eigenvalues(covariances.unpack(cov), min_sigma_m ** 2)
    points, weights = unscented.sigma_points(joints, full, kappa)                   # (C?, P, J, S, 3)
    points = np.broadcast_to(points, (len(rig),) + points.shape[-4:])
    conf = np.broadcast_to(np.asarray(conf, dtype=np.float64), (len(rig),) + joints.shape[-3:-1])
    # One (points, 3) x (3, 3) product per camera: broadcasting R over persons and joints would run a tiny
    # product per joint (twice the time at 16 cameras).
    cam = (points.reshape(len(rig), -1, 3) @ np.swapaxes(rig.R, -1, -2)).reshape(points.shape)
    cam += rig.t[:, None, None, None]
    K, dist = rig.K[:, None, None, None], rig.dist[:, None, None, None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):            # masked below
        normalised = cam[..., :2] / cam[..., 2:]
        mean, cov2 = unscented.moments(normalised_to_pixels(normalised, K, dist), weights)
    focal, centre = rig.K[:, [0, 1], [0, 1]][:, None, None], rig.K[:, :2, 2][:, None, None]   # (C, 1, 1, 2)
    pinhole = normalised[..., 0, :] * focal + centre
    size = rig.sizes[:, None, None]
    near = np.all((pinhole >= -margin * size) & (pinhole <= (1.0 + margin) * size), axis=-1)
    inside = np.all((mean >= -0.5) & (mean < size - 0.5), axis=-1)
    visible = (conf > 0) & (cam[..., 2] > 0).all(-1) & near & inside                # (C, P, J)
    visible &= np.isfinite(mean).all(-1) & np.isfinite(cov2).all((-1, -2))
    packed = covariances.pack(np.where(visible[..., None, None], cov2, 0.0))
    mean = np.where(visible[..., None], mean, 0.0)
    out_conf = np.where(visible, conf, 0.0)
    lower = np.where(visible[..., None], mean, np.inf).min(axis=2)
    upper = np.where(visible[..., None], mean, -np.inf).max(axis=2)
    boxes = np.concatenate([lower, upper], axis=-1)                                # (C, P, 4)
    with np.errstate(invalid="ignore", divide="ignore"):                          # persons not in view
        scores = out_conf.sum(axis=-1) / visible.sum(axis=-1)
    ids = np.asarray(ids, dtype=np.int64)
    keep = visible.any(axis=-1)                                                   # (C, P)
    return [Persons2D(boxes[c, k], scores[c, k], ids[k], mean[c, k], out_conf[c, k], packed[c, k])
            for c, k in enumerate(keep)]
