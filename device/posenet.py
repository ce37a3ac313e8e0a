"""Pose net: a batch of person crops in, COCO-17 heatmaps out.

Crops come from the crop warp (`device/crops.py` `preprocess`) as model input tensors (N, H, W, 3): already
in the model's colour order, value range and dtype, which `PoseNet` tells the warp (`pixel_range`, `rgb`,
`input_quant`). Input of another dtype is taken as real values and quantised with the input tensor's own
parameters. The model runs once per crop (Edge TPU models have batch 1). The heatmap output named by the spec
is dequantised, passed through its activation, and its channels are mapped onto COCO-17 by the spec's channel
map; joints the model lacks get an all-zero map (confidence 0 = absent).

Heatmap values: mediapipe's `pose_landmark_full.tflite` output `Identity_3` (1, 64, 64, 39) holds logits, not
probabilities: on the astronaut photo they span about -39 .. +3.8 with a median near -8, so its spec says
`activation: sigmoid` (mediapipe's RefineLandmarksFromHeatmapCalculator applies the same sigmoid). Its first
33 channels are the BlazePose landmarks, the last 6 auxiliary points; the spec maps them with layout
`blazepose33`. COCO models that end in a sigmoid or give [0, 1] maps use `activation: none`.

Where the cells sit: `input_from_heatmap` is the (2, 3) map heatmap px -> input px of the spec (`stride`,
`offset_px`; see `device/model_spec.py`), which the crop's input -> image map continues to image px.
`run_with_regression` also gives the model's own joint coordinates where the spec names them (the check of
that map, `device/model_check.py`).
"""
from typing import Optional, Tuple

import numpy as np
from edgepose.device.model_spec import PoseSpec
from edgepose.device.runtime import Model, ModelError


class PoseNet:
    """Runs one pose model over crops; `run(crops) -> heatmaps (N, Hh, Wh, 17)` float32 in [0, 1]."""

    def __init__(self, model: Model, spec: PoseSpec):
        model.check_input_hw(spec.input.height, spec.input.width)
        self.model, self.spec = model, spec
        self.input_hw = (spec.input.height, spec.input.width)
        self._output = model.output_name(spec.heatmap_output)
        shape = next(t.shape for t in model.outputs if t.name == self._output)
        if len(shape) != 4 or shape[0] != 1:
            raise ModelError("model %s output %s has shape %s, not a (1, H, W, C) heatmap: fix heatmap.output in "
                             "the model spec" % (model.path, self._output, shape))
        self.heatmap_hw = (int(shape[1]), int(shape[2]))  # heatmap rows, columns
        channels = np.asarray(spec.channels, dtype=np.int64)
        if channels.max() >= shape[3]:
            raise ModelError("model spec %s maps a joint to heatmap channel %d but %s has %d channels: fix "
                             "heatmap.channels or heatmap.layout" % (spec.name, channels.max(), self._output, shape[3]))
        self._channels = np.maximum(channels, 0)
        self._absent = channels < 0
        self.input_from_heatmap = heatmap_to_input(spec, self.input_hw, self.heatmap_hw)
        self._regression = None if spec.regression is None else model.output_name(spec.regression.output)
        if self._regression is not None:
            size = int(np.prod(next(t.shape for t in model.outputs if t.name == self._regression)))
            if size != shape[3] * spec.regression.values_per_joint:
                raise ModelError("model %s output %s has %d values, not %d channels x %d (regression.values_per_joint):"
                                 " fix regression in the model spec" % (model.path, self._regression, size, shape[3],
                                                                        spec.regression.values_per_joint))
        self.pixel_range = spec.input.value_range  # real input values of pixels 0 and 255
        self.rgb = spec.input.colour == "rgb"
        info = model.input
        self.input_quant = (info.scale, info.zero_point, info.dtype.type) if info.quantised else None

    def run(self, crops: np.ndarray) -> np.ndarray:
        """Heatmaps (N, Hh, Wh, 17) float32 for input tensors (N, H, W, 3) (see the module docstring)."""
        return self.run_with_regression(crops)[0]

    def run_with_regression(self, crops: np.ndarray) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """Heatmaps as `run` gives them and, when the spec names a regression output, the model's own joints
        (N, 17, 2) in input px (NaN where the model has no such joint), else None."""
        crops = np.asarray(crops)
        if crops.ndim != 4 or crops.shape[1:3] != self.input_hw:
            raise ModelError("pose net %s takes crops (N, %d, %d, 3), got %s: warp the crops to the model input"
                             % (self.model.path, self.input_hw[0], self.input_hw[1], crops.shape))
        heatmaps = np.empty((len(crops),) + self.heatmap_hw + (len(self._channels),), dtype=np.float32)
        regression = None if self._regression is None else np.empty((len(crops), len(self._channels), 2))
        for i, crop in enumerate(crops):
            out = self.model.run(crop)
            heatmaps[i] = out[self._output][0][..., self._channels]
            if regression is not None:
                values = out[self._regression].reshape(-1, self.spec.regression.values_per_joint)
                regression[i] = values[self._channels, :2] + self.spec.regression.offset_px
        if self.spec.activation == "sigmoid":
            heatmaps = 1.0 / (1.0 + np.exp(-np.clip(heatmaps, -80.0, 80.0)))  # float32 exp overflows past 88
        heatmaps[..., self._absent] = 0.0
        if regression is not None:
            regression[:, self._absent] = np.nan
        return heatmaps, regression


def heatmap_to_input(spec: PoseSpec, input_hw: Tuple[int, int], heatmap_hw: Tuple[int, int]) -> np.ndarray:
    """The (2, 3) map heatmap px -> input px of a pose spec: input px = stride k + offset per axis, stride
    (default input size / heatmap size) and offset (default (stride - 1) / 2: the cell's centre) from it."""
    stride = np.divide(input_hw[::-1], heatmap_hw[::-1], dtype=np.float64)  # x, y
    if spec.heatmap_stride is not None:
        stride[:] = spec.heatmap_stride
    offset = (stride - 1.0) / 2.0 if spec.heatmap_offset_px is None else np.full(2, spec.heatmap_offset_px)
    return np.array([[stride[0], 0.0, offset[0]], [0.0, stride[1], offset[1]]])
