"""Fit the constants of the 2D noise model (``noise_model.NoiseModel``) from the multi-view consistency of a
recording, for `edgepose fit-noise`.

1. Per frame, the baseline's greedy association groups the detections into persons, and the baseline's
   depth-weighted DLT with the worst view dropped (``baseline.depth_weighted_dlt``) gives each joint seen in
   three or more views a 3D point and the views it keeps.
2. Around that point the projection is linear: the views' pixel residuals r0 = J dX + e, e ~ N(0, sigma_i^2 I)
   with sigma_i the model's for the view's confidence and person size. The constants maximise the restricted
   (REML) likelihood of the residuals, which integrates the unknown 3D point out: per joint
   log|S| + log|J^T S^-1 J| + r^T S^-1 r with r the residuals after the weighted least-squares step. Unlike
   the plain likelihood with the point fitted, it is unbiased (the fitted point absorbs 3 of the 2n degrees
   of freedom, and the plain one underestimates sigma by that share).
3. Robustness: views whose normalised residual exceeds the chi-square(2) quantile `outlier_quantile` are
   left out and the fit repeated (`rounds` times); the share left out (here or by the DLT) is reported.
4. Per camera, the mean residual is reported: a constant offset of a camera is a calibration (or sync)
   error, not detector noise. With `camera_bias` it is estimated in the same rounds and subtracted before the
   fit, so the constants describe the detector alone.

The report has the fitted constants, the residual figures binned by confidence and by person size (empirical
sigma sqrt(sum |r|^2 / sum 2 (1 - leverage)) beside the model's), and the YAML snippet for the config.
"""
from typing import Dict, List, NamedTuple, Optional, Sequence

import numpy as np
from edgepose.proto.camera import Camera, CameraRig
from edgepose.proto.joints import NUM_JOINTS
from scipy.optimize import minimize
from scipy.stats import chi2

from .baseline import BaselineParams, depth_weighted_dlt, group_frame
from .detections import Recording
from .noise_model import NoiseModel


class NoiseFitError(ValueError):
    """The recording cannot constrain the noise model; the message says why and what to pass instead."""


class Residuals(NamedTuple):
    """Linearised observations of K joints over C cameras: residuals r0 (K, C, 2) px at the initial point,
    projection Jacobians (K, C, 2, 3) px/m, confidences and person sizes (K, C), the views used (K, C), the
    views seen before the DLT dropped outliers (K, C), and each joint's COCO-17 index (K,)."""

    r0: np.ndarray
    jacobian: np.ndarray
    conf: np.ndarray
    size_px: np.ndarray
    used: np.ndarray
    seen: np.ndarray
    joint: np.ndarray


def collect_residuals(cameras: Sequence[Camera], recording: Recording, params: BaselineParams = BaselineParams(),
                      min_views: int = 3, step_m: float = 1e-4) -> Residuals:
    """Steps 1 and 2 of the module docstring over every frame of `recording`."""
    rig = CameraRig(cameras)
    C = len(rig)
    essential = rig.essential_matrices()
    parts: List[tuple] = []
    for frame in recording.frames:
        groups = group_frame(rig, frame, params, essential)
        H = len(groups.size_px)
        if not H:
            continue
        joints = groups.joints.reshape(H * NUM_JOINTS, C, 2)
        conf = groups.conf.reshape(H * NUM_JOINTS, C)
        size = np.repeat(groups.size_px, NUM_JOINTS, axis=0)
        tri = depth_weighted_dlt(rig, joints, conf, size, min_conf=params.min_conf,
                                 outlier_fraction=params.outlier_fraction)
        keep = tri.used.sum(axis=1) >= min_views
        if keep.any():
            index = np.tile(np.arange(NUM_JOINTS), H)[keep]
            seen = (conf > params.min_conf) & np.isfinite(joints).all(axis=-1)
            parts.append((joints[keep], conf[keep], size[keep], tri.points[keep], tri.used[keep], seen[keep], index))
    if not parts:
        raise NoiseFitError(f"no joint is seen in {min_views} or more consistent views: the fit needs a recording "
                            f"of a person seen by {min_views}+ cameras at once (are the calibration and the "
                            "detections of the same recording?)")
    joints, conf, size, points, used, seen, index = (np.concatenate(a) for a in zip(*parts))
    projected = rig.project(points)
    steps = np.eye(3) * step_m
    jacobian = np.stack([(rig.project(points + d) - projected) / step_m for d in steps], axis=-1)
    return Residuals(np.where(used[..., None], joints - projected, 0.0), jacobian, conf, size, used, seen, index)


def _step(res: Residuals, sigma: np.ndarray, used: np.ndarray):
    """The weighted least-squares step of every joint: residuals after it (K, C, 2), leverages (K, C) and
    log|J^T S^-1 J| (K,), for sigmas (K, C)."""
    w = np.where(used, 1.0 / sigma ** 2, 0.0)
    K, C = w.shape
    jac = res.jacobian.reshape(K, 2 * C, 3)
    weighted = jac * np.repeat(w, 2, axis=1)[..., None]
    normal = weighted.transpose(0, 2, 1) @ jac
    normal += (~used.any(axis=1))[:, None, None] * np.eye(3)     # joints left out entirely: no share
    rhs = weighted.transpose(0, 2, 1) @ res.r0.reshape(K, 2 * C, 1)
    inverse = np.linalg.inv(normal)
    r = res.r0 - (jac @ (inverse @ rhs)).reshape(K, C, 2)
    leverage = 0.5 * w * ((jac @ inverse) * jac).sum(-1).reshape(K, C, 2).sum(-1)
    return np.where(used[..., None], r, 0.0), leverage, np.linalg.slogdet(normal)[1]


def restricted_nll(model: NoiseModel, res: Residuals, used: np.ndarray) -> float:
    """The negative restricted log-likelihood (step 2 of the module docstring), without constants."""
    sigma = model.sigma_px(res.conf, res.size_px)
    r, _, logdet = _step(res, sigma, used)
    return 0.5 * float(np.sum(np.where(used, 2.0 * np.log(sigma ** 2) + (r ** 2).sum(-1) / sigma ** 2, 0.0))
                       + logdet.sum())


def _fit(res: Residuals, used: np.ndarray, start: NoiseModel, fit_floor: bool) -> NoiseModel:
    """Maximum restricted likelihood over log constants (Nelder-Mead: the floor makes the cost non-smooth)."""
    def model_of(x):
        return NoiseModel(float(np.exp(x[0])), float(np.exp(x[1])), float(np.exp(x[2])) if fit_floor
                          else start.floor_px)
    x0 = np.log([max(start.size_fraction, 1e-5), max(start.conf_slope, 1e-5), start.floor_px])[: 3 if fit_floor else 2]
    best = minimize(lambda x: restricted_nll(model_of(x), res, used), x0, method="Nelder-Mead",
                    options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 2000})
    return model_of(best.x)


def _bins(res: Residuals, used: np.ndarray, model: NoiseModel, key: np.ndarray, edges: Sequence[float],
          name: str) -> List[Dict[str, object]]:
    """Empirical sigma beside the model's per bin of `key` (K, C)."""
    sigma = model.sigma_px(res.conf, res.size_px)
    r, leverage, _ = _step(res, sigma, used)
    squared = (r ** 2).sum(-1)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = used & (key >= lo) & (key < hi)
        if not inside.any():
            continue
        rows.append({name: [float(lo), float(hi)], "views": int(inside.sum()),
                     "sigma_px": float(np.sqrt(squared[inside].sum() / (2.0 * (1.0 - leverage[inside])).sum())),
                     "model_sigma_px": float(np.sqrt(np.mean(sigma[inside] ** 2))),
                     "rms_residual_px": float(np.sqrt(np.mean(squared[inside])))})
    return rows


def _per_camera(names: Sequence[str], r: np.ndarray, used: np.ndarray) -> List[Dict[str, object]]:
    """Views, mean residual (x, y) and RMS residual length per camera."""
    rows = []
    for c, name in enumerate(names):
        seen = used[:, c]
        if seen.any():
            rows.append({"camera": name, "views": int(seen.sum()), "mean_residual_px": r[seen, c].mean(0).tolist(),
                         "rms_residual_px": float(np.sqrt(np.mean((r[seen, c] ** 2).sum(-1))))})
    return rows


def fit_noise(cameras: Sequence[Camera], recording: Recording, start: NoiseModel, *,
              params: BaselineParams = BaselineParams(), camera_bias: bool = False, outlier_quantile: float = 0.999,
              rounds: int = 6, min_floor_share: float = 0.01) -> Dict[str, object]:
    """The fitted model and its figures (see the module docstring), as a JSON-ready dict. The floor is fitted
    only when at least `min_floor_share` of the views lie under it; else the data cannot tell it and
    `start.floor_px` is kept."""
    res = collect_residuals(cameras, recording, params)
    measured = res.r0
    bias = np.zeros((len(cameras), 2))
    used = res.used.copy()
    cut = chi2.ppf(outlier_quantile, 2)
    model = start
    for _ in range(rounds):
        model = _fit(res, used, model, fit_floor=True)
        floored = model.floor_px >= res.size_px * (model.size_fraction + model.conf_slope * (1.0 - res.conf))
        floor_fitted = bool(floored[used].mean() >= min_floor_share)
        if not floor_fitted:
            model = _fit(res, used, model._replace(floor_px=start.floor_px), fit_floor=False)
        sigma = model.sigma_px(res.conf, res.size_px)
        r, leverage, _ = _step(res, sigma, used)
        z2 = (r ** 2).sum(-1) / (sigma ** 2 * np.maximum(1.0 - leverage, 1e-3))
        inlier = res.used & (z2 <= cut)
        inlier &= inlier.sum(axis=1, keepdims=True) >= 3
        shift = np.array([r[used[:, c], c].mean(0) if camera_bias and used[:, c].any() else np.zeros(2)
                          for c in range(len(cameras))])
        if (inlier == used).all() and np.abs(shift).max() < 0.01 * model.floor_px:
            break
        used = inlier
        bias += shift
        res = res._replace(r0=np.where(res.used[..., None], measured - bias, 0.0))
    r, _, _ = _step(res, model.sigma_px(res.conf, res.size_px), used)
    size_edges = np.unique(np.quantile(res.size_px[used], [0.0, 0.25, 0.5, 0.75, 1.0]))
    size_edges[-1] += 1e-6
    return {
        "noise_model": model._asdict(), "floor_fitted": floor_fitted,
        "joints": int((used.sum(axis=1) >= 3).sum()), "views": int(used.sum()),
        "outlier_share": float(1.0 - used.sum() / res.seen.sum()),
        "rms_residual_px": float(np.sqrt(np.mean((r ** 2).sum(-1)[used]))),
        "median_person_size_px": float(np.median(res.size_px[used])),
        "camera_bias_removed": camera_bias, "camera_bias_px": dict(zip([c.name for c in cameras], bias.tolist())),
        "by_camera": _per_camera([c.name for c in cameras], r, used),
        "by_confidence": _bins(res, used, model, res.conf, [0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0 + 1e-9],
                               "confidence"),
        "by_size": _bins(res, used, model, res.size_px, size_edges.tolist(), "size_px"),
    }


def yaml_snippet(model: Dict[str, float], source: Optional[str] = None) -> str:
    """The `noise_model:` section of a backend config with the fitted constants."""
    lines = [f"# fitted by edgepose fit-noise{' on ' + source if source else ''}", "noise_model:"]
    lines += [f"  {key}: {value:.6g}" for key, value in model.items()]
    return "\n".join(lines) + "\n"
