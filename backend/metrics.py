"""Evaluation metrics of the paper (Sec. IV): JDR, MPJPE and reprojection error per joint class, and the
Campus/Shelf PCP protocol.

Arrays are COCO-17 unless a name says otherwise; missing values are NaN (a missing prediction) or masked by
a boolean `valid` array. Per-class summaries use ``edgepose.proto.joints.JOINT_CLASSES``; their "average" is
over all 17 joints, as the paper's "Avg" column is over all joints of its skeleton.

PCP follows the protocol of Belagiannis et al. as implemented by VoxelPose and mmpose (``evaluate`` of their
Shelf/Campus datasets): for each ground-truth actor present in a frame, take the prediction with the lowest
mean joint error over the 14 joints (predictions are not used up: two actors may match one prediction); a part
is correct when the mean of its two endpoint errors is at most `alpha` times the part's ground-truth length;
10 parts per actor and frame (9 limbs + the torso from mid-hip to bottom-head); a frame without predictions
scores all parts of every present actor wrong. Predictions in COCO-17 are mapped to the 14-joint layout with
``coco17_to_shelf14`` (VoxelPose's ``coco2shelf3D`` / ``coco2campus3D``).
"""
import warnings
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import Camera
from edgepose.proto.joints import JOINT_CLASSES, JOINT_INDEX, NUM_JOINTS
from scipy.optimize import linear_sum_assignment

# The 14-joint layout of Shelf and Campus (actorsGT.mat).
SHELF14 = ("right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle", "right_wrist",
           "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist", "bottom_head",
           "top_head")
_COCO_TO_SHELF = np.array([JOINT_INDEX[n] for n in SHELF14[:12]])

# The 10 PCP parts as (start, end) in SHELF14; the torso (last) starts at the mid-hip, index -1 here.
PCP_PARTS = ((0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11), (12, 13), (-1, 12))
PCP_GROUPS = {"head": (8,), "torso": (9,), "upper_arms": (5, 6), "lower_arms": (4, 7), "upper_legs": (1, 2),
              "lower_legs": (0, 3)}


def by_class(values: np.ndarray, valid: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Mean of per-joint values (..., 17) over the entries in `valid` for each joint class and "average"
    (all 17 joints); NaN where a class has no entries."""
    values = np.asarray(values, dtype=np.float64)
    mask = np.isfinite(values) if valid is None else np.asarray(valid, dtype=bool) & np.isfinite(values)
    flat, fmask = values.reshape(-1, NUM_JOINTS), mask.reshape(-1, NUM_JOINTS)

    def mean(columns) -> float:
        m = fmask[:, columns]
        return float(flat[:, columns][m].mean()) if m.any() else float("nan")

    out = {name: mean(list(joints)) for name, joints in JOINT_CLASSES.items()}
    out["average"] = mean(list(range(NUM_JOINTS)))
    return out


def head_size_px(joints_3d: np.ndarray, camera: Camera) -> np.ndarray:
    """Head size in pixels (...,) of ground-truth persons (..., 17, 3) in `camera`: the 3D length from the
    neck (mid-shoulder) to the nose, at the nose's depth, times the focal length."""
    joints_3d = np.asarray(joints_3d, dtype=np.float64)
    neck = joints_3d[..., [JOINT_INDEX["left_shoulder"], JOINT_INDEX["right_shoulder"]], :].mean(axis=-2)
    nose = joints_3d[..., JOINT_INDEX["nose"], :]
    depth = camera.world_to_camera(nose)[..., 2]
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    return f * np.linalg.norm(nose - neck, axis=-1) / np.maximum(depth, 1e-9)


def detected(pred: np.ndarray, gt: np.ndarray, head_size: np.ndarray, pred_valid: Optional[np.ndarray] = None,
             factor: float = 0.5) -> np.ndarray:
    """Per joint (..., 17): is the prediction (..., 17, 2) within `factor` x head size (...,) of the ground
    truth (the JDR criterion of Qiu et al.)? Invalid or NaN predictions are not detected."""
    distance = np.linalg.norm(np.asarray(pred, dtype=np.float64) - gt, axis=-1)
    hit = distance <= factor * np.asarray(head_size, dtype=np.float64)[..., None]
    return hit if pred_valid is None else hit & np.asarray(pred_valid, dtype=bool)


def jdr(pred: np.ndarray, gt: np.ndarray, head_size: np.ndarray, pred_valid: Optional[np.ndarray] = None,
        gt_valid: Optional[np.ndarray] = None, factor: float = 0.5) -> Dict[str, float]:
    """Joint detection rate per joint class and on average, over the ground-truth joints in `gt_valid`."""
    hits = detected(pred, gt, head_size, pred_valid, factor).astype(np.float64)
    return by_class(hits, np.ones(hits.shape, dtype=bool) if gt_valid is None else gt_valid)


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean error per joint (..., J) between (..., J, D) arrays; NaN where either is missing."""
    return np.linalg.norm(np.asarray(pred, dtype=np.float64) - np.asarray(gt, dtype=np.float64), axis=-1)


def mpjpe(pred: np.ndarray, gt: np.ndarray, gt_valid: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Mean per joint position error per joint class and on average, in the input's units, over joints
    present in both (missing predictions are NaN and are counted by ``missing_rate`` instead)."""
    return by_class(joint_errors(pred, gt), gt_valid)


def reprojection_errors(joints_2d: np.ndarray, joints_3d: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixel distance (..., 17) between 2D detections (..., 17, 2) and 3D joints (..., 17, 3) projected into
    `camera` (paper Table VI); NaN where either is missing or the 3D joint is behind the camera."""
    projected = camera.project(joints_3d)
    projected[~camera.in_front(joints_3d)] = np.nan
    return joint_errors(joints_2d, projected)


def match_persons(pred: np.ndarray, gt: np.ndarray, max_distance: float) -> List[Tuple[int, int]]:
    """One-to-one matching of predicted (M, J, D) to ground-truth persons (G, J, D) by Hungarian assignment on
    the mean joint distance over joints present in both; pairs farther than `max_distance` stay unmatched.
    Returns (gt index, prediction index) pairs."""
    if len(pred) == 0 or len(gt) == 0:
        return []
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pairs: no common joint
        cost = np.nanmean(joint_errors(pred[None], gt[:, None]), axis=-1)
    cost = np.where(np.isfinite(cost), cost, 1e9)
    rows, cols = linear_sum_assignment(cost)
    return [(int(g), int(m)) for g, m in zip(rows, cols) if cost[g, m] <= max_distance]


def coco17_to_shelf14(coco: np.ndarray, dataset: str = "shelf") -> np.ndarray:
    """COCO-17 joints (..., 17, 3) -> the 14-joint Shelf/Campus layout (..., 14, 3), as VoxelPose does.

    Both derive a head centre from the ears and a bottom head halfway between it and the mid-shoulder, and a
    top head mirrored about the head centre. "campus" uses these; "shelf" blends them (weight 0.25) with
    VoxelPose's nose-based estimate: from the mid-shoulder toward the nose by (0.75, 0.75, 1.5) per world axis
    for the top head (the z axis is up in Shelf's world frame) and halfway for the bottom head."""
    if dataset not in ("shelf", "campus"):
        raise ValueError(f"dataset must be 'shelf' or 'campus', got {dataset!r}")
    coco = np.asarray(coco, dtype=np.float64)
    out = np.empty(coco.shape[:-2] + (14, 3))
    out[..., :12, :] = coco[..., _COCO_TO_SHELF, :]
    mid_shoulder = coco[..., [5, 6], :].mean(axis=-2)
    head_centre = coco[..., [3, 4], :].mean(axis=-2)
    bottom = (mid_shoulder + head_centre) / 2.0
    top = 2.0 * head_centre - bottom
    if dataset == "shelf":
        nose = coco[..., 0, :]
        top = 0.75 * (mid_shoulder + (nose - mid_shoulder) * np.array([0.75, 0.75, 1.5])) + 0.25 * top
        bottom = 0.75 * (mid_shoulder + (nose - mid_shoulder) * 0.5) + 0.25 * bottom
    out[..., 12, :], out[..., 13, :] = bottom, top
    return out


class PcpResult(NamedTuple):
    """PCP per actor (A,), per part group per actor ({group: (A,)}), and the average over the chosen actors;
    `frames` counts, per actor, the frames in which it was present."""

    per_actor: np.ndarray
    per_group: Dict[str, np.ndarray]
    average: float
    frames: np.ndarray


def _part_points(joints: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Start and end points (..., 10, 3) of the PCP parts of 14-joint skeletons (..., 14, 3)."""
    mid_hip = joints[..., [2, 3], :].mean(axis=-2, keepdims=True)
    extended = np.concatenate([joints, mid_hip], axis=-2)  # index -1 = 14 = mid-hip
    starts = np.array([s if s >= 0 else 14 for s, _ in PCP_PARTS])
    ends = np.array([e for _, e in PCP_PARTS])
    return extended[..., starts, :], extended[..., ends, :]


def pcp(predictions: Sequence[np.ndarray], actors_gt: np.ndarray, alpha: float = 0.5,
        actors: Sequence[int] = (0, 1, 2)) -> PcpResult:
    """Percentage of correct parts of per-frame predictions (a list over frames of (M_f, 14, 3) arrays)
    against ground truth (A, F, 14, 3) with NaN for absent actors; the average is over `actors` (0-based)."""
    actors_gt = np.asarray(actors_gt, dtype=np.float64)
    A, F = actors_gt.shape[:2]
    if len(predictions) != F:
        raise ValueError(f"pcp: {len(predictions)} prediction frames for {F} ground-truth frames: pass one "
                         f"(possibly empty) array per ground-truth frame")
    correct = np.zeros((A, F, len(PCP_PARTS)), dtype=bool)
    present = np.isfinite(actors_gt).all(axis=(2, 3))  # (A, F)
    gt_start, gt_end = _part_points(actors_gt)
    gt_length = np.linalg.norm(gt_start - gt_end, axis=-1)
    for f, pred in enumerate(predictions):
        pred = np.asarray(pred, dtype=np.float64).reshape(-1, 14, 3)
        if len(pred) == 0 or not present[:, f].any():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # absent actors and all-NaN predictions
            error = np.nanmean(joint_errors(pred[None], actors_gt[:, f, None]), axis=-1)  # (A, M)
        best = pred[np.argmin(np.where(np.isfinite(error), error, np.inf), axis=1)]  # (A, 14, 3)
        start, end = _part_points(best)
        mean_error = 0.5 * (np.linalg.norm(start - gt_start[:, f], axis=-1)
                            + np.linalg.norm(end - gt_end[:, f], axis=-1))
        correct[:, f] = (mean_error <= alpha * gt_length[:, f]) & present[:, f, None]
    frames = present.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_part = correct.sum(axis=1) / frames[:, None]  # (A, 10)
    per_actor = per_part.mean(axis=1)
    groups = {name: per_part[:, list(parts)].mean(axis=1) for name, parts in PCP_GROUPS.items()}
    chosen = [a for a in actors if a < A]
    average = float(np.nanmean(per_actor[chosen])) if chosen else float("nan")
    return PcpResult(per_actor, groups, average, frames)


def identity_switches(assignments: Sequence[Dict[int, int]]) -> int:
    """Identity switches (CLEAR MOT's IDSW) over frames of {ground-truth person: matched predicted id}: the
    times a person is matched to an id other than the one it was last matched to (frames where it is
    unmatched neither count nor reset)."""
    last: Dict[int, int] = {}
    switches = 0
    for frame in assignments:
        for gt, pid in frame.items():
            switches += int(gt in last and last[gt] != pid)
            last[gt] = pid
    return switches


def nees(errors: np.ndarray, cov: np.ndarray) -> float:
    """Normalised estimation error squared per degree of freedom: the mean of e^T S^-1 e / 3 over errors
    (..., 3) with covariances (..., 3, 3) where both are finite and S is positive definite. 1 for honest
    covariances, above 1 for overconfident, below for pessimistic ones; NaN without entries."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 3)
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, 3, 3)
    ok = np.isfinite(errors).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
    ok[ok] = np.linalg.eigvalsh(cov[ok])[:, 0] > 0
    if not ok.any():
        return float("nan")
    e = errors[ok]
    return float(np.mean(np.einsum("na,na->n", e, np.linalg.solve(cov[ok], e[..., None])[..., 0])) / 3.0)
