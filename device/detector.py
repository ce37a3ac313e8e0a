"""Person detector: one frame in, person boxes (x0, y0, x1, y1 in image px) and scores out.

Two output conventions, chosen by the model spec's `decoder`:
- `postprocess`: SSD models ending in `TFLite_Detection_PostProcess` (Coral's SSDs): boxes [ymin, xmin, ymax,
  xmax] normalised to the input, classes, scores, count; the person class comes from the spec.
- `anchors`: raw SSD outputs (box and keypoint regressors, score logits) decoded against anchors generated as
  mediapipe's SsdAnchorsCalculator does, as the BlazePose detector `pose_detection.tflite`.

The frame is fitted to the model input by letterbox (aspect kept, centred, zero padding; what mediapipe does)
or by stretching; boxes are mapped back through the same transform. Coordinates follow OpenCV: pixel centres
at integers, so the full image spans -0.5 .. W - 0.5.

BlazePose's own box is the face. Its four keypoints are the mid-hip centre, a point whose distance from it is
the body's radius (its direction is the body's rotation), the mid-shoulder centre and an upper-body scale
point. With `person_box.source: keypoints` the person box is what mediapipe's PoseDetectionToRoi builds before
its 1.25 margin: the square centred on the hip centre with half-side the hip-to-scale-point distance. That
square holds the circle that holds the body at any rotation, so it is a valid axis-aligned box; the crop stage
adds the margin. The same two keypoints give the person's angle, as mediapipe's AlignmentPointsRectsCalculator
(target angle 90 degrees) does: the crop angle that turns hip centre -> scale point straight up (`crops.up_angle`),
so the square, rotated by it about its centre, is the ROI mediapipe crops. Box-only detectors give angle 0.
"""
from typing import NamedTuple, Optional, Tuple

import cv2
import numpy as np
from edgepose.device.model_spec import AnchorSpec, BoxDecoding, DetectorSpec, SpecError
from edgepose.device.runtime import Model, ModelError

from .crops import up_angle


class Detections(NamedTuple):
    """N detections sorted by score: boxes (N, 4) x0, y0, x1, y1 px; scores (N,); keypoints (N, K, 2) px;
    crop angles (N,) radians (`crops` module docstring) from the alignment keypoints, None: all 0."""

    boxes: np.ndarray
    scores: np.ndarray
    keypoints: np.ndarray
    angles: Optional[np.ndarray] = None


def generate_anchors(spec: AnchorSpec, input_hw: Tuple[int, int]) -> np.ndarray:
    """Anchors (A, 4) as x_centre, y_centre, w, h normalised to the input, in mediapipe's order.

    Layers with the same stride are merged: their anchors share grid cells, cell by cell.
    """
    height, width = input_hw
    strides = spec.strides
    blocks = []
    layer = 0
    while layer < spec.num_layers:
        sizes = []  # (w, h) per anchor of one grid cell
        last = layer
        while last < len(strides) and strides[last] == strides[layer]:
            scale = _anchor_scale(spec, last)
            if last == 0 and spec.reduce_boxes_in_lowest_layer:
                pairs = [(0.1, 1.0), (scale, 2.0), (scale, 0.5)]
            else:
                pairs = [(scale, ratio) for ratio in spec.aspect_ratios]
                if spec.interpolated_scale_aspect_ratio > 0:
                    following = 1.0 if last == len(strides) - 1 else _anchor_scale(spec, last + 1)
                    pairs.append((np.sqrt(scale * following), spec.interpolated_scale_aspect_ratio))
            sizes += [(s * np.sqrt(r), s / np.sqrt(r)) for s, r in pairs]
            last += 1
        rows, cols = int(np.ceil(height / strides[layer])), int(np.ceil(width / strides[layer]))
        ys, xs = np.meshgrid((np.arange(rows) + spec.offset_y) / rows, (np.arange(cols) + spec.offset_x) / cols,
                             indexing="ij")
        wh = np.ones((len(sizes), 2)) if spec.fixed_anchor_size else np.asarray(sizes, dtype=np.float64)
        centres = np.repeat(np.stack([xs.ravel(), ys.ravel()], axis=1), len(sizes), axis=0)
        blocks.append(np.concatenate([centres, np.tile(wh, (rows * cols, 1))], axis=1))
        layer = last
    return np.concatenate(blocks, axis=0)


def _anchor_scale(spec: AnchorSpec, index: int) -> float:
    count = len(spec.strides)
    if count == 1:
        return (spec.min_scale + spec.max_scale) * 0.5
    return spec.min_scale + (spec.max_scale - spec.min_scale) * index / (count - 1.0)


def decode_boxes(raw: np.ndarray, anchors: np.ndarray, spec: BoxDecoding) -> Tuple[np.ndarray, np.ndarray]:
    """Raw regressors (A, num_coords) -> boxes (A, 4) x0, y0, x1, y1 and keypoints (A, K, 2) x, y, normalised."""
    raw = raw.astype(np.float64)
    box = raw[:, spec.box_coord_offset:spec.box_coord_offset + 4]
    if spec.reverse_output_order:
        x, y, w, h = box.T
    else:
        y, x, h, w = box.T
    ax, ay, aw, ah = anchors.T
    cx = x / spec.x_scale * aw + ax
    cy = y / spec.y_scale * ah + ay
    w, h = w / spec.w_scale, h / spec.h_scale
    if spec.apply_exponential_on_box_size:
        w, h = np.exp(w), np.exp(h)
    w, h = w * aw, h * ah
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    start = spec.keypoint_coord_offset
    kp = raw[:, start:start + spec.num_keypoints * spec.values_per_keypoint]
    kp = kp.reshape(len(raw), spec.num_keypoints, spec.values_per_keypoint)[:, :, :2]
    keypoints = np.empty_like(kp)
    keypoints[..., 0] = kp[..., 0] / spec.x_scale * aw[:, None] + ax[:, None]
    keypoints[..., 1] = kp[..., 1] / spec.y_scale * ah[:, None] + ay[:, None]
    return boxes, keypoints


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Indices of the boxes greedy non-maximum suppression keeps, by descending score.

    Hand-written because cv2.dnn.NMSBoxes is missing from the OpenCV 3.2 of the board's Debian 10; one
    vectorised IoU row per kept box.
    """
    order = np.argsort(-scores, kind="stable")
    areas = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    keep = []
    while order.size:
        best, rest = order[0], order[1:]
        keep.append(best)
        lo = np.maximum(boxes[best, :2], boxes[rest, :2])
        hi = np.minimum(boxes[best, 2:], boxes[rest, 2:])
        inter = np.prod(np.maximum(hi - lo, 0), axis=1)
        iou = inter / np.maximum(areas[best] + areas[rest] - inter, 1e-12)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


class Fit(NamedTuple):
    """Frame -> model input: input edge coordinate = frame edge coordinate * scale + offset, per axis (x, y)."""

    scale: np.ndarray
    offset: np.ndarray


def fit_to_input(image: np.ndarray, input_hw: Tuple[int, int], mode: str) -> Tuple[np.ndarray, Fit]:
    """Resize a frame into the model input (letterbox: aspect kept, centred, zero padding; or stretch)."""
    height, width = image.shape[:2]
    in_h, in_w = input_hw
    if mode == "stretch":
        new_w, new_h = in_w, in_h
    else:
        factor = min(in_w / float(width), in_h / float(height))
        new_w, new_h = max(1, int(round(width * factor))), max(1, int(round(height * factor)))
    shrink = new_w < width or new_h < height
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    left, top = (in_w - new_w) // 2, (in_h - new_h) // 2
    canvas = np.zeros((in_h, in_w) + image.shape[2:], dtype=image.dtype)
    canvas[top:top + new_h, left:left + new_w] = resized
    return canvas, Fit(np.array([new_w / float(width), new_h / float(height)]), np.array([left, top], float))


def to_image_px(points: np.ndarray, fit: Fit, input_hw: Tuple[int, int]) -> np.ndarray:
    """Points (..., 2) x, y normalised to the model input -> frame px (OpenCV centres at integers)."""
    size = np.array([input_hw[1], input_hw[0]], dtype=np.float64)
    return (points * size - fit.offset) / fit.scale - 0.5


class Detector:
    """Finds persons in BGR frames with one detector model; see the module docstring for the conventions."""

    def __init__(self, model: Model, spec: DetectorSpec, score_threshold: float = 0.5, nms_iou: float = 0.4):
        """`score_threshold` in [0, 1] keeps detections scoring at least it; `nms_iou` is the suppression IoU."""
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError("detector score_threshold %r must be in [0, 1] (detector.score_threshold)"
                             % score_threshold)
        if not 0.0 < nms_iou <= 1.0:
            raise ValueError("detector nms_iou %r must be in (0, 1] (detector.nms_iou)" % nms_iou)
        model.check_input_hw(spec.input.height, spec.input.width)
        self.model, self.spec = model, spec
        self.score_threshold, self.nms_iou = float(score_threshold), float(nms_iou)
        self.input_hw = (spec.input.height, spec.input.width)
        self._outputs = {key: model.output_name(ref) for key, ref in spec.outputs.items()}
        self._table = model.pixel_table(spec.input.value_range)
        self._anchors = None
        if spec.decoder == "anchors":
            self._anchors = generate_anchors(spec.anchors, self.input_hw)
            boxes = spec.decoding.num_boxes
            if len(self._anchors) != boxes:
                raise SpecError("model spec %s: its anchors make %d boxes but decoding.num_boxes is %d; fix the "
                                "anchors section" % (spec.name, len(self._anchors), boxes))
            sizes = {t.name: int(np.prod(t.shape)) for t in model.outputs}
            want = {"boxes": boxes * spec.decoding.num_coords, "scores": boxes}
            for key, size in want.items():
                if sizes[self._outputs[key]] != size:
                    raise ModelError("model %s output %s has %d values but spec %s expects %d (outputs.%s): use "
                                     "the spec written for this model" % (model.path, self._outputs[key],
                                                                          sizes[self._outputs[key]], spec.name,
                                                                          size, key))

    def detect(self, image: np.ndarray) -> Detections:
        """Persons in one HxWx3 uint8 BGR frame, best first."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
            raise ValueError("detector input must be an HxWx3 uint8 BGR frame, got %s %s"
                             % (image.dtype, image.shape))
        fitted, fit = fit_to_input(image, self.input_hw, self.spec.input.resize)
        if self.spec.input.colour == "rgb":
            fitted = fitted[..., ::-1]
        out = self.model.run(self._table[fitted])
        if self.spec.decoder == "postprocess":
            boxes, scores, keypoints = self._postprocess(out)
        else:
            boxes, scores, keypoints = self._anchor_decode(out)
        keep = nms(boxes, scores, self.nms_iou) if len(scores) else np.zeros(0, np.int64)
        boxes, scores, keypoints = boxes[keep], scores[keep], keypoints[keep]
        corners = to_image_px(boxes.reshape(-1, 2, 2), fit, self.input_hw).reshape(-1, 4)
        keypoints = to_image_px(keypoints, fit, self.input_hw)
        angles = np.zeros(len(corners))
        if self.spec.person_box.source == "keypoints":
            corners = self._box_from_keypoints(keypoints)
            person = self.spec.person_box
            angles = up_angle(keypoints[:, person.scale_keypoint] - keypoints[:, person.centre_keypoint])
        return Detections(corners, scores.astype(np.float64), keypoints, angles)

    def _postprocess(self, out):
        count = int(np.asarray(out[self._outputs["count"]]).ravel()[0])
        boxes = out[self._outputs["boxes"]].reshape(-1, 4)[:count].astype(np.float64)
        classes = out[self._outputs["classes"]].ravel()[:count]
        scores = out[self._outputs["scores"]].ravel()[:count].astype(np.float64)
        keep = (np.round(classes).astype(np.int64) == self.spec.person_class) & (scores >= self.score_threshold)
        ymin, xmin, ymax, xmax = boxes[keep].T
        return np.stack([xmin, ymin, xmax, ymax], axis=1), scores[keep], np.zeros((int(keep.sum()), 0, 2))

    def _anchor_decode(self, out):
        decoding = self.spec.decoding
        raw = out[self._outputs["boxes"]].reshape(-1, decoding.num_coords)
        logits = out[self._outputs["scores"]].reshape(-1).astype(np.float64)
        scores = logits
        if decoding.sigmoid_score:
            clip = decoding.score_clipping_thresh
            scores = 1.0 / (1.0 + np.exp(-np.clip(logits, -clip, clip)))
        keep = np.flatnonzero(scores >= self.score_threshold)
        boxes, keypoints = decode_boxes(raw[keep], self._anchors[keep], decoding)
        return boxes, scores[keep], keypoints

    def _box_from_keypoints(self, keypoints: np.ndarray) -> np.ndarray:
        centre = keypoints[:, self.spec.person_box.centre_keypoint]
        radius = np.linalg.norm(keypoints[:, self.spec.person_box.scale_keypoint] - centre, axis=1)[:, None]
        return np.concatenate([centre - radius, centre + radius], axis=1)
