"""One sensor frame through the on-board stages, from image to Frame2D.

detector (every `period_s`, when nothing is tracked, or when a crop degenerated) -> crop tracker -> pose net
per crop -> feedback fusion -> heatmap post-processing -> Frame2D (the feedback's box of a person is the prior
of its next crop). The detector and the pose net are *stages*: any object with
the method below, so the simulator can put simulated ones in their place while the rest stays real.

- detector stage: `detect(image)` -> an object with `boxes` (N, 4) x0, y0, x1, y1 in image px and
  `scores` (N,), and crop `angles` (N,) radians or None (as `detector.Detections`);
- pose stage: `heatmaps(image, boxes (N, 4) crop boxes, angles (N,) radians they are turned by) ->
  (heatmaps (N, 17, h, w) in COCO-17 order, image_from_heatmap (N, 2, 3) affine maps)`, and `aspect`: the
  width / height its crops should have.
`CropPoseStage` is the real pose stage around a `posenet.PoseNet`.

A pipeline is not thread-safe: the inference thread that created the stages' interpreters calls it.
"""
import time
from typing import Dict, NamedTuple, Optional, Tuple

import cv2
import numpy as np
from edgepose.proto import wire

from . import feedback as fb
from .crop_tracker import CropTracker
from .crops import Quantisation, heatmap_affine, invert_affine, keypoint_boxes, preprocess, turned_bounds
from .heatmaps import postprocess
from .settings import FeedbackSettings, HeatmapSettings, default_heatmap_settings


class FeedbackUse(NamedTuple):
    """What happened to the newest feedback on one frame: `age_ns` when it was fused into at least one
    crop (else None), and why not otherwise ("none", "stale", "unmatched")."""

    age_ns: Optional[int]
    outcome: str


def _ms(start: float, end: float) -> float:
    return (end - start) * 1e3


def channels_first(maps: np.ndarray) -> np.ndarray:
    """Heatmaps (N, h, w, J) as a new C-contiguous float32 array (N, J, h, w): one OpenCV transpose per crop
    (a third of numpy 1.16's copy), so the post-processing and the fusion read contiguous maps (on a strided
    view each of them would copy or walk it again)."""
    maps = np.asarray(maps, dtype=np.float32)
    n, h, w, j = maps.shape
    out = np.empty((n, j, h, w), dtype=np.float32)
    for crop, into in zip(maps, out):
        cv2.transpose(crop.reshape(h * w, j), into.reshape(j, h * w))
    return out


class CropPoseStage:
    """The real pose stage: each crop warped into the pose net's input by one `cv2.warpAffine`
    (`crops.preprocess`, which also converts to the input's range and dtype, turned by the crop's angle), the
    net run on the batch, and its heatmaps (N, h, w, 17) returned channel-first with their heatmap -> image
    maps (the model's heatmap -> input map, `posenet.input_from_heatmap`, then the crop's input -> image)."""

    def __init__(self, posenet):
        self.posenet = posenet
        height, width = posenet.input_hw
        self.aspect = width / float(height)
        quant = posenet.input_quant
        self._quant = Quantisation(*quant) if quant is not None else None

    def heatmaps(self, image: np.ndarray, boxes: np.ndarray,
                 angles: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
        net = self.posenet
        turned = np.zeros(len(boxes)) if angles is None else angles
        tensors = [preprocess(image, box, net.input_hw, quant=self._quant, pixel_range=net.pixel_range,
                              rgb=net.rgb, angle=angle)[0] for box, angle in zip(boxes, turned.tolist())]
        maps = channels_first(net.run(np.concatenate(tensors)))
        height, width = net.input_hw
        return maps, heatmap_affine(boxes, (width, height), net.input_from_heatmap, angles)


class SensorPipeline:
    """Turns frames into Frame2D messages for one sensor.

    `tracker` decides when the detector runs and carries crops between runs; `aspect`, `scale` must be the
    tracker's (feedback skeletons are boxed the same way as crops to match them). `config_version` and
    `model_set_id` are stamped on every message. `heatmap` defaults to the config schema's; `feedback` None
    turns feedback off.
    """

    def __init__(self, sensor_id: str, detector, pose, tracker: CropTracker, config_version: int = 0,
                 model_set_id: int = 0, heatmap: Optional[HeatmapSettings] = None, *,
                 feedback: Optional[FeedbackSettings]):
        self.sensor_id = sensor_id
        self.detector = detector
        self.pose = pose
        self.tracker = tracker
        self.config_version = int(config_version)
        self.model_set_id = int(model_set_id)
        self.heatmap = heatmap if heatmap is not None else default_heatmap_settings()
        self.feedback = feedback
        self.seq = 0
        self.detections = 0

    def process(self, image: np.ndarray, capture_ns: int,
                feedback: Optional[wire.Feedback2D] = None) -> Tuple[wire.Frame2D, FeedbackUse]:
        """Run every stage on one image captured at `capture_ns` (ns UTC), fusing `feedback` (the newest
        received, or None) when it is fresh and matches a crop. `send_ns` is stamped now; the caller
        re-stamps it right before sending."""
        start = time.perf_counter()
        stage_ms = {"capture": max(time.time_ns() - capture_ns, 0) / 1e6}  # waiting since capture
        if self.tracker.needs_detection(capture_ns):
            found = self.detector.detect(image)
            self.tracker.update_detections(found.boxes, found.scores, capture_ns,
                                           angles=found.angles)
            self.detections += 1
        crops = self.tracker.crops
        detected = time.perf_counter()
        stage_ms["detect"] = _ms(start, detected)
        if len(crops.ids) == 0:
            stage_ms.update(pose=0.0, feedback=0.0, post=0.0)
            use = FeedbackUse(None, self._unusable(feedback, capture_ns) or "unmatched")
            return self._frame(image, capture_ns, stage_ms, use, wire.Persons2D.empty()), use
        heatmaps, image_from_heatmap = self.pose.heatmaps(image, crops.boxes, crops.angles)
        posed = time.perf_counter()
        fused_maps, use, applied = self._fuse(heatmaps, crops.boxes, image_from_heatmap, feedback, capture_ns)
        fused = time.perf_counter()
        settings = self.heatmap
        # Fused maps are read against the detection and what the feedback said (`postprocess`).
        against = {} if fused_maps is heatmaps else {"detected": applied.detected, "feedback": applied.joints,
                                                     "conf_share": self.feedback.conf_share,
                                                     "snap_px": self.feedback.snap_px}
        joints = postprocess(fused_maps, image_from_heatmap, valid_threshold=settings.valid_threshold,
                             cov_threshold=settings.cov_threshold, cov_window=settings.cov_window,
                             cov_scale=settings.cov_scale, centroid_px=settings.centroid_px, **against)
        self.tracker.update_poses(crops.ids, joints.joints, joints.conf,
                                 self._prior_boxes(feedback, None if applied is None else applied.person,
                                                   crops.angles))
        stage_ms.update(pose=_ms(detected, posed), feedback=_ms(posed, fused),
                        post=_ms(fused, time.perf_counter()))
        present = joints.conf.max(axis=1) > 0
        bounds = turned_bounds(crops.boxes, crops.angles)  # the image area each crop covers
        persons = wire.Persons2D(bounds[present], crops.scores[present], crops.ids[present],
                                 joints.joints[present], joints.conf[present], joints.cov[present])
        return self._frame(image, capture_ns, stage_ms, use, persons), use

    def _fuse(self, heatmaps: np.ndarray, boxes: np.ndarray, image_from_heatmap: np.ndarray,
              feedback: Optional[wire.Feedback2D],
              capture_ns: int) -> Tuple[np.ndarray, FeedbackUse, Optional[fb.Applied]]:
        """Heatmaps with the feedback fused in (eq. 5) where it is fresh and matches a crop, and what
        `apply_feedback` gave (None when no feedback was usable)."""
        unusable = self._unusable(feedback, capture_ns)
        if unusable:
            return heatmaps, FeedbackUse(None, unusable), None
        settings, persons = self.feedback, feedback.persons
        applied = fb.apply_feedback(
            heatmaps, boxes, invert_affine(image_from_heatmap), persons.joints, persons.cov, persons.conf,
            settings.gains, min_iou=settings.min_iou, sigma_floor=settings.sigma_floor_px,
            sigma_cap=settings.sigma_cap_px, aspect=self.tracker.aspect, scale=self.tracker.scale,
            match_sigma=settings.match_sigma_px, min_agreement=settings.min_agreement,
            protect_conf=settings.protect_conf, unflip_threshold=settings.unflip_threshold)
        if not np.any(applied.person >= 0):
            return heatmaps, FeedbackUse(None, "unmatched"), applied
        return applied.heatmaps, FeedbackUse(fb.feedback_age_ns(feedback.target_ns, capture_ns), "used"), applied

    @staticmethod
    def _prior_boxes(feedback: Optional[wire.Feedback2D], used: Optional[np.ndarray],
                     angles: np.ndarray) -> Optional[np.ndarray]:
        """Per crop the tight box of the backend's skeleton of the same person (its present joints), along the
        crop's axes (`angles`), NaN where the crop had no feedback; None without feedback. The backend sees the
        whole person from every view, so its box holds the body where this view's joints are missing."""
        if used is None or not np.any(used >= 0):
            return None
        persons = feedback.persons
        has = used >= 0
        person = np.where(has, used, 0)
        boxes = keypoint_boxes(np.asarray(persons.joints).take(person, axis=0),
                               np.asarray(persons.conf).take(person, axis=0), threshold=0.0, angles=angles)
        return np.where(has[:, None], boxes, np.nan)

    def _unusable(self, feedback: Optional[wire.Feedback2D], capture_ns: int) -> Optional[str]:
        """Why `feedback` cannot be used on a frame captured at `capture_ns` ("none", "stale"), or None."""
        if feedback is None or self.feedback is None:
            return "none"
        if not fb.is_fresh(feedback.target_ns, capture_ns, max_age_s=self.feedback.max_age_s,
                           max_ahead_s=self.feedback.max_ahead_s):
            return "stale"
        return None

    def _frame(self, image: np.ndarray, capture_ns: int, stage_ms: Dict[str, float], use: FeedbackUse,
               persons: wire.Persons2D) -> wire.Frame2D:
        height, width = image.shape[:2]
        frame = wire.Frame2D(self.sensor_id, self.seq, int(capture_ns), time.time_ns(), int(width),
                             int(height), self.config_version, self.model_set_id, stage_ms, use.age_ns,
                             persons)
        self.seq += 1
        return frame
