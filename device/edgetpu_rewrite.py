"""Rewrite the ops the Edge TPU cannot run into equivalent ones it can, before int8 quantisation.

The detector (mediapipe's pose_detection) upsamples its feature maps with DEPTH_TO_SPACE, which is neither
an Edge TPU op (Coral's supported-operations list) nor one that ai-edge-quantizer quantises: it leaves the op
in float between a DEQUANTIZE and a QUANTIZE, and `edgetpu_compiler` stops mapping there, so the rest of the
detector would run on the CPU. DEPTH_TO_SPACE with block b is pure data movement and is written here with
ops of both lists, exactly (the same values in the same places, float or int8):

    x (1, H, W, b*b*C)  --SPLIT axis 3 into b-->  b x (1, H, W, b*C)     (row dh of each output block)
    each --RESHAPE--> (1, H, b*W, C)                                       (its b columns side by side)
    --CONCATENATION axis 2--> (1, H, b*b*W, C)  --RESHAPE--> (1, b*H, b*W, C)

since DEPTH_TO_SPACE puts input channel (dh*b + dw)*C + c of pixel (h, w) at output pixel (h*b + dh,
w*b + dw), channel c. No TRANSPOSE (which edgetpu_compiler 16 often leaves unmapped) and no weights (a
one-hot TRANSPOSE_CONV would add 1.3 M parameters for the detector's first upsampling).

Reads and writes models with ai-edge-litert's flatbuffer tools (the quantize extra): a workstation step.
"""
from typing import Any, List

import numpy as np

REWRITTEN_OP = "DEPTH_TO_SPACE"


def _schema() -> Any:
    from ai_edge_litert import schema_py_generated
    from ai_edge_litert.tools import flatbuffer_utils

    return schema_py_generated, flatbuffer_utils


def _opcode(model: Any, schema: Any, builtin: int) -> int:
    """Index of the operator code of `builtin` in `model`, added when the model has none."""
    for index, code in enumerate(model.operatorCodes):
        if max(code.builtinCode, code.deprecatedBuiltinCode) == builtin:
            return index
    code = schema.OperatorCodeT()
    code.builtinCode, code.deprecatedBuiltinCode, code.version = builtin, min(builtin, 127), 1
    model.operatorCodes.append(code)
    return len(model.operatorCodes) - 1


def _tensor(model: Any, graph: Any, schema: Any, name: str, shape: List[int], data: Any = None) -> int:
    """Append a float32 activation (or an int32 constant when `data` is given) and return its index."""
    tensor = schema.TensorT()
    tensor.name, tensor.shape = name, list(shape)
    tensor.type = schema.TensorType.FLOAT32 if data is None else schema.TensorType.INT32
    tensor.buffer = 0
    if data is not None:
        buffer = schema.BufferT()
        buffer.data = np.frombuffer(np.ascontiguousarray(data, dtype=np.int32).tobytes(), dtype=np.uint8)
        model.buffers.append(buffer)
        tensor.buffer = len(model.buffers) - 1
    graph.tensors.append(tensor)
    return len(graph.tensors) - 1


def _op(schema: Any, opcode: int, inputs: List[int], outputs: List[int], kind: int, options: Any) -> Any:
    op = schema.OperatorT()
    op.opcodeIndex, op.inputs, op.outputs = opcode, list(inputs), list(outputs)
    op.builtinOptionsType, op.builtinOptions = kind, options
    return op


def _reshape(model: Any, graph: Any, schema: Any, source: int, target: int, shape: List[int]) -> Any:
    options = schema.ReshapeOptionsT()
    options.newShape = list(shape)
    constant = _tensor(model, graph, schema, "%s/shape" % tensor_name(graph, target), [len(shape)], shape)
    return _op(schema, _opcode(model, schema, schema.BuiltinOperator.RESHAPE), [source, constant], [target],
               schema.BuiltinOptions.ReshapeOptions, options)


def tensor_name(graph: Any, index: int) -> str:
    """The name of tensor `index` of `graph` (an object-API SubGraphT) as text."""
    name = graph.tensors[index].name
    return name.decode() if isinstance(name, bytes) else str(name)


def depth_to_space_ops(model: Any, graph: Any, schema: Any, op: Any) -> List[Any]:
    """The SPLIT / RESHAPE / CONCATENATION / RESHAPE ops computing the DEPTH_TO_SPACE `op` (module docstring)
    into its own output tensor, their new tensors appended to `graph`."""
    block = int(op.builtinOptions.blockSize)
    source, target = int(op.inputs[0]), int(op.outputs[0])
    batch, height, width, depth = (int(v) for v in graph.tensors[source].shape)
    channels = depth // (block * block)
    stem = tensor_name(graph, target) + "/depth_to_space"
    axis = _tensor(model, graph, schema, stem + "/split_axis", [], np.array(3))
    rows = [_tensor(model, graph, schema, "%s/row%d" % (stem, r), [batch, height, width, block * channels])
            for r in range(block)]
    split = schema.SplitOptionsT()
    split.numSplits = block
    ops = [_op(schema, _opcode(model, schema, schema.BuiltinOperator.SPLIT), [axis, source], rows,
               schema.BuiltinOptions.SplitOptions, split)]
    wide = []
    for r, row in enumerate(rows):
        wide.append(_tensor(model, graph, schema, "%s/row%d_wide" % (stem, r), [batch, height, block * width, channels]))
        ops.append(_reshape(model, graph, schema, row, wide[-1], [batch, height, block * width, channels]))
    joined = _tensor(model, graph, schema, stem + "/rows", [batch, height, block * block * width, channels])
    concat = schema.ConcatenationOptionsT()
    concat.axis, concat.fusedActivationFunction = 2, schema.ActivationFunctionType.NONE
    ops.append(_op(schema, _opcode(model, schema, schema.BuiltinOperator.CONCATENATION), wide, [joined],
                   schema.BuiltinOptions.ConcatenationOptions, concat))
    ops.append(_reshape(model, graph, schema, joined, target, [batch, block * height, block * width, channels]))
    return ops


def rewrite_depth_to_space(path: str, out_path: str) -> int:
    """Write the model at `path` with every DEPTH_TO_SPACE (block >= 2, 4-D float input) replaced by the
    equivalent ops of the module docstring, in place in the op order; returns how many were replaced."""
    schema, flatbuffer_utils = _schema()
    model = flatbuffer_utils.read_model(path)
    graph = model.subgraphs[0]
    kept, replaced = [], 0
    for op in graph.operators:
        if flatbuffer_utils.opcode_to_name(model, op.opcodeIndex) == REWRITTEN_OP \
                and len(graph.tensors[int(op.inputs[0])].shape) == 4 and int(op.builtinOptions.blockSize) >= 2 \
                and graph.tensors[int(op.inputs[0])].type == schema.TensorType.FLOAT32:
            kept.extend(depth_to_space_ops(model, graph, schema, op))
            replaced += 1
        else:
            kept.append(op)
    graph.operators = kept
    flatbuffer_utils.write_model(model, out_path)
    return replaced
