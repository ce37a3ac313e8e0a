"""Tiny TFLite models built in the tests with the flatbuffers schema builders of the `tflite` package.

Building one skips the test where the builders or a TFLite interpreter are missing (the Python 3.7 run).

They are run by the real interpreter: an SSD ending in TFLite_Detection_PostProcess, a raw anchor SSD, a
1x1-convolution "heatmap" model (float or int8-quantised), and an Edge TPU-like model (one edgetpu-custom-op).
"""
import importlib

import numpy as np
import pytest
from edgepose.device.runtime import CPU_INTERPRETER_MODULES


def _missing() -> str:
    """Why tiny models cannot be built and run here, or "" when they can."""
    for name, fix in (("flatbuffers", "pip install flatbuffers"), ("tflite", "pip install tflite")):
        try:
            importlib.import_module(name)
        except ImportError:
            return "%s is not installed: %s (dev extra)" % (name, fix)
    for name in CPU_INTERPRETER_MODULES:
        try:
            importlib.import_module(name)
            return ""
        except ImportError:
            continue
    return "no TFLite interpreter (%s): pip install ai-edge-litert" % ", ".join(CPU_INTERPRETER_MODULES)


MISSING = _missing()
if not MISSING:
    import flatbuffers
    import tflite as tfl
    from flatbuffers import flexbuffers

TYPES = {np.dtype(np.float32): 0, np.dtype(np.int32): 2, np.dtype(np.uint8): 3, np.dtype(np.int8): 9}
RESHAPE, SPLIT_V, LOGISTIC, CONV_2D, CUSTOM = 22, 102, 14, 3, 32


def _vector(b, start, values, kind):
    start(b, len(values))
    for v in reversed(values):
        getattr(b, "Prepend" + kind)(v)
    return b.EndVector()


class ModelBuilder:
    """Collects tensors, buffers and operators of one subgraph, then writes the TFL3 flatbuffer."""

    def __init__(self):
        if MISSING:
            pytest.skip(MISSING)
        self.tensors, self.buffers, self.ops, self.opcodes = [], [b""], [], []

    def tensor(self, name, shape, dtype=np.float32, data=None, scale=None, zero_point=None, axis=0):
        buffer = 0
        if data is not None:
            self.buffers.append(np.ascontiguousarray(data, dtype=dtype).tobytes())
            buffer = len(self.buffers) - 1
        self.tensors.append((name, list(shape), np.dtype(dtype), buffer, scale, zero_point, axis))
        return len(self.tensors) - 1

    def op(self, inputs, outputs, builtin=None, custom=None, options=None, custom_options=None):
        key = (builtin, custom)
        if key not in self.opcodes:
            self.opcodes.append(key)
        self.ops.append((self.opcodes.index(key), inputs, outputs, options, custom_options))

    def build(self, inputs, outputs):
        b = flatbuffers.Builder(1024)
        buffers = []
        for data in self.buffers:
            vec = b.CreateByteVector(data) if data else None
            tfl.BufferStart(b)
            if vec is not None:
                tfl.BufferAddData(b, vec)
            buffers.append(tfl.BufferEnd(b))
        tensors = []
        for name, shape, dtype, buffer, scale, zero_point, axis in self.tensors:
            name_off = b.CreateString(name)
            shape_off = _vector(b, tfl.TensorStartShapeVector, shape, "Int32")
            quant = None
            if scale is not None:
                scales = np.atleast_1d(np.asarray(scale, dtype=np.float32)).tolist()
                zps = np.atleast_1d(np.asarray(zero_point, dtype=np.int64)).tolist()
                scale_off = _vector(b, tfl.QuantizationParametersStartScaleVector, scales, "Float32")
                zp_off = _vector(b, tfl.QuantizationParametersStartZeroPointVector, zps, "Int64")
                tfl.QuantizationParametersStart(b)
                tfl.QuantizationParametersAddScale(b, scale_off)
                tfl.QuantizationParametersAddZeroPoint(b, zp_off)
                tfl.QuantizationParametersAddQuantizedDimension(b, axis)
                quant = tfl.QuantizationParametersEnd(b)
            tfl.TensorStart(b)
            tfl.TensorAddShape(b, shape_off)
            tfl.TensorAddType(b, TYPES[dtype])
            tfl.TensorAddBuffer(b, buffer)
            tfl.TensorAddName(b, name_off)
            if quant is not None:
                tfl.TensorAddQuantization(b, quant)
            tensors.append(tfl.TensorEnd(b))
        ops = []
        for opcode, op_in, op_out, options, custom_options in self.ops:
            in_off = _vector(b, tfl.OperatorStartInputsVector, op_in, "Int32")
            out_off = _vector(b, tfl.OperatorStartOutputsVector, op_out, "Int32")
            opt = (options[0], options[1](b)) if options else None
            custom_off = b.CreateByteVector(custom_options) if custom_options is not None else None
            tfl.OperatorStart(b)
            tfl.OperatorAddOpcodeIndex(b, opcode)
            tfl.OperatorAddInputs(b, in_off)
            tfl.OperatorAddOutputs(b, out_off)
            if opt:
                tfl.OperatorAddBuiltinOptionsType(b, opt[0])
                tfl.OperatorAddBuiltinOptions(b, opt[1])
            if custom_off is not None:
                tfl.OperatorAddCustomOptions(b, custom_off)
            ops.append(tfl.OperatorEnd(b))
        codes = []
        for builtin, custom in self.opcodes:
            custom_off = b.CreateString(custom) if custom else None
            tfl.OperatorCodeStart(b)
            code = CUSTOM if custom else builtin
            tfl.OperatorCodeAddDeprecatedBuiltinCode(b, min(code, 127))
            tfl.OperatorCodeAddBuiltinCode(b, code)
            tfl.OperatorCodeAddVersion(b, 1)
            if custom_off is not None:
                tfl.OperatorCodeAddCustomCode(b, custom_off)
            codes.append(tfl.OperatorCodeEnd(b))
        tensors_off = _vector_of_offsets(b, tfl.SubGraphStartTensorsVector, tensors)
        ops_off = _vector_of_offsets(b, tfl.SubGraphStartOperatorsVector, ops)
        in_off = _vector(b, tfl.SubGraphStartInputsVector, inputs, "Int32")
        out_off = _vector(b, tfl.SubGraphStartOutputsVector, outputs, "Int32")
        tfl.SubGraphStart(b)
        tfl.SubGraphAddTensors(b, tensors_off)
        tfl.SubGraphAddOperators(b, ops_off)
        tfl.SubGraphAddInputs(b, in_off)
        tfl.SubGraphAddOutputs(b, out_off)
        subgraph = tfl.SubGraphEnd(b)
        codes_off = _vector_of_offsets(b, tfl.ModelStartOperatorCodesVector, codes)
        subgraphs_off = _vector_of_offsets(b, tfl.ModelStartSubgraphsVector, [subgraph])
        buffers_off = _vector_of_offsets(b, tfl.ModelStartBuffersVector, buffers)
        tfl.ModelStart(b)
        tfl.ModelAddVersion(b, 3)
        tfl.ModelAddOperatorCodes(b, codes_off)
        tfl.ModelAddSubgraphs(b, subgraphs_off)
        tfl.ModelAddBuffers(b, buffers_off)
        b.Finish(tfl.ModelEnd(b), file_identifier=b"TFL3")
        return bytes(b.Output())


def _vector_of_offsets(b, start, offsets):
    start(b, len(offsets))
    for off in reversed(offsets):
        b.PrependUOffsetTRelative(off)
    return b.EndVector()


def _split_v(m, source, sizes, axis, names, shapes):
    """SPLIT_V of `source` along `axis` into tensors of `sizes`; returns their indices."""
    size_t = m.tensor(names[0] + "/sizes", [len(sizes)], np.int32, np.asarray(sizes, np.int32))
    axis_t = m.tensor(names[0] + "/axis", [], np.int32, np.asarray(axis, np.int32))
    outs = [m.tensor(n, s) for n, s in zip(names, shapes)]

    def options(b):
        tfl.SplitVOptionsStart(b)
        tfl.SplitVOptionsAddNumSplits(b, len(sizes))
        return tfl.SplitVOptionsEnd(b)

    m.op([source, size_t, axis_t], outs, builtin=SPLIT_V, options=(tfl.BuiltinOptions.SplitVOptions, options))
    return outs


def _reshape(m, source, shape, name):
    shape_t = m.tensor(name + "/shape", [len(shape)], np.int32, np.asarray(shape, np.int32))
    out = m.tensor(name, shape)
    m.op([source, shape_t], [out], builtin=RESHAPE)
    return out


def raw_ssd_model(input_hw, num_anchors, num_coords):
    """Image (1, H, W, 3) float, reshaped to (1, A, num_coords + 1) and split into regressors and logits."""
    m = ModelBuilder()
    image = m.tensor("image", [1, input_hw[0], input_hw[1], 3])
    flat = _reshape(m, image, [1, num_anchors, num_coords + 1], "flat")
    outs = _split_v(m, flat, [num_coords, 1], 2, ["regressors", "classificators"],
                    [[1, num_anchors, num_coords], [1, num_anchors, 1]])
    return m.build([image], outs)


def postprocess_ssd_model(input_hw, anchors_yxhw, num_classes, scales, max_detections=5, iou=0.5, min_score=0.3):
    """Image (1, H, W, 3) float -> box encodings (1, A, 4) and class logits (1, A, C + 1) -> LOGISTIC ->
    TFLite_Detection_PostProcess (fast NMS) -> boxes, classes, scores, count."""
    num_anchors = len(anchors_yxhw)
    m = ModelBuilder()
    image = m.tensor("image", [1, input_hw[0], input_hw[1], 3])
    flat = _reshape(m, image, [1, num_anchors, 4 + num_classes + 1], "flat")
    encodings, logits = _split_v(m, flat, [4, num_classes + 1], 2, ["encodings", "logits"],
                                 [[1, num_anchors, 4], [1, num_anchors, num_classes + 1]])
    scores = m.tensor("class_scores", [1, num_anchors, num_classes + 1])
    m.op([logits], [scores], builtin=LOGISTIC)
    anchors = m.tensor("anchors", [num_anchors, 4], np.float32, np.asarray(anchors_yxhw, np.float32))
    outs = [m.tensor("detection_boxes", [1, max_detections, 4]), m.tensor("detection_classes", [1, max_detections]),
            m.tensor("detection_scores", [1, max_detections]), m.tensor("num_detections", [1])]
    y_scale, x_scale, h_scale, w_scale = scales
    options = flexbuffers.Dumps({
        "max_detections": max_detections, "max_classes_per_detection": 1, "detections_per_class": 100,
        "use_regular_nms": False, "nms_score_threshold": min_score, "nms_iou_threshold": iou,
        "num_classes": num_classes, "y_scale": y_scale, "x_scale": x_scale, "h_scale": h_scale,
        "w_scale": w_scale,
    })
    m.op([encodings, scores, anchors], outs, custom="TFLite_Detection_PostProcess", custom_options=bytes(options))
    return m.build([image], outs)


def conv_heatmap_model(input_hw, weights, bias, stride, quant=None, dtype=np.int8):
    """(1, H, W, 3) -> 1x1 CONV_2D with `stride` -> heatmaps (1, H/stride, W/stride, C), named "heatmaps".

    quant=None builds a float model with float `weights` (C, 3) and `bias` (C,). Otherwise quant =
    (input scale, input zero point, weight scale, weight zero point, output scale, output zero point),
    `weights` and `bias` are the `dtype` / int32 values, and input and output are `dtype` (int8 or uint8).
    """
    channels = len(bias)
    out_hw = [-(-input_hw[0] // stride), -(-input_hw[1] // stride)]
    m = ModelBuilder()
    if quant is None:
        image = m.tensor("image", [1, input_hw[0], input_hw[1], 3])
        w = m.tensor("weights", [channels, 1, 1, 3], np.float32, np.asarray(weights).reshape(channels, 1, 1, 3))
        bt = m.tensor("bias", [channels], np.float32, bias)
        out = m.tensor("heatmaps", [1] + out_hw + [channels])
    else:
        in_scale, in_zp, w_scale, w_zp, out_scale, out_zp = quant
        image = m.tensor("image", [1, input_hw[0], input_hw[1], 3], dtype, scale=in_scale, zero_point=in_zp)
        w = m.tensor("weights", [channels, 1, 1, 3], dtype, np.asarray(weights).reshape(channels, 1, 1, 3),
                     scale=w_scale, zero_point=w_zp)
        bt = m.tensor("bias", [channels], np.int32, bias, scale=in_scale * w_scale, zero_point=0)
        out = m.tensor("heatmaps", [1] + out_hw + [channels], dtype, scale=out_scale, zero_point=out_zp)

    def options(b):
        tfl.Conv2DOptionsStart(b)
        tfl.Conv2DOptionsAddPadding(b, tfl.Padding.SAME)
        tfl.Conv2DOptionsAddStrideW(b, stride)
        tfl.Conv2DOptionsAddStrideH(b, stride)
        return tfl.Conv2DOptionsEnd(b)

    m.op([image, w, bt], [out], builtin=CONV_2D, options=(tfl.BuiltinOptions.Conv2DOptions, options))
    return m.build([image], [out])


# Quantised 1x1 conv (int8; uint8 is the same with every zero point shifted by 128): input real = pixel / 255,
# weights (q - zp) * 0.01, output (q - zp) / 64.
IN_SCALE, IN_ZP, W_SCALE, OUT_SCALE, OUT_ZP = 1 / 255.0, -128, 0.01, 1 / 64.0, -100
WEIGHTS_Q = np.array([[100, 0, 0], [0, 50, 0], [0, 0, -80], [30, 30, 30], [-20, 60, 10]], np.int8)
BIAS_Q = np.array([0, 255, -510, 100, 0], np.int32)  # in units of IN_SCALE * W_SCALE


def quantised_heatmap_model(input_hw, dtype=np.int8, stride=2):
    """The quantised conv heatmap model with the constants above: 5 heatmap channels at 1 / stride resolution."""
    shift = 128 if dtype == np.uint8 else 0
    quant = (IN_SCALE, IN_ZP + shift, W_SCALE, shift, OUT_SCALE, OUT_ZP + shift)
    weights = (WEIGHTS_Q.astype(np.int64) + shift).astype(dtype)
    return conv_heatmap_model(input_hw, weights, BIAS_Q, stride, quant=quant, dtype=dtype)


def quantised_heatmap_reference(real_input, stride=2):
    """Float reference of quantised_heatmap_model for real input (..., H, W, 3), clipped to its output range."""
    sampled = real_input[..., ::stride, ::stride, :].astype(np.float64)
    out = sampled @ (WEIGHTS_Q.astype(np.float64) * W_SCALE).T + BIAS_Q * IN_SCALE * W_SCALE
    return np.clip(out, (-128 - OUT_ZP) * OUT_SCALE, (127 - OUT_ZP) * OUT_SCALE)


def edgetpu_like_model(input_hw):
    """A model whose graph is one `edgetpu-custom-op`, as edgetpu_compiler writes them."""
    m = ModelBuilder()
    image = m.tensor("image", [1, input_hw[0], input_hw[1], 3], np.uint8, scale=1 / 255.0, zero_point=0)
    out = m.tensor("out", [1, 10], np.uint8, scale=1 / 255.0, zero_point=0)
    m.op([image], [out], custom="edgetpu-custom-op", custom_options=b"\x00" * 8)
    return m.build([image], [out])


def write(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    return str(path)
