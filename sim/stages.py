"""Device pipeline stages backed by a ``SimulatedPoseNet``: what ``edgepose.device.pipeline.SensorPipeline``
runs in place of the camera's detector and pose net, so the crop tracker, post-processing, feedback fusion and
Frame2D stay the real ones.

There is no image: the pipeline passes a ``SimImage`` (frame index + the camera's image shape) wherever it
would pass a camera frame, and only reads its ``shape``.
"""
from typing import NamedTuple, Optional, Tuple

import numpy as np
from edgepose.device.crops import crop_affine, invert_affine
from edgepose.device.detector import Detections, nms

from .sensor_model import HEATMAP_SIZE, SimulatedPoseNet


class SimImage(NamedTuple):
    """Stands in for camera frame `frame_index` of shape (height, width, 3)."""

    frame_index: int
    shape: Tuple[int, int, int]


def sim_image(net: SimulatedPoseNet, frame_index: int) -> SimImage:
    """The stand-in image of frame `frame_index` of `net`'s camera."""
    width, height = net.camera.size
    return SimImage(int(frame_index), (height, width, 3))


class SimulatedDetectorStage:
    """Detector stage: the simulated detector, then the real detector's score threshold and NMS."""

    def __init__(self, net: SimulatedPoseNet, score_threshold: float = 0.5, nms_iou: float = 0.4):
        self.net, self.score_threshold, self.nms_iou = net, score_threshold, nms_iou

    def detect(self, image: SimImage) -> Detections:
        boxes, scores = self.net.detect(image.frame_index)
        confident = scores >= self.score_threshold
        boxes, scores = boxes[confident], scores[confident]
        keep = nms(boxes, scores, self.nms_iou)
        return Detections(boxes[keep], scores[keep], np.zeros((len(keep), 0, 2)))


class SimulatedPoseStage:
    """Pose stage: heatmaps (N, 17, 64, 48) of crop boxes (N, 4) and their heatmap -> image maps."""

    aspect = HEATMAP_SIZE[1] / float(HEATMAP_SIZE[0])

    def __init__(self, net: SimulatedPoseNet):
        self.net = net

    def heatmaps(self, image: SimImage, boxes: np.ndarray,
                 angles: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
        affines = crop_affine(boxes, (HEATMAP_SIZE[1], HEATMAP_SIZE[0]), angles)
        maps = self.net.heatmaps(affines, image.frame_index)
        return np.moveaxis(maps, -1, 1), invert_affine(affines)
