"""Per-person crops with local track ids, between detector runs followed by the persons' own keypoints.

Small functions do the work (ids by IoU matching, crops from keypoints, suppression); `CropTracker` only
holds the state: the current crops, the next free id and the time of the last detection.
A detector run is authoritative: its persons become the crops, and a crop that matches an earlier one by
IoU keeps that one's id. Between runs each crop is the previous frame's box of confident keypoints,
padded and enlarged like a detection; a person with fewer than `min_joints` confident joints is dropped
until a detection finds them again. With `rotate`, a crop is turned (`crops` module docstring): by the
detection's angle, then by the tracked skeleton's hips -> shoulders direction (`crops.crop_angle_from_joints`,
the last angle where that is undefined), its box taken along its own axes.
"""
from typing import NamedTuple, Optional, Tuple

import numpy as np

from .crops import crop_angle_from_joints, crop_boxes, keypoint_boxes, match_boxes, suppress


class Crops(NamedTuple):
    """N crops: local track ids (N,) int64, crop boxes (N, 4) x0, y0, x1, y1 in image px, scores (N,), and
    angles (N,) radians each box is turned by about its centre (`crops` module docstring)."""

    ids: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    angles: np.ndarray

    @classmethod
    def empty(cls) -> "Crops":
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), np.zeros(0), np.zeros(0))

    def take(self, index: np.ndarray) -> "Crops":
        return Crops(self.ids[index], self.boxes[index], self.scores[index], self.angles[index])


def assign_ids(previous: Crops, boxes: np.ndarray, next_id: int,
               min_iou: float = 0.3) -> Tuple[np.ndarray, int]:
    """Ids for new crop boxes: a previous crop's id where they match by IoU (Hungarian, >= `min_iou`), else
    fresh ids from `next_id`. Returns the ids and the next free id."""
    ids = np.full(len(boxes), -1, dtype=np.int64)
    new_index, old_index = match_boxes(boxes, previous.boxes, min_iou)
    ids[new_index] = previous.ids[old_index]
    fresh = ids < 0
    ids[fresh] = next_id + np.arange(int(fresh.sum()))
    return ids, next_id + int(fresh.sum())


def crops_from_keypoints(ids: np.ndarray, joints: np.ndarray, conf: np.ndarray, threshold: float = 0.3,
                         min_joints: int = 4, aspect: float = 0.75, scale: float = 1.25,
                         angles: Optional[np.ndarray] = None) -> Crops:
    """Crops around each person's joints with conf > `threshold`, scored by their mean confidence; persons
    with fewer than `min_joints` such joints, or whose joints have no extent, are left out. With `angles`
    (N,) the crops are turned by them and boxed along their own axes (None: not turned)."""
    turned = np.zeros(len(conf)) if angles is None else np.asarray(angles, dtype=np.float64)
    boxes = keypoint_boxes(joints, conf, threshold=threshold, angles=angles)
    confident = np.asarray(conf) > threshold
    count = confident.sum(axis=1)
    extent = np.nan_to_num(boxes[:, 2:] - boxes[:, :2]).max(axis=1)
    alive = (count >= max(min_joints, 1)) & (extent > 0)
    score = np.where(confident, conf, 0.0).sum(axis=1) / np.maximum(count, 1)
    return Crops(np.asarray(ids, dtype=np.int64)[alive], crop_boxes(boxes[alive], aspect=aspect, scale=scale),
                 score[alive], turned[alive])


def select(crops: Crops, max_iou: float = 0.6, max_count: Optional[int] = None) -> Crops:
    """The crops kept by suppression of overlapping crops (IoU > `max_iou`, better score wins), best first."""
    return crops.take(suppress(crops.boxes, crops.scores, max_iou=max_iou, max_count=max_count))


class CropTracker:
    """Crops for the pose net on each frame, and when the detector must run.

    Per frame: if `needs_detection(now_ns)`, run the detector and call `update_detections`; run the pose
    net on `crops`; pass its joints to `update_poses`, which gives the next frame's crops.
    """

    def __init__(self, period_s: float = 1.0, aspect: float = 0.75, scale: float = 1.25,
                 keypoint_threshold: float = 0.3, min_joints: int = 4, max_persons: int = 6,
                 suppress_iou: float = 0.6, match_iou: float = 0.3, rotate: bool = False) -> None:
        if period_s <= 0 or max_persons < 1:
            raise ValueError(f"CropTracker needs period_s > 0 and max_persons >= 1, "
                             f"got {period_s} and {max_persons}")
        self.period_ns = int(period_s * 1e9)
        self.aspect = aspect
        self.scale = scale
        self.keypoint_threshold = keypoint_threshold
        self.min_joints = min_joints
        self.max_persons = max_persons
        self.suppress_iou = suppress_iou
        self.match_iou = match_iou
        self.rotate = rotate
        self.crops = Crops.empty()
        self.next_id = 0
        self.last_detection_ns: Optional[int] = None

    def needs_detection(self, now_ns: int) -> bool:
        """True when nothing is tracked, the period has elapsed, or the clock went back."""
        last = self.last_detection_ns
        return len(self.crops.ids) == 0 or last is None or not 0 <= now_ns - last < self.period_ns

    def update_detections(self, boxes: np.ndarray, scores: np.ndarray, now_ns: int,
                          angles: Optional[np.ndarray] = None) -> Crops:
        """Make the detected persons (boxes (N, 4) in image px, scores (N,), crop angles (N,) or None: 0)
        the crops, turned by their angles when `rotate`; returns them."""
        candidates = crop_boxes(boxes, aspect=self.aspect, scale=self.scale)
        ids, self.next_id = assign_ids(self.crops, candidates, self.next_id, min_iou=self.match_iou)
        turned = np.zeros(len(candidates))
        if self.rotate and angles is not None:
            turned = np.asarray(angles, dtype=np.float64).reshape(len(candidates))
        found = Crops(ids, candidates, np.asarray(scores, dtype=np.float64).reshape(len(candidates)), turned)
        self.crops = select(found, max_iou=self.suppress_iou, max_count=self.max_persons)
        self.last_detection_ns = int(now_ns)
        return self.crops

    def update_poses(self, ids: np.ndarray, joints: np.ndarray, conf: np.ndarray) -> Crops:
        """Follow each person to the box of their confident joints (joints (N, J, 2), conf (N, J) for the
        crops `ids`); crops without a pose or with too few joints are dropped. Returns the next crops.
        When `rotate`, each crop turns to the skeleton's hips -> shoulders direction (its last angle where
        that is undefined)."""
        angles = None
        if self.rotate:
            last = dict(zip(self.crops.ids.tolist(), self.crops.angles.tolist()))
            angles = crop_angle_from_joints(joints, conf, threshold=self.keypoint_threshold)
            undefined = np.isnan(angles)
            angles[undefined] = [last.get(i, 0.0) for i in np.asarray(ids)[undefined].tolist()]
        followed = crops_from_keypoints(ids, joints, conf, threshold=self.keypoint_threshold,
                                        min_joints=self.min_joints, aspect=self.aspect, scale=self.scale,
                                        angles=angles)
        self.crops = select(followed, max_iou=self.suppress_iou, max_count=self.max_persons)
        return self.crops
