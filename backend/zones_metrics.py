"""Hand-over figures of a zoned run against the simulator's ground truth: duplicate persons (one true person
published twice at one time), identity changes and border crossings.

- A published person *is* the true person nearest to it (mean joint distance within `match_m`); a true person
  that two or more published persons are at the same time is duplicated (one duplicate per extra).
- Identity changes: CLEAR MOT's identity switches (``metrics.identity_switches``: a true person matched to
  another id than the one it was last matched to), on the one-to-one matching of ``metrics.match_persons``;
  those within `window_s` of one of the person's border crossings are the crossings' identity changes.
- A true person's zone is the zone whose own cameras see its hip centre in the most views (in the image, in
  front); a border crossing is a change of that zone that then holds for `dwell_s` (walking along a border
  is not a crossing per step).
"""
from typing import Dict, List, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from edgepose.proto.joints import JOINT_INDEX

from .evaluate import FramePoses
from .metrics import match_persons
from .zones import Zone


def zone_of_points(rig: CameraRig, zones: Sequence[Zone], points: np.ndarray) -> np.ndarray:
    """Zone index (...) of world points (..., 3): most views among each zone's own cameras; -1 if none sees it."""
    in_camera = rig.world_to_camera(points)                                   # (..., C, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        seen = rig.in_image(rig.project(points)) & (in_camera[..., 2] > 0)    # (..., C)
    views = np.stack([seen[..., list(zone.core)].sum(axis=-1) for zone in zones], axis=-1)
    return np.where(views.max(axis=-1) > 0, np.argmax(views, axis=-1), -1)


def border_crossings(zone_labels: np.ndarray, dwell: int) -> List[Tuple[int, int]]:
    """(frame, person) of each crossing in labels (T, P): a zone change that holds for `dwell` frames."""
    crossings = []
    for person in range(zone_labels.shape[1]):
        labels = zone_labels[:, person]
        current = labels[0]
        for t in range(1, len(labels)):
            ahead = labels[t:t + dwell]
            if labels[t] != current and labels[t] >= 0 and len(ahead) == dwell and np.all(ahead == labels[t]):
                if current >= 0:
                    crossings.append((t, person))
                current = labels[t]
    return crossings


def _mean_distance(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(M, G) mean joint distance over joints present in both (NaN-free: inf where none is)."""
    d = np.linalg.norm(pred[:, None] - gt[None], axis=-1)                    # (M, G, J), NaN where absent
    count = np.sum(np.isfinite(d), axis=-1)
    total = np.nansum(d, axis=-1)
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def handover_report(frames: Dict[int, FramePoses], gt: np.ndarray, crossings: Sequence[Tuple[int, int]], *,
                    fps: float, match_m: float = 0.5, window_s: float = 2.0) -> Dict[str, object]:
    """Duplicates, identity changes (all and at crossings) and recall of `frames` against gt (T, P, J, 3)."""
    duplicates, duplicate_frames, matched, truth = 0, 0, 0, 0
    last: Dict[int, int] = {}
    changes: List[Tuple[int, int]] = []
    for f in sorted(k for k in frames if 0 <= k < len(gt)):
        poses = frames[f]
        truth += gt.shape[1]
        if not len(poses.ids):
            continue
        nearest = _mean_distance(poses.joints, gt[f])
        owner = np.where(nearest.min(axis=1) <= match_m, np.argmin(nearest, axis=1), -1)
        extra = np.bincount(owner[owner >= 0], minlength=gt.shape[1]) - 1
        duplicates += int(np.clip(extra, 0, None).sum())
        duplicate_frames += bool(np.any(extra > 0))
        for g, m in match_persons(poses.joints, gt[f], match_m):
            matched += 1
            pid = int(poses.ids[m])
            if g in last and last[g] != pid:
                changes.append((f, g))
            last[g] = pid
    window = int(round(window_s * fps))
    at_crossing = sum(any(p == g and abs(t - f) <= window for t, p in crossings) for f, g in changes)
    per_100 = 100.0 * at_crossing / len(crossings) if crossings else None
    return {"frames": len(frames), "crossings": len(crossings), "identity_changes": len(changes),
            "identity_changes_at_crossings": at_crossing, "changes_per_100_crossings": per_100,
            "duplicates": duplicates, "frames_with_duplicates": duplicate_frames,
            "recall": matched / truth if truth else None}


def hip_centres(gt: np.ndarray) -> np.ndarray:
    """(T, P, 3) hip centres (the midpoints of the hips) of ground truth joints (T, P, J, 3)."""
    return 0.5 * (gt[:, :, JOINT_INDEX["left_hip"]] + gt[:, :, JOINT_INDEX["right_hip"]])
