"""Oracle floors: what estimators that know the simulator's truth reach on its detections.

The backend's accuracy goals are ratios to a plain baseline; whether a ratio is reachable at all depends on
the detections. These estimators get what no real one has, on the same detections ``simulate_detections``
writes (same seed, bit for bit):
- ground-truth association (each detection's scene person);
- the true pixel sigma of every joint (``ErrorTruth``): per joint, the weighted least-squares point
  (``backend.triangulation`` without robust loss or gates, the 2D covariances the true ones); optionally
  with the misplaced, occluder-pulled and swapped joints removed by the truth;
- each person's true bone lengths (``with_true_bones``): the points moved to the minimum of their
  Mahalanobis distance under those lengths (1 mm sigma);
- the best linear time-invariant filter of the past estimates (``best_causal_filter``), its weights fitted
  by least squares against the truth itself.
``tools/oracle-floor.py`` prints them per joint class beside the backend's own per-frame triangulation.
"""
from typing import NamedTuple, Sequence

import numpy as np
from edgepose.backend.triangulation import Refinement, triangulate
from edgepose.proto.camera import CameraRig
from edgepose.proto.joints import BONES, NUM_JOINTS, VIRTUAL_POINTS

from .detection_model import DetectionErrors, simulate_camera_with_truth
from .scene import Scene

_PACKED_TO_FULL = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
WLS = Refinement(robust_loss="none", gate=1e9, residual_scale=False, sigma_floor_px=1e-3)


class TruthViews(NamedTuple):
    """Every camera's detections of the scene's persons by ground-truth association, (T, P, 17, C) in scene
    person order: pixels uv (..., 2), confidence (0 = not reported), the true sigma per axis and whether the
    joint is an outlier (``ErrorTruth.outlier``)."""

    uv: np.ndarray
    conf: np.ndarray
    sigma_px: np.ndarray
    outlier: np.ndarray


def truth_views(cameras: Sequence, scene: Scene, errors: DetectionErrors = DetectionErrors(),
                seed: int = 0) -> TruthViews:
    """The detections ``simulate_detections(cameras, scene, errors, seed)`` makes, by their truth."""
    T, P = scene.joints.shape[:2]
    C = len(cameras)
    kp = np.zeros((T, P, NUM_JOINTS, C, 3))
    sigma = np.zeros((T, P, NUM_JOINTS, C))
    outlier = np.zeros((T, P, NUM_JOINTS, C), dtype=bool)
    for c, camera in enumerate(cameras):
        detections, truth = simulate_camera_with_truth(camera, scene, errors, seed, c)
        t, slot = np.nonzero(detections.reported & (detections.truth >= 0))
        kp[t, detections.truth[t, slot], :, c] = detections.keypoints[t, slot]
        sigma[..., c], outlier[..., c] = truth.sigma_px, truth.outlier
    return TruthViews(kp[..., :2], kp[..., 2], sigma, outlier)


def wls_points(cameras: Sequence, uv: np.ndarray, conf: np.ndarray, sigma_px: np.ndarray,
               refinement: Refinement = WLS, min_conf: float = 0.0, outlier_px: float = np.inf):
    """Points (T, P, 17, 3), packed covariances (..., 6) and valid (T, P, 17) of ``triangulate`` over
    (T, P, 17, C) views of confidence `conf` (those above `min_conf` count) with isotropic pixel sigmas; by
    default the plain weighted least squares (pass the backend's settings for its robust estimator)."""
    T, P, J, C = conf.shape
    var = np.maximum(np.asarray(sigma_px, dtype=np.float64), 1e-6) ** 2
    cov = np.stack([var, np.zeros_like(var), var], axis=-1)
    tri = triangulate(CameraRig(cameras), uv.reshape(T * P, J, C, 2), conf.reshape(T * P, J, C),
                      cov.reshape(T * P, J, C, 3), min_conf=min_conf, outlier_px=outlier_px, refinement=refinement)
    return tri.points.reshape(T, P, J, 3), tri.cov.reshape(T, P, J, 6), tri.valid.reshape(T, P, J)


def _bone_matrix() -> np.ndarray:
    """(B, 17): each bone vector (child - parent, virtual points as means) as a combination of the joints."""
    def point(index):
        row = np.zeros(NUM_JOINTS)
        np.add.at(row, list(VIRTUAL_POINTS.get(index, (index, index))), 0.5)
        return row
    return np.stack([point(b.child) - point(b.parent) for b in BONES])


def with_true_bones(points: np.ndarray, cov: np.ndarray, truth: np.ndarray, sigma_m: float = 1e-3,
                    iterations: int = 10) -> np.ndarray:
    """Points (T, P, 17, 3) with packed covariances (..., 6) moved by Gauss-Newton to the minimum of
    sum_j |x_j - point_j|^2_cov_j + sum_b ((|bone_b| - L_b) / sigma_m)^2, L the bone lengths of the true
    joints `truth` (T, P, 17, 3) (a person's bones do not change in the simulator)."""
    A = _bone_matrix()
    lengths = np.linalg.norm(np.einsum("bj,tpjk->tpbk", A, truth), axis=-1)
    info = np.linalg.inv(cov[..., _PACKED_TO_FULL])                       # (T, P, 17, 3, 3)
    n = 3 * NUM_JOINTS
    H0 = np.zeros(points.shape[:2] + (NUM_JOINTS, 3, NUM_JOINTS, 3))
    H0[..., np.arange(NUM_JOINTS), :, np.arange(NUM_JOINTS), :] = np.moveaxis(info, 2, 0)
    H0 = H0.reshape(points.shape[:2] + (n, n))
    x = points.copy()
    for _ in range(iterations):
        vec = np.einsum("bj,tpjk->tpbk", A, x)
        length = np.linalg.norm(vec, axis=-1)
        jac = np.einsum("tpbk,bj->tpbjk", vec / length[..., None], A).reshape(vec.shape[:3] + (n,)) / sigma_m
        residual = (length - lengths) / sigma_m
        g = np.einsum("tpjab,tpjb->tpja", info, x - points).reshape(x.shape[:2] + (n,))
        g += np.einsum("tpbi,tpb->tpi", jac, residual)
        H = H0 + np.einsum("tpbi,tpbj->tpij", jac, jac)
        x = x - np.linalg.solve(H, g[..., None])[..., 0].reshape(x.shape)
    return x


def best_causal_filter(estimates: np.ndarray, truth: np.ndarray, lags: int = 15) -> np.ndarray:
    """The estimates (T, ...) filtered by the best causal linear time-invariant filter of `lags` past frames,
    x_t + sum_k w_k (x_{t-k} - x_t) with w fitted by least squares against `truth` (the same shape) over all
    entries: an upper bound on what a temporal filter gains (it knows the truth and the motion).
    The first `lags` frames are NaN."""
    target = truth[lags:] - estimates[lags:]
    regressors = np.stack([estimates[lags - k:len(estimates) - k] - estimates[lags:] for k in range(1, lags + 1)],
                          axis=-1)
    ok = np.isfinite(regressors).all(axis=-1) & np.isfinite(target)
    weights = np.linalg.lstsq(regressors[ok], target[ok], rcond=None)[0]
    out = np.full(estimates.shape, np.nan)
    out[lags:] = estimates[lags:] + np.where(ok, regressors @ weights, np.nan)
    return out
