"""`edgepose models check`: does the spec's heatmap -> input map agree with the model's own output on real frames?

Where the convention is right, a joint decoded from the heatmap (the sensor's decoding: `heatmaps.peaks`, then
the spec's `input_px = stride * k + offset_px`) lands where the model's regression output puts the same joint
(`regression` in the spec). Per frame: the best detection, its crop (turned by the detection's angle, as the
sensor does), the pose net; the residual heatmap - regression in input px of every joint whose heatmap peak
is above `min_peak`. The median residual is the convention's error (half a cell for a wrong cell centre); the
spread of single residuals is the two heads' disagreement, which the median averages away.

A second figure needs no regression head: a net trained with mirrored images puts a joint of the mirrored
crop at the mirror image of where it puts it in the crop, about the input's centre (W - 1) / 2 in OpenCV px.
So half the sum x + x' of a joint and its mirror joint, decoded through the spec's map, minus (W - 1) / 2 is
the x offset the map gets wrong (`flip_error_px`).
"""
from typing import Iterable, NamedTuple, Optional, Tuple

import cv2
import numpy as np
from edgepose.proto.joints import FLIP

from . import crops as cropping
from .detector import Detector
from .heatmaps import peaks
from .posenet import PoseNet


class ConventionCheck(NamedTuple):
    """The agreement of the heatmap decoding with the model's own output, in input px (x, y) and cells."""

    frames: int                  # frames with a detected person
    joints: int                  # residuals the medians are over
    median_px: Tuple[float, float]        # median heatmap - regression residual, input px
    median_cells: Tuple[float, float]     # the same in heatmap cells (input px / stride)
    median_abs_cells: float      # median |residual| over both axes, cells (how closely single joints agree)
    flip_error_px: Optional[float]        # mirror test: x offset error of the map, input px (None: no joints)
    stride: Tuple[float, float]
    offset_px: Tuple[float, float]

    @property
    def suggested_offset_px(self) -> Tuple[float, float]:
        """The spec's `heatmap.offset_px` that zeroes the median residual (x, y)."""
        return (self.offset_px[0] - self.median_px[0], self.offset_px[1] - self.median_px[1])


def _decode(posenet: PoseNet, tensor: np.ndarray) -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Heatmap joints (17, 2) in input px through the spec's map, their peak values (17,), regression (17, 2)."""
    maps, regression = posenet.run_with_regression(tensor)
    _, refined, value = peaks(np.ascontiguousarray(maps.transpose(0, 3, 1, 2)))
    joints = cropping.apply_affine(posenet.input_from_heatmap[None], refined)[0]
    return joints, value[0], None if regression is None else regression[0]


def check_convention(detector: Detector, posenet: PoseNet, frames: Iterable[np.ndarray],
                     min_peak: float = 0.5, scale: float = 1.25) -> ConventionCheck:
    """Run detector and pose net on BGR `frames` and measure the spec's heatmap convention (module docstring).

    Raises ValueError when the spec has no regression output or no frame had a person."""
    if posenet.spec.regression is None:
        raise ValueError("model spec %s names no regression output: the check compares the heatmaps with it; add "
                         "`regression:` to the spec (`edgepose models fetch` writes it for BlazePose)"
                         % posenet.spec.name)
    in_h, in_w = posenet.input_hw
    quant = cropping.Quantisation(*posenet.input_quant) if posenet.input_quant else None
    residuals, mirrored, used = [], [], 0
    flip = np.asarray(FLIP)
    for frame in frames:
        found = detector.detect(frame)
        if not len(found.boxes):
            continue
        used += 1
        box = cropping.crop_boxes(found.boxes[:1], aspect=in_w / float(in_h), scale=scale)[0]
        angle = 0.0 if found.angles is None else float(found.angles[0])
        tensor, _ = cropping.preprocess(frame, box, posenet.input_hw, quant=quant, pixel_range=posenet.pixel_range,
                                        rgb=posenet.rgb, angle=angle)
        joints, value, regression = _decode(posenet, tensor)
        seen = (value > min_peak) & np.isfinite(regression).all(axis=1)
        residuals.append((joints - regression)[seen])
        flipped, flipped_value, _ = _decode(posenet, np.ascontiguousarray(tensor[:, :, ::-1]))
        both = seen & (flipped_value[flip] > min_peak)
        mirrored.append(0.5 * (joints[both, 0] + flipped[flip][both, 0]) - 0.5 * (in_w - 1))
    if not used:
        raise ValueError("no person detected in any frame: give frames with a person in full view")
    residual = np.concatenate(residuals) if residuals else np.zeros((0, 2))
    mirror = np.concatenate(mirrored) if mirrored else np.zeros(0)
    stride = (float(posenet.input_from_heatmap[0, 0]), float(posenet.input_from_heatmap[1, 1]))
    median = np.median(residual, axis=0) if len(residual) else np.full(2, np.nan)
    return ConventionCheck(
        used, len(residual), (float(median[0]), float(median[1])),
        (float(median[0] / stride[0]), float(median[1] / stride[1])),
        float(np.median(np.abs(residual / stride))) if len(residual) else float("nan"),
        float(np.median(mirror)) if len(mirror) else None, stride,
        (float(posenet.input_from_heatmap[0, 2]), float(posenet.input_from_heatmap[1, 2])))


def video_frames(path: str, every: int = 30, limit: int = 20, start: int = 0) -> Iterable[np.ndarray]:
    """Every `every`-th frame of a video from frame `start` (or the one image at `path`), at most `limit`."""
    image = cv2.imread(path) if not path.lower().endswith((".avi", ".mp4", ".mov", ".mkv")) else None
    if image is not None:
        yield image
        return
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        raise ValueError("cannot open %s as a video or image: give a readable file" % path)
    capture.set(cv2.CAP_PROP_POS_FRAMES, start)
    index = given = 0
    try:
        while given < limit:
            ok, frame = capture.read()
            if not ok:
                break
            if index % every == 0:
                given += 1
                yield frame
            index += 1
    finally:
        capture.release()
