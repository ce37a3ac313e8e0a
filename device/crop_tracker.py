"""Per-person crops with local track ids, between detector runs followed by the persons' own skeletons.

Small functions do the work (ids by IoU matching, the next crop from a skeleton and a prior box,
suppression); `CropTracker` only holds the state: the current crops, the next free id, the time of the last
detection, whether a crop asked for one, and per track how its detection's crop sat on its joints.
A detector run is authoritative: its persons become the crops, and a crop that matches an earlier one by
IoU keeps that one's id. The first pose in a detection's crop measures the crop's fit to the joints (size
ratio and offset against the joints' padded box: a detector's crop is the ROI the pose net was trained on,
for BlazePose about 1.3x the joints' box). Between runs each crop follows its person: the box of the
confident joints, padded, enlarged and fitted so, blended with a prior box (the backend's reprojected
skeleton of that person where feedback has it, else the crop's last box; a prior lags or carries the
backend's error, so it weighs only as much as joints are missing), and never shrunk below
`min_step` of the last box in one frame while joints are missing. So a crop that sees only the legs does
not close in on them: it keeps the body's extent from the prior while it asks for a detection. A crop
degenerates when fewer than `min_joints` joints are confident (then it is dropped), their mean confidence
over all joints is below `redetect_conf`, or it is lower than `min_size_px`; a degenerate crop asks for a
detection on the next frame instead of waiting for the period (no sooner than `redetect_min_interval_s` after
the last one). Two crops on one person are one crop too many, and two persons close together must keep two:
so suppression asks "same person?" of what each crop holds, not of the crops, which are the persons' boxes
widened to the net's aspect and enlarged (persons whose boxes overlap by IoU 0.3 have crops overlapping by
0.6). Fresh detections compare their tight boxes (IoU above `suppress_iou`); posed crops their skeletons
(`pose_similarity`, above `suppress_oks`: the pose NMS of AlphaPose / OpenPifPaf). With `rotate`, a crop is
turned (`crops` module docstring): by the detection's angle, then by the tracked skeleton's hips -> shoulders
direction (`crops.crop_angle_from_joints`, the last angle where that is undefined), its boxes taken along its
own axes.
"""
from typing import Dict, NamedTuple, Optional, Set, Tuple

import numpy as np

from .boxes import nms, suppress
from .crops import crop_angle_from_joints, crop_boxes, keypoint_boxes, match_boxes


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


class Following(NamedTuple):
    """How crops follow their persons between detections (the `crop` config section)."""

    aspect: float = 0.75          # crop width / height (the pose net input's)
    scale: float = 1.25           # enlargement of the padded joint box
    keypoint_threshold: float = 0.3  # joints above it are confident
    min_joints: int = 4           # a person with fewer confident joints is dropped
    prior_weight: float = 0.1     # weight of the prior box, times the share of joints missing (0: none)
    min_step: float = 0.9         # a crop shrinks to no less than this share of its last size per frame
    redetect_conf: float = 0.4    # mean confidence over all joints below it asks for a detection
    min_size_px: float = 16.0     # a crop smaller than this (height, image px) asks for a detection
    oks_sigma: float = 0.05       # joints this share of the person's size apart agree by exp(-1/2)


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


# A crop's fit to its skeleton (`fit_crops`) is kept within these: a detection that saw a part of the person
# must not make every later crop wrong by much.
FIT_RATIO = (0.5, 2.0)
FIT_OFFSET = 0.5
NO_FIT = (1.0, 0.0, 0.0)


def _centre_half(boxes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    return 0.5 * (boxes[:, :2] + boxes[:, 2:]), 0.5 * (boxes[:, 2:] - boxes[:, :2])


def skeleton_crops(joint_boxes: np.ndarray, fit: np.ndarray, settings: "Following") -> np.ndarray:
    """Crop boxes (N, 4) of tight joint boxes (N, 4): padded to the crop aspect and enlarged (`crop_boxes`),
    then sized and moved by each crop's fit (N, 3) of ratio, x and y offset (`fit_crops`)."""
    centre, half = _centre_half(crop_boxes(joint_boxes, aspect=settings.aspect, scale=settings.scale))
    centre = centre + fit[:, 1:] * (2.0 * half[:, 1:])
    half = half * fit[:, :1]
    return np.concatenate([centre - half, centre + half], axis=1)


def fit_crops(crops: np.ndarray, joint_crops: np.ndarray) -> np.ndarray:
    """How detection crops (N, 4) sit on the crop boxes of the joints the net found in them (N, 4, by
    `skeleton_crops` without a fit): (N, 3) size ratio, and centre offset in units of the joint crop's
    height. A detector's crop is what the pose net was trained on (for BlazePose a square about the hips
    holding the body at any angle: larger than the joints' box); crops from joints keep that relation."""
    centre, half = _centre_half(crops)
    joint_centre, joint_half = _centre_half(joint_crops)
    ratio = np.clip(half[:, 1:] / joint_half[:, 1:], *FIT_RATIO)
    offset = np.clip((centre - joint_centre) / (2.0 * joint_half[:, 1:]), -FIT_OFFSET, FIT_OFFSET)
    return np.concatenate([ratio, offset], axis=1)


def blend_boxes(boxes: np.ndarray, priors: np.ndarray, last: np.ndarray, weight: np.ndarray, min_step: float,
                complete: np.ndarray) -> np.ndarray:
    """Next crop boxes (N, 4) from the joint crop boxes, a prior box per crop and the last crop boxes:
    centre and size (half-extents) are (1 - `weight`) (N,) of the joint box's plus `weight` of the prior's;
    where a person's joints are not `complete`, the half-extents do not fall below `min_step` times the
    last box's in this step (all boxes are of the crop aspect, so the ratio holds)."""
    weight = np.asarray(weight, dtype=np.float64).reshape(-1, 1)
    centre, half = _centre_half(boxes)
    prior_centre, prior_half = _centre_half(priors)
    centre = (1.0 - weight) * centre + weight * prior_centre
    half = (1.0 - weight) * half + weight * prior_half
    floor = min_step * 0.5 * (last[:, 2:] - last[:, :2])
    half = np.where(complete[:, None], half, np.maximum(half, floor))
    return np.concatenate([centre - half, centre + half], axis=1)


class Followed(NamedTuple):
    """`follow`'s result: the next crops, whether any degenerated, each input crop's fit (N, 3), and the
    indices of the input crops kept (those with enough joints)."""

    crops: Crops
    degenerate: bool
    fit: np.ndarray
    alive: np.ndarray


def follow(crops: Crops, joints: np.ndarray, conf: np.ndarray, priors: np.ndarray, fit: np.ndarray,
           fresh: np.ndarray, settings: Following, angles: Optional[np.ndarray] = None) -> Followed:
    """The next crops of `crops` from their persons' joints (N, J, 2) and confidences (N, J).

    `priors` (N, 4) are tight joint boxes of the same persons from elsewhere (the backend's skeleton; NaN
    rows: none, the last crop box is the prior; either weighs by the share of joints not confident), `fit`
    (N, 3) each crop's fit (`fit_crops`, `NO_FIT` when unknown); where `fresh` (N,) (the crop is a
    detection's) and the joints are good, the fit is measured anew. Persons with fewer than `min_joints`
    confident joints are dropped. Crops are scored by the mean confidence of their confident joints. With
    `angles` (N,) the next crops are turned by them and every box is taken along the crop's own axes (the
    priors too: pass them boxed so); None keeps each crop's angle."""
    angles = crops.angles if angles is None else np.asarray(angles, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    confident = conf > settings.keypoint_threshold
    count = confident.sum(axis=1)
    joint_boxes = keypoint_boxes(joints, conf, threshold=settings.keypoint_threshold, angles=angles)
    extent = np.nan_to_num(joint_boxes[:, 2:] - joint_boxes[:, :2]).max(axis=1)
    alive = (count >= max(settings.min_joints, 1)) & (extent > 0)
    trusted = alive & (conf.mean(axis=1) >= settings.redetect_conf)
    safe_boxes = np.where(alive[:, None], joint_boxes, crops.boxes)
    refit = (np.asarray(fresh, dtype=bool) & trusted)[:, None]
    fit = np.where(refit, fit_crops(crops.boxes, skeleton_crops(safe_boxes, np.tile(NO_FIT, (len(conf), 1)),
                                                                    settings)), fit)
    has_prior = np.isfinite(priors).all(axis=1)[:, None]
    prior_boxes = np.where(has_prior, skeleton_crops(np.where(has_prior, priors, safe_boxes), fit, settings),
                           crops.boxes)
    # A prior lags a moving person (the last crop) or carries the backend's error (its prediction), so it
    # weighs only as much as this view's joints are missing (none missing: the joints alone).
    weight = settings.prior_weight * (1.0 - count / float(conf.shape[1]))
    boxes = blend_boxes(skeleton_crops(safe_boxes, fit, settings), prior_boxes, crops.boxes, weight,
                        settings.min_step, confident.all(axis=1))
    score = np.where(confident, conf, 0.0).sum(axis=1) / np.maximum(count, 1)
    degenerate = ~trusted | (boxes[:, 3] - boxes[:, 1] < settings.min_size_px)
    return Followed(Crops(crops.ids[alive], boxes[alive], score[alive], angles[alive]), bool(degenerate.any()), fit,
                    np.flatnonzero(alive))


def pose_similarity(joints: np.ndarray, conf: np.ndarray, threshold: float, sigma: float,
                    min_common: int) -> np.ndarray:
    """Pairwise skeleton similarity (N, N) of N persons' joints (N, J, 2) with confidences (N, J): the mean,
    over the joints both hold above `threshold`, of exp(-d^2 / (2 (sigma s)^2)), d the joints' distance and s
    the larger person's size (the longer side of its confident joints' box), like COCO's OKS. A pair sharing
    fewer than `min_common` such joints is 0 (not enough to call them one person); the diagonal is 1."""
    joints = np.asarray(joints, dtype=np.float64)
    if len(joints) < 2:   # one person (or none) is like itself: spare the pairwise arrays
        return np.eye(len(joints))
    confident = np.asarray(conf, dtype=np.float64) > threshold
    low = np.where(confident[..., None], joints, np.inf).min(axis=1)
    high = np.where(confident[..., None], joints, -np.inf).max(axis=1)
    size = np.max(high - low, axis=-1)   # -inf for a person without confident joints
    size = np.where(np.isfinite(size), size, 0.0)
    scale2 = (sigma * np.maximum(size[:, None], size[None, :])) ** 2                     # (N, N)
    common = confident[:, None] & confident[None, :]                                      # (N, N, J)
    distance2 = np.square(joints[:, None] - joints[None, :]).sum(axis=-1)                 # (N, N, J)
    agree = np.exp(-0.5 * distance2 / np.maximum(scale2, 1e-12)[..., None])
    count = common.sum(axis=-1)
    similarity = np.where(common, agree, 0.0).sum(axis=-1) / np.maximum(count, 1)
    similarity = np.where(count >= max(min_common, 1), similarity, 0.0)
    np.fill_diagonal(similarity, 1.0)
    return similarity


def select(crops: Crops, similarity: np.ndarray, max_similarity: float, max_count: Optional[int] = None) -> Crops:
    """The crops kept by greedy suppression (`boxes.suppress`) of pairs more similar than `max_similarity`
    by `similarity` (N, N) (better score wins), at most `max_count`, best first."""
    rows = np.asarray(similarity, dtype=np.float64).tolist()
    return crops.take(suppress(crops.scores, lambda a, b: rows[a][b], max_similarity, max_count))


class CropTracker:
    """Crops for the pose net on each frame, and when the detector must run.

    Per frame: if `needs_detection(now_ns)`, run the detector and call `update_detections`; run the pose
    net on `crops`; pass its joints (and the backend's boxes of the same persons, when it has them) to
    `update_poses`, which gives the next frame's crops.
    """

    def __init__(self, period_s: float = 1.0, aspect: float = 0.75, scale: float = 1.25,
                 keypoint_threshold: float = 0.3, min_joints: int = 4, max_persons: int = 6,
                 suppress_iou: float = 0.6, match_iou: float = 0.3, prior_weight: float = 0.1,
                 min_step: float = 0.9, redetect_conf: float = 0.4, min_size_px: float = 16.0,
                 rotate: bool = False, redetect_min_interval_s: float = 0.0, suppress_oks: float = 0.5,
                 oks_sigma: float = 0.05) -> None:
        if period_s <= 0 or max_persons < 1:
            raise ValueError(f"CropTracker needs period_s > 0 and max_persons >= 1, "
                             f"got {period_s} and {max_persons}")
        if not redetect_min_interval_s >= 0.0:  # NaN fails
            raise ValueError(f"CropTracker needs redetect_min_interval_s >= 0, got {redetect_min_interval_s} "
                             "(crop.redetect_min_interval_s)")
        if not (0.0 <= prior_weight < 1.0 and 0.0 < min_step <= 1.0):
            raise ValueError(f"CropTracker needs 0 <= prior_weight < 1 and 0 < min_step <= 1, got "
                             f"{prior_weight} and {min_step} (crop.prior_weight, crop.min_step)")
        if not (0.0 <= suppress_oks <= 1.0 and oks_sigma > 0.0):
            raise ValueError(f"CropTracker needs 0 <= suppress_oks <= 1 and oks_sigma > 0, got {suppress_oks} and "
                             f"{oks_sigma} (crop.suppress_oks, crop.oks_sigma)")
        following = Following(aspect, scale, keypoint_threshold, min_joints, prior_weight, min_step,
                              redetect_conf, min_size_px, oks_sigma)
        self.period_ns = int(period_s * 1e9)
        self.redetect_min_interval_ns = int(redetect_min_interval_s * 1e9)
        self.following = following
        self.max_persons = max_persons
        self.suppress_iou = suppress_iou
        self.suppress_oks = suppress_oks
        self.match_iou = match_iou
        self.rotate = rotate
        self.crops = Crops.empty()
        self.next_id = 0
        self.last_detection_ns: Optional[int] = None
        self.redetect = False
        self.redetections = 0
        self.fits: Dict[int, Tuple[float, float, float]] = {}  # track id -> its crops' fit to its skeleton
        self.fresh: Set[int] = set()  # ids whose crop is a detection's, not yet posed

    def crop_angles(self, crops: Crops, joints: np.ndarray, conf: np.ndarray) -> np.ndarray:
        """The next angle of each crop: with `rotate`, its skeleton's hips -> shoulders direction (its last
        angle where that is undefined); without, 0."""
        if not self.rotate:
            return np.zeros(len(crops.ids))
        angles = crop_angle_from_joints(joints, conf, threshold=self.following.keypoint_threshold)
        undefined = np.isnan(angles)
        angles[undefined] = crops.angles[undefined]
        return angles

    @property
    def aspect(self) -> float:
        return self.following.aspect

    @property
    def scale(self) -> float:
        return self.following.scale

    def needs_detection(self, now_ns: int) -> bool:
        """True when the period has elapsed (or there was no detection yet, or the clock went back); when a
        crop degenerated (or was dropped for it), once `redetect_min_interval_s` has passed since the last
        detection (a scene that keeps degenerating must not run the detector, ~50x the pose net, on every
        frame); when the last detection found nobody, on every frame (then no pose net runs)."""
        last = self.last_detection_ns
        if last is None or not 0 <= now_ns - last < self.period_ns:
            return True
        if self.redetect:  # a crop degenerated (or was dropped for it)
            return now_ns - last >= self.redetect_min_interval_ns
        return len(self.crops.ids) == 0

    def update_detections(self, boxes: np.ndarray, scores: np.ndarray, now_ns: int,
                          angles: Optional[np.ndarray] = None) -> Crops:
        """Make the detected persons (boxes (N, 4) in image px, scores (N,), crop angles (N,) or None: 0)
        the crops, turned by their angles when `rotate`; returns them. Persons whose own boxes overlap by
        IoU > `suppress_iou` are one (the better score's), the crops are not compared (see the module)."""
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        kept = nms(boxes, scores, self.suppress_iou, max_count=self.max_persons)
        candidates = crop_boxes(np.asarray(boxes, dtype=np.float64)[kept], aspect=self.aspect, scale=self.scale)
        ids, self.next_id = assign_ids(self.crops, candidates, self.next_id, min_iou=self.match_iou)
        turned = np.zeros(len(candidates))
        if self.rotate and angles is not None:
            turned = np.asarray(angles, dtype=np.float64).reshape(len(scores))[kept]
        self.crops = Crops(ids, candidates, scores[kept], turned)
        self.last_detection_ns = int(now_ns)
        self.redetect = False
        self.fresh = set(self.crops.ids.tolist())
        self.fits = {track: fit for track, fit in self.fits.items() if track in self.fresh}
        return self.crops

    def update_poses(self, ids: np.ndarray, joints: np.ndarray, conf: np.ndarray,
                     priors: Optional[np.ndarray] = None) -> Crops:
        """Follow each person (joints (N, J, 2), conf (N, J) for the crops `ids`, any order) to the next
        crop; `priors` (N, 4) are tight boxes of the backend's skeletons of the same persons (NaN rows or
        None: the last crop box is the prior), boxed along the crops' axes (`crop_angles`). Crops with too
        few joints are dropped; a degenerate crop asks for a detection on the next frame; of crops whose
        skeletons agree (`pose_similarity` > `suppress_oks`) the better scored is kept. Returns the next
        crops."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        where = {track: index for index, track in enumerate(self.crops.ids.tolist())}
        unknown = [track for track in ids.tolist() if track not in where]
        if unknown:
            raise ValueError(f"update_poses: ids {unknown} are not among the current crops "
                             f"{self.crops.ids.tolist()}; pass the poses of `crops`")
        previous = self.crops.take(np.array([where[track] for track in ids.tolist()], dtype=np.int64))
        if priors is None:
            priors = np.full((len(ids), 4), np.nan)
        fits = np.array([self.fits.get(track, NO_FIT) for track in ids.tolist()]).reshape(-1, 3)
        fresh = np.array([track in self.fresh for track in ids.tolist()], dtype=bool)
        followed, degenerate, fits, alive = follow(previous, joints, conf, np.asarray(priors, dtype=np.float64),
                                                   fits, fresh, self.following,
                                                   self.crop_angles(previous, joints, conf))
        self.fits.update(zip(ids.tolist(), map(tuple, fits.tolist())))
        self.fresh.clear()
        if degenerate and not self.redetect:
            self.redetections += 1
        self.redetect = self.redetect or degenerate
        settings = self.following
        similarity = pose_similarity(np.asarray(joints)[alive], np.asarray(conf)[alive], settings.keypoint_threshold,
                                     settings.oks_sigma, settings.min_joints)
        self.crops = select(followed, similarity, self.suppress_oks, max_count=self.max_persons)
        return self.crops
