"""How much 2D accuracy the int8 models lose against the float ones, on real frames.

Pose net: per frame the float detector's best person is cropped as the sensor crops it (`crops.preprocess`,
turned by the detection's angle), the float and the int8 pose net each run on that crop (in its own input
dtype), and their heatmap peaks are decoded to image px through the same heatmap -> image map. Figures: the
pixel distance int8 - float of joints whose peak is above `min_peak` in both, and, on frames with an OpenPose
reference (the Pose2Sim demo's BODY_25B JSON, whose first 17 joints are COCO-17, as tools/sensor_2d_error.py
reads it), each net's distance to the reference on joints confident in both, so the int8 loss is stated
beside the float model's own error. Detector (`measure_detector_agreement`): the int8 detector's boxes
against the float one's on the same frames at the same score threshold, matched one to one (Hungarian on
IoU, a pair counts at IoU >= `min_iou`): the recall of the float boxes, the precision of the int8 ones, and
the IoU of the matched pairs.
"""
import json
import os
from typing import Iterable, List, NamedTuple, Optional, Tuple

import numpy as np

from . import crops as cropping
from .detector import Detector
from .heatmaps import peaks
from .posenet import PoseNet

LabelledFrame = Tuple[np.ndarray, Optional[np.ndarray]]  # BGR frame, reference joints (17, 3) x, y, conf or None


class Int8Error(NamedTuple):
    frames: int                          # frames with a person found by the float detector
    joints: int                          # joints confident in both nets
    int8_vs_float_px: Tuple[float, float]          # median, mean image px
    reference_joints: int                # joints confident in both nets and the reference
    float_vs_reference_px: Optional[Tuple[float, float]]   # median, mean image px (None: no reference)
    int8_vs_reference_px: Optional[Tuple[float, float]]

    @property
    def reference_increase(self) -> Optional[Tuple[float, float]]:
        """Relative increase of the error against the reference, int8 over float - 1 (median, mean)."""
        if self.float_vs_reference_px is None or self.int8_vs_reference_px is None:
            return None
        return tuple(float(i / f - 1.0) for i, f in zip(self.int8_vs_reference_px, self.float_vs_reference_px))


def _joints(posenet: PoseNet, frame: np.ndarray, box: np.ndarray, angle: float) -> Tuple[np.ndarray, np.ndarray]:
    """One crop through one pose net: joints (17, 2) image px and their peak values (17,)."""
    quant = cropping.Quantisation(*posenet.input_quant) if posenet.input_quant else None
    tensor, _ = cropping.preprocess(frame, box, posenet.input_hw, quant=quant, pixel_range=posenet.pixel_range,
                                    rgb=posenet.rgb, angle=angle)
    maps = np.ascontiguousarray(np.moveaxis(posenet.run(tensor), -1, 1))
    _, refined, value = peaks(maps)
    height, width = posenet.input_hw
    image_from_heatmap = cropping.heatmap_affine(box[None], (width, height), posenet.input_from_heatmap,
                                                 np.array([angle]))
    return cropping.apply_affine(image_from_heatmap, refined)[0], value[0]


def _median_mean(values: List[np.ndarray]) -> Optional[Tuple[float, float]]:
    joined = np.concatenate(values) if values else np.zeros(0)
    return (float(np.median(joined)), float(np.mean(joined))) if len(joined) else None


def measure_int8_error(detector: Detector, float_pose: PoseNet, int8_pose: PoseNet, frames: Iterable[LabelledFrame],
                       min_peak: float = 0.3, scale: float = 1.25) -> Int8Error:
    """The figures of the module docstring over `frames`; ValueError when no frame had a person."""
    in_h, in_w = float_pose.input_hw
    between, to_ref_float, to_ref_int8 = [], [], []
    used = 0
    for frame, reference in frames:
        found = detector.detect(frame)
        if not len(found.boxes):
            continue
        used += 1
        box = cropping.crop_boxes(found.boxes[:1], aspect=in_w / float(in_h), scale=scale)[0]
        angle = 0.0 if found.angles is None else float(found.angles[0])
        float_joints, float_value = _joints(float_pose, frame, box, angle)
        int8_joints, int8_value = _joints(int8_pose, frame, box, angle)
        seen = (float_value > min_peak) & (int8_value > min_peak)
        between.append(np.linalg.norm(int8_joints - float_joints, axis=1)[seen])
        if reference is not None:
            labelled = seen & (reference[:, 2] > min_peak)
            to_ref_float.append(np.linalg.norm(float_joints - reference[:, :2], axis=1)[labelled])
            to_ref_int8.append(np.linalg.norm(int8_joints - reference[:, :2], axis=1)[labelled])
    if not used:
        raise ValueError("no person detected in any frame: give frames with a person in full view")
    return Int8Error(used, int(sum(len(b) for b in between)), _median_mean(between) or (float("nan"),) * 2,
                     int(sum(len(r) for r in to_ref_float)), _median_mean(to_ref_float), _median_mean(to_ref_int8))


class DetectorAgreement(NamedTuple):
    frames: int
    float_boxes: int                     # boxes the float detector kept (score threshold, NMS)
    int8_boxes: int
    matched: int                         # one-to-one pairs with IoU >= min_iou
    min_iou: float
    iou: Optional[Tuple[float, float]]   # median, minimum IoU of the matched pairs (None: no pair)

    @property
    def recall(self) -> Optional[float]:
        """Share of the float detector's boxes the int8 one found too (None: the float one found none)."""
        return self.matched / float(self.float_boxes) if self.float_boxes else None

    @property
    def precision(self) -> Optional[float]:
        """Share of the int8 detector's boxes that are float boxes (None: it found none)."""
        return self.matched / float(self.int8_boxes) if self.int8_boxes else None


def measure_detector_agreement(float_detector: Detector, int8_detector: Detector, frames: Iterable[np.ndarray],
                               min_iou: float = 0.5) -> DetectorAgreement:
    """The int8 detector's boxes against the float one's on `frames` (BGR), both with their own score
    threshold and NMS (module docstring); ValueError when `frames` is empty."""
    count = float_total = int8_total = 0
    overlaps = []
    for frame in frames:
        expected, found = float_detector.detect(frame).boxes, int8_detector.detect(frame).boxes
        count += 1
        float_total, int8_total = float_total + len(expected), int8_total + len(found)
        ia, ib = cropping.match_boxes(expected, found, min_iou)
        overlaps.append(cropping.iou(expected, found)[ia, ib] if len(ia) else np.zeros(0))
    if not count:
        raise ValueError("no frames to compare the detectors on: give frames of the test media or Pose2Sim videos")
    paired = np.concatenate(overlaps)
    return DetectorAgreement(count, float_total, int8_total, len(paired), float(min_iou),
                             (float(np.median(paired)), float(np.min(paired))) if len(paired) else None)


def openpose_reference(path: str) -> np.ndarray:
    """The person (17, 3) x, y, confidence with the most confident COCO-17 joints in one OpenPose JSON file."""
    with open(path) as handle:
        people = json.load(handle)["people"]
    if not people:
        return np.zeros((17, 3))
    return max((np.reshape(p["pose_keypoints_2d"], (-1, 3))[:17] for p in people), key=lambda a: a[:, 2].sum())


def pose2sim_frames(root: str, every: int = 10, limit: int = 10) -> Iterable[LabelledFrame]:
    """Every `every`-th frame of each camera video of the Pose2Sim demo with its OpenPose reference."""
    import cv2

    videos = os.path.join(root, "videos")
    for name in sorted(os.listdir(videos)) if os.path.isdir(videos) else []:
        camera = os.path.splitext(name)[0]
        capture = cv2.VideoCapture(os.path.join(videos, name))
        index = given = 0
        try:
            while given < limit:
                ok, frame = capture.read()
                if not ok:
                    break
                json_path = os.path.join(root, "pose", camera + "_json", "%s.%04d.json" % (camera, index))
                if index % every == 0 and os.path.isfile(json_path):
                    given += 1
                    yield frame, openpose_reference(json_path)
                index += 1
        finally:
            capture.release()
