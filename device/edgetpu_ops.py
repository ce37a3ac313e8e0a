"""`edgepose models ops`: which operators of a TFLite model the Edge TPU runs, and which fall back to the CPU.

The table is Coral's list of operations the Edge TPU supports, with their documented limits, typed from
"TensorFlow models on the Edge TPU", section "Supported operations" (coral.ai/docs/edgetpu/models-intro,
Edge TPU compiler 16 / runtime 14+). Besides the op being listed, `edgetpu_compiler` maps an op only when its
tensors are 8-bit quantised (int8/uint8) with static shapes, and it maps one graph prefix: at the first op it
cannot map, it stops, and every op after it runs on the CPU, even the supported ones (the compiler's log says
"Operation is otherwise supported, but not mapped due to some unspecified limitation"). So the report gives
per op type the count, whether the Edge TPU supports it and whether its tensors are quantised, and the index
of the first op that ends the mapped prefix. Only `edgetpu_compiler` knows for sure (the shape limits of
the table are not checked here); this says what will fall back before that compiler is at hand.

Reading a model needs the `tflite` package (flatbuffer readers; the dev extra), not an interpreter.
"""
import collections
from typing import Dict, List, NamedTuple, Optional

SOURCE = "coral.ai/docs/edgetpu/models-intro, 'Supported operations' (Edge TPU compiler 16, runtime 14+)"

# TFLite builtin op name -> documented limitation ("" where none).
EDGETPU_OPS: Dict[str, str] = {
    "ADD": "",
    "AVERAGE_POOL_2D": "no fused activation function",
    "CONCATENATION": "no fused activation; a constant input must be all zeros with only 2 inputs",
    "CONV_2D": "",
    "DEPTHWISE_CONV_2D": "dilated convolution only with compiler 2.1+",
    "EXPAND_DIMS": "runtime 13+",
    "FULLY_CONNECTED": "default weight format only; output tensor one-dimensional",
    "L2_NORMALIZATION": "",
    "LOGISTIC": "",
    "LSTM": "unidirectional only",
    "MAXIMUM": "",
    "MAX_POOL_2D": "no fused activation function",
    "MEAN": "reduction along x and/or y only",
    "MINIMUM": "",
    "MUL": "",
    "PACK": "not along the batch dimension",
    "PAD": "padding along x and/or y only",
    "PRELU": "alpha must be constant, one-dimensional or of the input's shape",
    "QUANTIZE": "runtime 14+",
    "REDUCE_MAX": "runtime 14+",
    "REDUCE_MIN": "runtime 14+",
    "RELU": "",
    "RELU6": "",
    "RELU_N1_TO_1": "",
    "RESHAPE": "some reshapes of large tensors are not mapped",
    "RESIZE_BILINEAR": "3-D input and output; may not be mapped for some sizes (precision)",
    "RESIZE_NEAREST_NEIGHBOR": "3-D input and output; may not be mapped for some sizes (precision)",
    "RSQRT": "runtime 14+",
    "SLICE": "",
    "SOFTMAX": "1-D input of at most 16000 elements",
    "SPACE_TO_DEPTH": "",
    "SPLIT": "not along the batch dimension",
    "SQUARED_DIFFERENCE": "runtime 14+",
    "SQUEEZE": "runtime 14+",
    "STRIDED_SLICE": "all strides 1; no ellipsis or new-axis masks",
    "SUB": "",
    "SUM": "runtime 14+",
    "TANH": "",
    "TRANSPOSE": "runtime 14+",
    "TRANSPOSE_CONV": "",
}
EDGETPU_CUSTOM_OP = "edgetpu-custom-op"
_QUANTISED_TYPES = ("INT8", "UINT8")
_FIX_TFLITE = "pip install tflite (dev extra)"


class OpCoverage(NamedTuple):
    op: str
    count: int
    supported: bool      # listed by Coral
    quantised: int       # how many of them have 8-bit input and output tensors
    limitation: str

    @property
    def edgetpu(self) -> bool:
        """Whether these ops can be mapped: listed and all quantised."""
        return self.supported and self.quantised == self.count


class OpsReport(NamedTuple):
    path: str
    ops: List[OpCoverage]
    total: int
    first_cpu_op: Optional[int]   # index of the first op the Edge TPU cannot take (ends the mapped prefix)
    first_cpu_op_name: Optional[str]
    compiled: bool                # already compiled: holds the edgetpu-custom-op

    @property
    def mapped_prefix(self) -> int:
        """How many ops, from the graph's start, the compiler can map at most."""
        return self.total if self.first_cpu_op is None else self.first_cpu_op


def _names(module, enum: str) -> Dict[int, str]:
    return {value: key for key, value in vars(getattr(module, enum)).items() if not key.startswith("_")}


def op_report(path: str) -> OpsReport:
    """The Edge TPU coverage of the model at `path` (main subgraph); ValueError naming the file when it
    cannot be read."""
    try:
        import tflite
    except ImportError as exc:
        raise ValueError("reading the ops of %s needs the tflite package (%s): %s" % (path, exc, _FIX_TFLITE))
    with open(path, "rb") as f:
        content = f.read()
    if len(content) < 8 or content[4:8] != b"TFL3":
        raise ValueError("%s is not a TFLite flatbuffer (bytes 4..8 are %r): give a .tflite model" % (path, content[4:8]))
    model = tflite.Model.GetRootAsModel(content, 0)
    if model.SubgraphsLength() < 1:
        raise ValueError("%s has no subgraph: the file is not a usable model" % path)
    ops_by_code, types = _names(tflite, "BuiltinOperator"), _names(tflite, "TensorType")
    graph = model.Subgraphs(0)
    counts, quantised = collections.Counter(), collections.Counter()  # type: ignore[var-annotated]
    order, first, compiled = [], None, False
    # Activations: graph inputs and op outputs; the rest are constants (weights, biases: int32 is right there).
    activations = set(graph.InputsAsNumpy().tolist()) | {
        int(i) for k in range(graph.OperatorsLength()) for i in graph.Operators(k).OutputsAsNumpy()}
    for index in range(graph.OperatorsLength()):
        op = graph.Operators(index)
        code = model.OperatorCodes(op.OpcodeIndex())
        builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
        name = ops_by_code.get(builtin, "BUILTIN_%d" % builtin)
        if name == "CUSTOM":
            name = (code.CustomCode() or b"").decode() or "CUSTOM"
        compiled = compiled or name == EDGETPU_CUSTOM_OP
        tensors = [int(i) for i in list(op.InputsAsNumpy()) + list(op.OutputsAsNumpy()) if i in activations]
        eight_bit = all(types.get(graph.Tensors(i).Type()) in _QUANTISED_TYPES for i in tensors)
        if name not in counts:
            order.append(name)
        counts[name] += 1
        quantised[name] += int(eight_bit)
        if first is None and not ((name in EDGETPU_OPS and eight_bit) or name == EDGETPU_CUSTOM_OP):
            first = index
    ops = [OpCoverage(name, counts[name], name in EDGETPU_OPS or name == EDGETPU_CUSTOM_OP, quantised[name],
                      EDGETPU_OPS.get(name, "runs on the Edge TPU" if name == EDGETPU_CUSTOM_OP else
                                      "not supported: runs on the CPU")) for name in order]
    return OpsReport(path, ops, graph.OperatorsLength(), first,
                     None if first is None else _op_name_at(model, graph, first, ops_by_code), compiled)


def _op_name_at(model, graph, index: int, ops_by_code: Dict[int, str]) -> str:
    code = model.OperatorCodes(graph.Operators(index).OpcodeIndex())
    return ops_by_code.get(max(code.BuiltinCode(), code.DeprecatedBuiltinCode()), "?")
