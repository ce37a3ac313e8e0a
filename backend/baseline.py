"""A plain per-frame baseline for `edgepose eval --baseline`: what every accuracy figure is shown beside.

Per frame, with no tracking and no skeleton model:
1. greedy epipolar association: every pair of detections in two views gets the mean symmetric epipolar
   distance of their joints confident in both (normalised coordinates) over the persons' mean size (also
   normalised), so the gate is a fraction of the body whether the person is near or far; pairs under the gate
   are merged cheapest first into groups of at most one detection per view, two groups when the mean cost of
   their cross pairs passes the gate;
2. per joint of a group of two or more views, a confidence-weighted DLT whose rows are divided by each view's
   depth (so each row is a pixel error, not an algebraic one that lets far views pull as hard as near ones),
   solved twice (the depths of the first solution weight the second); while the worst view's reprojection
   error exceeds `outlier_fraction` of the person's size and more than two views remain, it is dropped.
"""
from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Sequence

import numpy as np
from edgepose.proto.camera import Camera, CameraRig
from edgepose.proto.joints import NUM_JOINTS
from edgepose.proto.wire import Persons2D

from .association import gather
from .detections import Recording
from .noise_model import person_size_px


@dataclass(frozen=True)
class BaselineParams:
    """The baseline's constants: `min_conf` a joint needs to count, `gate` the largest mean epipolar distance
    over the person's size for two detections to be one person, `min_common` the fewest joints two detections
    must share to be compared, `outlier_fraction` the reprojection error (x person size) that drops a view."""

    min_conf: float = 0.3
    gate: float = 0.1
    min_common: int = 3
    outlier_fraction: float = 0.1


def weighted_dlt(projection: np.ndarray, xn: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Points (N, 3) minimising sum_c weight[n, c]^2 |row residuals|^2 of the DLT rows x P3 - P1, y P3 - P2
    of normalised coordinates xn (N, C, 2) and [R | t] matrices (C, 3, 4); NaN without two weighted views."""
    rows = np.concatenate([xn[..., :1] * projection[:, 2] - projection[:, 0],
                           xn[..., 1:] * projection[:, 2] - projection[:, 1]], axis=1)   # (N, 2C, 4)
    rows = rows * np.concatenate([weight, weight], axis=1)[..., None]
    normal = np.einsum("nra,nrb->nab", rows, rows)
    ok = (weight > 0).sum(axis=1) >= 2
    points = np.full((len(xn), 3), np.nan)
    if ok.any():
        A, b = normal[ok, :3, :3], -normal[ok, :3, 3]
        solvable = np.abs(np.linalg.det(A)) > 1e-12 * np.abs(A).max(axis=(1, 2)) ** 3
        good = np.flatnonzero(ok)[solvable]
        points[good] = np.linalg.solve(A[solvable], b[solvable][..., None])[..., 0]
    return points


class Triangulated(NamedTuple):
    points: np.ndarray   # (N, 3) metres, NaN where fewer than two views stay
    used: np.ndarray     # (N, C) bool, the views kept


def depth_weighted_dlt(rig: CameraRig, joints: np.ndarray, conf: np.ndarray, size_px: np.ndarray, *,
                       min_conf: float, outlier_fraction: float) -> Triangulated:
    """Points of N joints seen as distorted pixels (N, C, 2) with confidences (N, C) by the rig's C cameras,
    their persons' sizes (N, C) px, and the views kept (see the module docstring)."""
    projection = rig.normalised_projection_matrices
    xn = rig.undistort_points(np.nan_to_num(joints))
    focal = 0.5 * (rig.K[:, 0, 0] + rig.K[:, 1, 1])
    use = (conf > min_conf) & np.isfinite(joints).all(axis=-1)
    n = len(joints)
    while True:
        weight = np.where(use, conf, 0.0)
        points = weighted_dlt(projection, xn, weight)
        for _ in range(2):
            depth = rig.world_to_camera(np.nan_to_num(points))[..., 2]
            points = weighted_dlt(projection, xn, np.where(use & (depth > 0), conf * focal / np.maximum(depth, 1e-9),
                                                           0.0))
        error = np.linalg.norm(rig.project(np.nan_to_num(points)) - joints, axis=-1)
        error = np.where(use, error / np.maximum(size_px, 1.0), -np.inf)
        worst = np.argmax(error, axis=1)
        drop = (error[np.arange(n), worst] > outlier_fraction) & (use.sum(axis=1) > 2)
        if not drop.any():
            return Triangulated(points, use & np.isfinite(points).all(axis=1)[:, None])
        use[np.flatnonzero(drop), worst[drop]] = False


def _epipolar_costs(E: np.ndarray, xa: np.ndarray, xb: np.ndarray, ca: np.ndarray, cb: np.ndarray,
                    size_a: np.ndarray, size_b: np.ndarray, params: BaselineParams) -> np.ndarray:
    """Mean symmetric epipolar distance over the mean size of every detection pair (A, B) of two views:
    E (3, 3) with x_b^T E x_a = 0, homogeneous normalised joints xa (A, J, 3), xb (B, J, 3), confidences
    (A, J), (B, J) and sizes (A,), (B,) in normalised units; inf where fewer than `min_common` joints are
    confident in both."""
    line_b = np.einsum("ij,pkj->pki", E, xa)                 # (A, J, 3) in view b
    line_a = np.einsum("ji,pkj->pki", E, xb)                 # (B, J, 3) in view a
    algebraic = np.abs(np.einsum("bki,aki->abk", xb, line_b))
    distance = 0.5 * algebraic * (1.0 / np.maximum(np.linalg.norm(line_b[:, None, :, :2], axis=-1), 1e-12)
                                  + 1.0 / np.maximum(np.linalg.norm(line_a[None, :, :, :2], axis=-1), 1e-12))
    both = (ca[:, None] > params.min_conf) & (cb[None] > params.min_conf)
    mean = np.where(both, distance, 0.0).sum(axis=-1) / np.maximum(both.sum(axis=-1), 1)
    cost = mean / np.maximum(0.5 * (size_a[:, None] + size_b[None]), 1e-9)
    return np.where(both.sum(axis=-1) >= params.min_common, cost, np.inf)


def associate_greedy(rig: CameraRig, views: Sequence[int], persons: Sequence[Persons2D],
                     params: BaselineParams, essential: Optional[np.ndarray] = None) -> np.ndarray:
    """Groups (H, V) of detections, per group the person index in each view or -1, with two or more views.
    Two groups merge when they share no view and the mean cost of their cross pairs passes the gate.
    `essential` is ``rig.essential_matrices()`` (computed when not given)."""
    V = len(views)
    E = rig.essential_matrices() if essential is None else essential
    xn = [np.concatenate([rig[c].undistort_points(p.joints), np.ones(p.conf.shape + (1,))], axis=-1)
          for c, p in zip(views, persons)]
    sizes = [person_size_px(p.joints, p.conf > 0) / (0.5 * (rig.K[c, 0, 0] + rig.K[c, 1, 1]))
             for c, p in zip(views, persons)]
    costs = {}
    pairs = []
    for i in range(V):
        for j in range(i + 1, V):
            if len(persons[i].ids) and len(persons[j].ids):
                cost = _epipolar_costs(E[views[i], views[j]], xn[i], xn[j], persons[i].conf, persons[j].conf,
                                       sizes[i], sizes[j], params)
                costs[i, j] = cost
                pairs += [(cost[p, q], i, p, j, q) for p, q in zip(*np.nonzero(cost < params.gate))]
    group_of: Dict[tuple, int] = {}
    groups: List[Dict[int, int]] = []

    def compatible(g: Dict[int, int], h: Dict[int, int]) -> bool:
        if set(g) & set(h):
            return False
        cross = [costs[min(u, v), max(u, v)][(g[u], h[v]) if u < v else (h[v], g[u])] for u in g for v in h]
        finite = [c for c in cross if np.isfinite(c)]
        return bool(finite) and float(np.mean(finite)) < params.gate

    for _, i, p, j, q in sorted(pairs):
        gi, gj = group_of.get((i, p)), group_of.get((j, q))
        g = groups[gi] if gi is not None else {i: p}
        h = groups[gj] if gj is not None else {j: q}
        if gi is not None and gi == gj or not compatible(g, h):
            continue
        merged = {**g, **h}
        groups.append(merged)
        for view, person in merged.items():
            group_of[view, person] = len(groups) - 1
    final = {id(groups[k]): groups[k] for k in set(group_of.values())}
    out = np.full((len(final), V), -1, dtype=np.int64)
    for row, group in enumerate(sorted(final.values(), key=lambda g: sorted(g.items()))):
        for view, person in group.items():
            out[row, view] = person
    return out


class Groups(NamedTuple):
    """One frame's associated persons over the rig's C cameras: joints (H, 17, C, 2) distorted px, conf
    (H, 17, C) (0 where a camera does not see the person) and the person's size in each view (H, C) px."""

    joints: np.ndarray
    conf: np.ndarray
    size_px: np.ndarray


def group_frame(rig: CameraRig, detections: Dict[str, Persons2D], params: BaselineParams,
                essential: Optional[np.ndarray] = None) -> Groups:
    """The persons of one frame's detections (camera name -> Persons2D) by ``associate_greedy``."""
    names = [name for name in rig.names if name in detections]
    views = [rig.index(name) for name in names]
    persons = [detections[name] for name in names]
    groups = associate_greedy(rig, views, persons, params, essential)
    joints, conf, _ = gather(groups, views, [p._replace(cov=np.zeros(p.conf.shape + (3,))) for p in persons],
                             len(rig))
    sizes = np.zeros(groups.shape[:1] + (len(rig),))
    for v, (view, p) in enumerate(zip(views, persons)):
        seen = groups[:, v] >= 0
        sizes[seen, view] = person_size_px(p.joints, p.conf > 0)[groups[seen, v]]
    return Groups(joints.reshape(len(groups), NUM_JOINTS, len(rig), 2), conf.reshape(len(groups), NUM_JOINTS, -1),
                  sizes)


def baseline_frame(rig: CameraRig, detections: Dict[str, Persons2D], params: BaselineParams,
                   essential: Optional[np.ndarray] = None) -> np.ndarray:
    """3D persons (H, 17, 3) of one frame's detections (camera name -> Persons2D), NaN for missing joints;
    persons without a triangulated joint are left out."""
    groups = group_frame(rig, detections, params, essential)
    H, C = groups.size_px.shape
    if not H:
        return np.zeros((0, NUM_JOINTS, 3))
    points = depth_weighted_dlt(rig, groups.joints.reshape(H * NUM_JOINTS, C, 2),
                                groups.conf.reshape(H * NUM_JOINTS, C), np.repeat(groups.size_px, NUM_JOINTS, axis=0),
                                min_conf=params.min_conf,
                                outlier_fraction=params.outlier_fraction).points.reshape(H, NUM_JOINTS, 3)
    return points[np.isfinite(points).all(axis=-1).any(axis=-1)]


def baseline_poses(cameras: Sequence[Camera], recording: Recording,
                   params: BaselineParams = BaselineParams()) -> Dict[int, np.ndarray]:
    """The baseline's poses per frame index of the recording, as ``evaluate.read_poses_jsonl`` returns them."""
    rig = CameraRig(cameras)
    essential = rig.essential_matrices()
    return {k: baseline_frame(rig, frame, params, essential) for k, frame in enumerate(recording.frames)}
