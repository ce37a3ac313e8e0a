"""Prediction and feedback reprojection (paper Sec. III-D): per-joint linear velocity over the last frames the
joint was measured in, extrapolated by the measured pipeline delay with extra isotropic noise, and the
predicted 3D Gaussians reprojected into each camera by the unscented transform through the full (distorted)
camera model. A joint unmeasured for tracking.max_unseen_s is no longer predicted (``extrapolate``).

The delay: a sensor reports in Frame2D.feedback_age_ns the age of the feedback it used, capture time of its
frame minus the feedback's target_ns (edgepose.device.feedback), and uses only feedback whose target is not
in the future. The horizon that feedback needed was therefore age + the delay it was predicted with (which
DelayEstimator remembers per target), and these are its samples. Feedback predicted too far ahead is never
used and reports nothing, so when a sensor's samples run out the estimate falls back to the backend's own
latency measured by the clock (frame-set capture to now), a lower bound from which the ages pull it up again.

Velocities, the extrapolation and the reprojection (sigma points, distorted projection by
``camera_kernels.to_pixels``, moments, visibility, boxes) are compiled kernels. Measured with `edgepose bench
backend` (CPU ms of the prediction stage: tracks' prediction, delays, reprojection into every camera; numpy ->
kernels, runs alternating, load 3-4.5): 4 cameras / 1 person 0.89 -> 0.13, 16 / 6 2.80 -> 0.50, 64 / 12
19.5 -> 2.8.
"""
import statistics
from collections import deque
from typing import Deque, Dict, List, NamedTuple, Optional, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from edgepose.proto.wire import Persons2D

from . import unscented
from .camera_kernels import to_pixels
from .covariances import floor_matrix, unpack3
from .jit import kernel
from .unscented import moments_into, sigma_points_into


class Prediction(NamedTuple):
    """Predicted persons: means (P, J, 3) m, packed covariances (P, J, 6) m^2, confidences (P, J)."""

    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray


def joint_velocities(times_ns: np.ndarray, joints: np.ndarray, conf: np.ndarray,
                     frames: int = 3) -> np.ndarray:
    """Per-joint velocities (P, J, 3) in m/s from histories, oldest first: times (P, H) ns, or (P, H, J) when
    each joint has its own history of the frames it was measured in, joints (P, H, J, 3), conf (P, H, J). The
    mean of the finite-difference velocities over the last `frames` intervals in which the joint was seen at
    both ends; zero where there is none (padding: conf 0)."""
    if frames < 1:
        raise ValueError(f"prediction.velocity_frames is {frames!r}: expected an integer >= 1")
    times = np.asarray(times_ns, dtype=np.int64)
    joints = np.ascontiguousarray(joints, dtype=np.float64)
    conf = np.ascontiguousarray(conf, dtype=np.float64)
    if times.ndim == 2 and joints.ndim == 4:
        times = np.broadcast_to(times[..., None], joints.shape[:3])
    if times.shape != joints.shape[:3] or joints.ndim != 4 or conf.shape != joints.shape[:3]:
        raise ValueError(f"histories: times {times.shape}, joints {joints.shape}, conf {conf.shape}; "
                         "expected (P, H) or (P, H, J), (P, H, J, 3), (P, H, J)")
    return _joint_velocities(np.ascontiguousarray(times), joints, conf, min(int(frames), times.shape[1] - 1))


@kernel
def _joint_velocities(times, joints, conf, span):
    """``joint_velocities`` over the last `span` intervals of per-joint histories (times (P, H, J))."""
    P, H, J = conf.shape
    velocity = np.zeros((P, J, 3))
    for p in range(P):
        for j in range(J):
            count = 0
            for h in range(H - span, H):
                dt = (times[p, h, j] - times[p, h - 1, j]) * 1e-9
                if conf[p, h, j] > 0 and conf[p, h - 1, j] > 0 and dt > 0:
                    for a in range(3):
                        velocity[p, j, a] += (joints[p, h, j, a] - joints[p, h - 1, j, a]) / dt
                    count += 1
            for a in range(3):
                velocity[p, j, a] /= max(count, 1)
    return velocity


def predict(joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, velocity: np.ndarray, horizon_s,
            noise_m: float = 0.12) -> Prediction:
    """Constant-velocity prediction `horizon_s` ahead (scalar or (P,)) of joints (P, J, 3) with packed
    covariances (P, J, 6); the covariance grows by noise_m^2 on each axis. Absent joints stay absent."""
    joints = np.ascontiguousarray(joints, dtype=np.float64)
    horizon = np.ascontiguousarray(np.broadcast_to(np.asarray(horizon_s, dtype=np.float64), joints.shape[:1]))
    cov, conf, velocity = (np.ascontiguousarray(a, dtype=np.float64) for a in (cov, conf, velocity))
    if joints.ndim != 3 or cov.shape != joints.shape[:2] + (6,) or conf.shape != joints.shape[:2] \
            or velocity.shape != joints.shape:
        raise ValueError(f"prediction inputs: joints {joints.shape}, cov {cov.shape}, conf {conf.shape}, "
                         f"velocity {velocity.shape}; expected (P, J, 3), (P, J, 6), (P, J), (P, J, 3)")
    return Prediction(*_predict(joints, cov, conf, velocity, horizon, float(noise_m) ** 2))


@kernel
def _predict(joints, cov, conf, velocity, horizon, variance):
    """``predict`` joint by joint."""
    P, J = conf.shape
    mean, grown, out_conf = np.zeros((P, J, 3)), np.zeros((P, J, 6)), np.zeros((P, J))
    for p in range(P):
        for j in range(J):
            if conf[p, j] > 0:
                mean[p, j] = joints[p, j] + velocity[p, j] * horizon[p]
                grown[p, j] = cov[p, j]
                grown[p, j, 0] += variance
                grown[p, j, 3] += variance
                grown[p, j, 5] += variance
                out_conf[p, j] = conf[p, j]
    return mean, grown, out_conf


@kernel
def extrapolate(times, joints, conf, cov, time_ns, reference_ns, frames, variance, growth_sigma, max_unseen_ns):
    """Constant-velocity prediction to time_ns of per-joint histories of measured frames (times (T, H, J),
    joints (T, H, J, 3), conf (T, H, J), the latest measured packed covariances (T, J, 6)), in one compiled
    call and without the checks: for the tracker, which stacks its tracks' histories itself and predicts
    them several times per frame set. Each joint goes on from its last measurement with the velocity of its
    measured frames; its covariance grows by `variance` (noise_m^2) plus (growth_sigma[j] x ahead)^2 per
    axis, ahead = time_ns - its last measurement (at least unseen: feedback for a target after the frame set
    is that much less certain), unseen = reference_ns (the current frame set) - its last measurement; its
    confidence fades linearly to 0 at max_unseen_ns unseen (absent from then on). Returns means (T, J, 3) (of every joint
    ever measured, which the matching uses), covariances (T, J, 6) and confidences (T, J)."""
    T, H, J = conf.shape
    last = H - 1
    velocity = _joint_velocities(times, joints, conf, min(frames, last))
    mean, grown, out_conf = np.zeros((T, J, 3)), np.zeros((T, J, 6)), np.zeros((T, J))
    for p in range(T):
        for j in range(J):
            if not conf[p, last, j] > 0:
                continue
            measured_ns = times[p, last, j]
            horizon = (time_ns - measured_ns) * 1e-9
            for a in range(3):
                mean[p, j, a] = joints[p, last, j, a] + velocity[p, j, a] * horizon
            unseen_ns = max(reference_ns - measured_ns, 0)
            if unseen_ns >= max_unseen_ns:
                continue
            spread = growth_sigma[j] * max(time_ns - measured_ns, unseen_ns) * 1e-9
            grown[p, j] = cov[p, j]
            grown[p, j, 0] += variance + spread * spread
            grown[p, j, 3] += variance + spread * spread
            grown[p, j, 5] += variance + spread * spread
            out_conf[p, j] = conf[p, last, j] * (1.0 - unseen_ns / max_unseen_ns)
    return mean, grown, out_conf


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
        self._newest_sent: Dict[str, int] = {}                     # per sensor: the latest target_ns ever sent
        self._latency_median: Tuple[Optional[int], Optional[int]] = (None, None)   # (now_ns, its median)

    def observe_feedback_age(self, sensor_id: str, capture_ns: int, age_ns: Optional[int], now_ns: int) -> None:
        """A Frame2D's capture_ns and feedback_age_ns (None: no feedback used, nothing learnt). The feedback
        it used was the one for target capture_ns - age_ns; ages out of range (< 0 or above max_delay_s)
        and feedback this estimator did not plan are ignored."""
        if age_ns is None or not 0 <= age_ns <= self.max_ns:
            return
        target = capture_ns - age_ns
        if target - self._newest_sent.get(sensor_id, target) >= AGE_RESOLUTION_NS:
            return   # after every target sent (a replay's frames claim feedback for their own capture): none used
        used = next((delay for sent_target, delay in reversed(self._sent.get(sensor_id, ()))
                     if abs(target - sent_target) < AGE_RESOLUTION_NS), None)   # the latest: found first
        if used is not None:
            sample = min(age_ns + used, self.max_ns)
            self._ages.setdefault(sensor_id, deque(maxlen=self.window)).append((now_ns, sample))

    def observe_latency(self, capture_ns: int, now_ns: int) -> None:
        """The backend's own latency: a frame set captured at capture_ns is being processed at now_ns."""
        latency = now_ns - capture_ns
        if 0 <= latency <= self.max_ns:
            self._latency.append((now_ns, latency))
            self._latency_median = (None, None)

    def _recent_median(self, samples: Deque[Tuple[int, int]], now_ns: int) -> Optional[int]:
        values = [value for stamp, value in samples if now_ns - stamp <= self.max_sample_age_ns]
        return int(statistics.median(values)) if values else None   # a few dozen ints: far cheaper than numpy

    def plan(self, sensor_id: str, capture_ns: int, now_ns: int) -> Tuple[int, int]:
        """(target_ns, delay_ns) of the next feedback to `sensor_id` for a frame set captured at capture_ns;
        remembered, so that the age a sensor reports for it becomes a sample."""
        delay = self._recent_median(self._ages.get(sensor_id, ()), now_ns)
        if delay is None:   # the fallback is the same for every sensor without samples: computed once per now_ns
            if self._latency_median[0] != now_ns:
                self._latency_median = (now_ns, self._recent_median(self._latency, now_ns))
            delay = self._latency_median[1]
        if delay is None:
            delay = self.default_ns
        self._sent.setdefault(sensor_id, deque(maxlen=4 * self.window)).append((capture_ns + delay, delay))
        self._newest_sent[sensor_id] = max(self._newest_sent.get(sensor_id, capture_ns + delay), capture_ns + delay)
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
    if joints.ndim not in (3, 4) or joints.shape[-1] != 3:
        raise ValueError(f"predicted joints have shape {joints.shape}: expected (P, J, 3) or (C, P, J, 3)")
    count = joints.shape[-3]
    if count == 0:
        return [Persons2D.empty(joints.shape[-2]) for _ in rig]
    lead = joints.shape[:-1]
    shape = (1,) * (4 - joints.ndim) + lead               # (1 or C, P, J)
    cov, conf = np.asarray(cov, dtype=np.float64), np.asarray(conf, dtype=np.float64)
    if cov.shape != lead + (6,) or conf.shape != lead:
        cov, conf = np.broadcast_to(cov, lead + (6,)), np.broadcast_to(conf, lead)
    mean, packed, out_conf, boxes, scores, keep = _reproject(
        np.ascontiguousarray(joints).reshape(shape + (3,)), np.ascontiguousarray(cov).reshape(shape + (6,)),
        np.ascontiguousarray(conf).reshape(shape), rig.R, rig.t, rig.K, rig.dist, rig.sizes, float(kappa),
        unscented.weights(3, kappa), float(min_sigma_m) ** 2, float(margin))
    ids = np.asarray(ids, dtype=np.int64)
    views = []
    for c, everyone in enumerate(keep.all(axis=1).tolist()):
        k = slice(None) if everyone else keep[c]          # all persons in view: views, not copies
        views.append(Persons2D(boxes[c, k], scores[c, k], ids[k], mean[c, k], out_conf[c, k], packed[c, k]))
    return views


@kernel
def _reproject(joints, cov, conf, R, t, K, dist, sizes, kappa, weights, min_var, margin):
    """``reproject``'s arrays: per camera (C, P, J) the visible joints' pixel means (.., 2), packed
    covariances (.., 3) and confidences, per person (C, P) the boxes (.., 4), scores and whether it is in
    view. joints (Q, P, J, 3) with Q = 1 (one horizon) or C; the sigma points are made once per joint."""
    Q, P, J = conf.shape
    C, S = len(R), len(weights)
    points = np.zeros((Q, P, J, S, 3))
    full, floored = np.empty((3, 3)), np.empty((3, 3))
    for q in range(Q):
        for p in range(P):
            for j in range(J):
                if conf[q, p, j] > 0:
                    unpack3(cov[q, p, j], full)
                    floor_matrix(full, min_var, floored)
                    sigma_points_into(joints[q, p, j], floored, kappa, points[q, p, j])
    mean, packed = np.zeros((C, P, J, 2)), np.zeros((C, P, J, 3))
    out_conf, boxes = np.zeros((C, P, J)), np.zeros((C, P, 4))
    scores, keep = np.zeros((C, P)), np.zeros((C, P), dtype=np.bool_)
    pixels, cov2 = np.empty((S, 2)), np.empty((2, 2))
    for c in range(C):
        q = c if Q > 1 else 0
        width, height = sizes[c, 0], sizes[c, 1]
        Kc, distc, Rc, tc = K[c], dist[c], R[c], t[c]
        for p in range(P):
            lower_u, lower_v, upper_u, upper_v = np.inf, np.inf, -np.inf, -np.inf
            total, seen = 0.0, 0
            for j in range(J):
                if not conf[q, p, j] > 0:
                    continue
                sigma = points[q, p, j]
                front, near = True, True
                for s in range(S):
                    x, y, z = sigma[s, 0], sigma[s, 1], sigma[s, 2]
                    depth = Rc[2, 0] * x + Rc[2, 1] * y + Rc[2, 2] * z + tc[2]
                    if not depth > 0:
                        front = False
                        break
                    u = (Rc[0, 0] * x + Rc[0, 1] * y + Rc[0, 2] * z + tc[0]) / depth
                    v = (Rc[1, 0] * x + Rc[1, 1] * y + Rc[1, 2] * z + tc[1]) / depth
                    if s == 0:   # the undistorted (pinhole) projection of the mean
                        pu, pv = u * Kc[0, 0] + Kc[0, 2], v * Kc[1, 1] + Kc[1, 2]
                        near = (-margin * width <= pu <= (1.0 + margin) * width
                                and -margin * height <= pv <= (1.0 + margin) * height)
                    pixels[s, 0], pixels[s, 1] = to_pixels(u, v, Kc, distc)
                if not (front and near):
                    continue
                m = mean[c, p, j]
                moments_into(pixels, weights, m, cov2)
                if not (-0.5 <= m[0] < width - 0.5 and -0.5 <= m[1] < height - 0.5
                        and np.isfinite(cov2[0, 0]) and np.isfinite(cov2[0, 1]) and np.isfinite(cov2[1, 1])):
                    m[0] = m[1] = 0.0
                    continue
                packed[c, p, j, 0], packed[c, p, j, 1], packed[c, p, j, 2] = cov2[0, 0], cov2[0, 1], cov2[1, 1]
                out_conf[c, p, j] = conf[q, p, j]
                total += conf[q, p, j]
                seen += 1
                lower_u, lower_v = min(lower_u, m[0]), min(lower_v, m[1])
                upper_u, upper_v = max(upper_u, m[0]), max(upper_v, m[1])
            if seen:
                keep[c, p] = True
                scores[c, p] = total / seen
                boxes[c, p, 0], boxes[c, p, 1], boxes[c, p, 2], boxes[c, p, 3] = lower_u, lower_v, upper_u, upper_v
    return mean, packed, out_conf, boxes, scores, keep
