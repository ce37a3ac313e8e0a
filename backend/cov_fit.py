"""Calibrate the sensor's published covariances (`heatmap.cov_scale`) from the multi-view residuals of a recording,
for `edgepose fit-cov`.

A sensor publishes each joint's covariance from the spread of its heatmap (paper eq. 2), times `cov_scale`: a
net's spread is set by its training targets as much as by its error, so the ratio of error^2 to spread^2 is a
property of the net, measured once per model. Here it is measured from the consistency of the views:

1. Per frame, the baseline's greedy association groups the sensors' persons, and its depth-weighted DLT gives
   each joint seen in 3+ views a 3D point (the linearisation point) and the views it keeps.
2. Leave one out: per kept view v, the other views' covariance-weighted least-squares step from that point
   gives the others' triangulation; v's residual e_v against its projection has covariance
   s (Sigma_v + J_v (J^T W J)_{-v}^-1 J_v^T), Sigma the published covariances and s the factor they are off
   by. So m_v = e_v^T (Sigma_v + J_v (J^T W J)_{-v}^-1 J_v^T)^-1 e_v is s times a chi-square(2) value.
3. s = mean(m) / 2 over the views kept (views beyond the chi-square(2) quantile `outlier_quantile` of the
   current s are left out, in `rounds`), and the robust s = median(m) / (2 ln 2) beside it; per joint the
   same. The fitted `cov_scale` is the sensors' scale times s.
4. A constant offset per camera is a calibration error, not the net's: with `camera_bias` the offsets that
   leave every camera's residuals against the others' points mean-free (`camera_offsets`) are found in the
   same rounds and taken out before the fit; the per-camera mean residual is reported either way.
"""
from typing import Dict, List, NamedTuple, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import Camera, CameraRig
from edgepose.proto.joints import COCO17, NUM_JOINTS
from scipy.stats import chi2

from .association import gather
from .baseline import BaselineParams, associate_greedy, depth_weighted_dlt
from .detections import Recording
from .noise_model import person_size_px

CHI2_2_MEDIAN = 2.0 * np.log(2.0)


class CovFitError(ValueError):
    """The recording cannot measure the covariance scale; the message says why and what to pass instead."""


class ViewResiduals(NamedTuple):
    """K joints over C cameras, linearised about their baseline points: residuals r0 (K, C, 2) px, projection
    Jacobians (K, C, 2, 3) px/m, the published covariances (K, C, 2, 2) px^2, the views kept (K, C) and each
    joint's COCO-17 index (K,)."""

    r0: np.ndarray
    jacobian: np.ndarray
    cov: np.ndarray
    used: np.ndarray
    joint: np.ndarray


def _matrices(cov: np.ndarray) -> np.ndarray:
    """(..., 3) xx, xy, yy -> (..., 2, 2)."""
    return np.stack([cov[..., :2], cov[..., 1:]], axis=-2)


def collect(cameras: Sequence[Camera], recording: Recording, params: BaselineParams = BaselineParams(),
            min_views: int = 3, step_m: float = 1e-4) -> ViewResiduals:
    """Step 1 of the module docstring over every frame of `recording` (the sensors' Persons2D with their
    covariances); joints whose published covariance is not positive definite are not used."""
    rig = CameraRig(cameras)
    C = len(rig)
    essential = rig.essential_matrices()
    parts: List[tuple] = []
    for frame in recording.frames:
        names = [name for name in rig.names if name in frame]
        views = [rig.index(name) for name in names]
        persons = [frame[name] for name in names]
        groups = associate_greedy(rig, views, persons, params, essential)
        H = len(groups)
        if not H:
            continue
        joints, conf, cov = gather(groups, views, persons, C)
        sizes = np.zeros((H, C))
        for v, (view, p) in enumerate(zip(views, persons)):
            seen = groups[:, v] >= 0
            sizes[seen, view] = person_size_px(p.joints, p.conf > 0)[groups[seen, v]]
        joints, conf = joints.reshape(H * NUM_JOINTS, C, 2), conf.reshape(H * NUM_JOINTS, C)
        cov = _matrices(cov.reshape(H * NUM_JOINTS, C, 3))
        tri = depth_weighted_dlt(rig, joints, conf, np.repeat(sizes, NUM_JOINTS, axis=0), min_conf=params.min_conf,
                                 outlier_fraction=params.outlier_fraction)
        used = tri.used & (np.linalg.det(cov) > 0) & (cov[..., 0, 0] > 0)
        keep = used.sum(axis=1) >= min_views
        if keep.any():
            parts.append((joints[keep], cov[keep], tri.points[keep], used[keep],
                          np.tile(np.arange(NUM_JOINTS), H)[keep]))
    if not parts:
        raise CovFitError(f"no joint is seen in {min_views} or more consistent views with a covariance: the fit "
                          f"needs a person seen by {min_views}+ sensors at once (are the calibration and the "
                          "videos of the same recording?)")
    joints, cov, points, used, index = (np.concatenate(a) for a in zip(*parts))
    projected = rig.project(points)
    jacobian = np.stack([(rig.project(points + d) - projected) / step_m for d in np.eye(3) * step_m], axis=-1)
    cov = np.where(used[..., None, None], cov, np.eye(2))
    return ViewResiduals(np.where(used[..., None], joints - projected, 0.0), jacobian, cov, used, index)


def leave_one_out(res: ViewResiduals, used: np.ndarray,
                  bias: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 2: each view's residual against the others' triangulation e (K, C, 2) px, m (K, C) (both NaN where a
    view is not used or fewer than two other views are) and the residual's covariance (K, C, 2, 2) in units of
    s; `bias` (C, 2) px is taken out of the residuals first."""
    r = np.where(used[..., None], res.r0 - bias, 0.0)
    weight = np.where(used[..., None, None], np.linalg.inv(res.cov), 0.0)
    jt_w = np.swapaxes(res.jacobian, -1, -2) @ weight                       # (K, C, 3, 2)
    info = jt_w @ res.jacobian                                              # (K, C, 3, 3)
    rhs = (jt_w @ r[..., None])[..., 0]                                     # (K, C, 3)
    others = used.sum(axis=1, keepdims=True) - used >= 2
    info_out = info.sum(axis=1, keepdims=True) - info
    info_out = np.where(others[..., None, None], info_out, np.eye(3))
    inverse = np.linalg.inv(info_out)
    step = (inverse @ (rhs.sum(axis=1, keepdims=True) - rhs)[..., None])[..., 0]
    error = r - (res.jacobian @ step[..., None])[..., 0]
    spread = res.cov + res.jacobian @ inverse @ np.swapaxes(res.jacobian, -1, -2)
    m = (error[..., None, :] @ np.linalg.solve(spread, error[..., None]))[..., 0, 0]
    valid = used & others
    return np.where(valid[..., None], error, np.nan), np.where(valid, m, np.nan), spread


def camera_offsets(res: ViewResiduals, kept: np.ndarray, ridge: float = 1e-3) -> np.ndarray:
    """Offsets (C, 2) px that minimise the sum of m over the `kept` views. The residuals are linear in the
    offsets (one evaluation per offset coordinate gives their effect), so it is one weighted least-squares
    solve; a small ridge (relative to the largest eigenvalue) leaves 0 what the views cannot tell apart from a
    move of the whole scene (a world translation shifts every camera's pixels almost uniformly)."""
    C = res.used.shape[1]
    base, _, spread = leave_one_out(res, res.used, np.zeros((C, 2)))
    effect = np.stack([base - leave_one_out(res, res.used, unit.reshape(C, 2))[0] for unit in np.eye(2 * C)], -1)
    weight = np.where(kept[..., None, None], np.linalg.inv(spread), 0.0)
    base, effect = np.nan_to_num(base), np.nan_to_num(effect)                 # (K, C, 2), (K, C, 2, 2C)
    weighted = weight @ effect
    normal = np.einsum("kcia,kcib->ab", effect, weighted)
    rhs = np.einsum("kcia,kci->a", weighted, base)
    normal += ridge * np.abs(normal).max() * np.eye(2 * C)
    return np.linalg.solve(normal, rhs).reshape(C, 2)


def _scale(m: np.ndarray) -> Dict[str, float]:
    values = m[np.isfinite(m)]
    if not values.size:
        return {"scale": float("nan"), "robust_scale": float("nan"), "views": 0}
    return {"scale": float(values.mean() / 2.0), "robust_scale": float(np.median(values) / CHI2_2_MEDIAN),
            "views": int(values.size)}


def fit_cov_scale(cameras: Sequence[Camera], recording: Recording, sensor_cov_scale: float, *,
                  camera_bias: bool = False, outlier_quantile: float = 0.999, rounds: int = 4,
                  params: BaselineParams = BaselineParams()) -> Dict[str, object]:
    """Steps 1 to 4 of the module docstring: the factor s the published covariances are off by, the
    `heatmap.cov_scale` it makes (`sensor_cov_scale` x s, robust and plain), per joint and per camera."""
    res = collect(cameras, recording, params)
    names = [c.name for c in cameras]
    bias = np.zeros((len(names), 2))
    error, m, _ = leave_one_out(res, res.used, bias)
    kept = np.isfinite(m)
    for _ in range(rounds):
        if camera_bias:
            bias = camera_offsets(res, kept)
        error, m, _ = leave_one_out(res, res.used, bias)
        kept = np.isfinite(m) & (m <= _scale(np.where(kept, m, np.nan))["scale"] * chi2.ppf(outlier_quantile, 2))
    valid = int(np.isfinite(m).sum())
    m = np.where(kept, m, np.nan)
    overall = _scale(m)
    mean_error = np.nanmean(np.where(kept[..., None], error, np.nan), axis=0)
    by_joint = {COCO17[j]: _scale(m[res.joint == j]) for j in range(NUM_JOINTS)}
    return {
        "joints": int(len(res.joint)), "views": overall["views"],
        "outlier_share": float(1.0 - overall["views"] / max(valid, 1)),
        "scale": overall["scale"], "robust_scale": overall["robust_scale"],
        "sensor_cov_scale": float(sensor_cov_scale),
        "cov_scale": float(sensor_cov_scale * overall["scale"]),
        "robust_cov_scale": float(sensor_cov_scale * overall["robust_scale"]),
        "by_joint": {name: dict(row, cov_scale=float(sensor_cov_scale * row["scale"])) for name, row in by_joint.items()},
        "by_camera": {name: dict(_scale(m[:, c]), mean_residual_px=np.nan_to_num(mean_error[c]).round(2).tolist())
                      for c, name in enumerate(names)},
        "camera_bias_removed": camera_bias,
        "camera_bias_px": {name: bias[c].round(2).tolist() for c, name in enumerate(names)},
    }


def format_fit(result: Dict[str, object]) -> str:
    """The fit as a few lines and the config snippet."""
    lines = [f"{result['views']} views of {result['joints']} joints seen in 3+ views "
             f"({100 * result['outlier_share']:.1f} % left out as outliers); camera offsets "
             f"{'removed' if result['camera_bias_removed'] else 'kept'}",
             f"published covariances are off by s = {result['scale']:.3g} (robust {result['robust_scale']:.3g}) "
             f"at cov_scale {result['sensor_cov_scale']:.3g}",
             "per joint cov_scale: " + ", ".join(f"{name} {row['cov_scale']:.3g}"
                                                for name, row in result["by_joint"].items())]
    for name, row in result["by_camera"].items():
        dx, dy = result["camera_bias_px"][name] if result["camera_bias_removed"] else row["mean_residual_px"]
        lines.append(f"camera {name}: {row['views']} views, s {row['scale']:.3g}, "
                     f"{'offset removed' if result['camera_bias_removed'] else 'mean residual'} ({dx:+.1f}, {dy:+.1f}) px")
    lines.append(f"heatmap:\n  cov_scale: {result['cov_scale']:.3g}")
    return "\n".join(lines)


def shifted_cameras(cameras: Sequence[Camera], offsets_px: Dict[str, Sequence[float]]) -> List[Camera]:
    """The cameras with each principal point moved by its camera's offset (`camera_bias_px`: where its views
    sit against the others' points), so that projections land where that camera sees the joints; cameras
    without an offset are unchanged."""
    moved = []
    for camera in cameras:
        K = camera.K.copy()
        K[:2, 2] += np.asarray(offsets_px.get(camera.name, (0.0, 0.0)), dtype=np.float64)
        moved.append(Camera(camera.name, camera.size, K, camera.dist, camera.R, camera.t))
    return moved
