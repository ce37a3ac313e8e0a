"""`edgepose models quantize`: full-integer (int8) copies of the fetched float models, calibrated on real crops.

The Edge TPU runs only full-integer models compiled by `edgetpu_compiler`, so this is the step before it
(tools/compile-edgetpu.sh). The quantiser is Google's `ai-edge-quantizer` (static int8 weights and
activations, min/max calibration; the `quantize` extra installs it, a workstation tool, never on the board).

The mediapipe models keep their weights as float16 (DEQUANTIZE ops) and some as sparse tensors (DENSIFY),
which the quantiser cannot quantise (their biases are computed, not constant). So first `fold_constants`
runs the float model once with every tensor kept and turns the outputs of those ops into plain float32
constants; the graph it writes computes the same function.

Calibration inputs are what the sensor feeds each net: for the detector, frames letterboxed by its own
input path (`detector.fit_to_input`, the spec's colour order and range); for the pose net, crops warped by
`crops.preprocess` around the float detector's best person, turned by its angle, as `edgepose models check`
makes them. The int8 model takes an int8 input and gives int8 outputs (an output the quantiser leaves in
float is renamed `NAME_dequant`; the int8 spec names what is there); `runtime.Model` handles both.
"""
import os
import tempfile
from typing import Any, Callable, Dict, Iterable, List, NamedTuple, Sequence

import numpy as np

from . import crops as cropping
from .detector import Detector, fit_to_input
from .posenet import PoseNet

FOLDED_OPS = ("DEQUANTIZE", "DENSIFY")  # ops on constants that the quantiser cannot see through
SIGNATURE = "serving_default"
INT8_SUFFIX = "_int8.tflite"
# ai-edge-quantizer's AlgorithmName values: min/max ranges, or weight ranges chosen to minimise the error.
ALGORITHMS = {"min_max": "min_max_uniform_quantize", "mse": "MSE", "octav": "OCTAV"}
FIX_INSTALL = "pip install -e '.[quantize]' (ai-edge-quantizer, a workstation tool)"


class QuantizeError(RuntimeError):
    """Quantisation could not run; the message says why and what to do."""


class QuantizedModel(NamedTuple):
    role: str
    float_path: str
    path: str
    spec: str
    calibration_inputs: int
    seconds: float


def int8_name(float_file: str) -> str:
    """`pose_landmark_full.tflite` -> `pose_landmark_full_int8.tflite`."""
    return float_file[:-len(".tflite")] + INT8_SUFFIX if float_file.endswith(".tflite") else float_file + INT8_SUFFIX


def _schema() -> Any:
    try:
        from ai_edge_litert import schema_py_generated
        from ai_edge_litert.tools import flatbuffer_utils
    except ImportError as exc:
        raise QuantizeError("the LiteRT flatbuffer tools are missing (%s): %s" % (exc, FIX_INSTALL)) from exc
    return schema_py_generated, flatbuffer_utils


def fold_constants(float_path: str, out_path: str) -> int:
    """Write `float_path` with every DEQUANTIZE/DENSIFY of constants replaced by its float32 result and a
    `serving_default` signature (the quantiser calibrates by signature); returns how many ops were folded."""
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    schema, flatbuffer_utils = _schema()
    model = flatbuffer_utils.read_model(float_path)
    if len(model.subgraphs) != 1:
        raise QuantizeError("%s has %d subgraphs; only single-graph models are quantised here"
                            % (float_path, len(model.subgraphs)))
    graph = model.subgraphs[0]
    # Without XNNPACK, which would take the float16 weights as they are and leave the DEQUANTIZE outputs empty.
    interpreter = Interpreter(model_path=float_path, experimental_preserve_all_tensors=True,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interpreter.allocate_tensors()
    for detail in interpreter.get_input_details():
        interpreter.set_tensor(detail["index"], np.zeros(detail["shape"], dtype=detail["dtype"]))
    interpreter.invoke()
    names = [flatbuffer_utils.opcode_to_name(model, op.opcodeIndex) for op in graph.operators]
    constant = {i for i, t in enumerate(graph.tensors) if len(_data(model.buffers[t.buffer])) > 0}
    kept, folded = [], 0
    for op, name in zip(graph.operators, names):
        if name in FOLDED_OPS and all(i in constant for i in op.inputs):
            out = int(op.outputs[0])
            value = np.ascontiguousarray(interpreter.get_tensor(out), dtype=np.float32)
            buffer = schema.BufferT()
            buffer.data = np.frombuffer(value.tobytes(), dtype=np.uint8)
            model.buffers.append(buffer)
            graph.tensors[out].buffer = len(model.buffers) - 1
            graph.tensors[out].type = schema.TensorType.FLOAT32
            constant.add(out)
            folded += 1
        else:
            kept.append(op)
    graph.operators = kept
    _drop_unused(model, graph)
    signature = schema.SignatureDefT()
    signature.signatureKey, signature.subgraphIndex = SIGNATURE, 0
    signature.inputs = [_tensor_map(schema, graph, i) for i in graph.inputs]
    signature.outputs = [_tensor_map(schema, graph, i) for i in graph.outputs]
    model.signatureDefs = [signature]
    flatbuffer_utils.write_model(model, out_path)
    return folded


def _data(buffer: Any) -> Any:
    return () if buffer.data is None else buffer.data


def _drop_unused(model: Any, graph: Any) -> None:
    """Remove tensors no op, input or output refers to (the float16 originals of folded constants) and
    buffers no tensor refers to, renumbering the references."""
    used = sorted(set(graph.inputs) | set(graph.outputs) | {int(i) for op in graph.operators
                                                            for i in list(op.inputs) + list(op.outputs) if i >= 0})
    renumber = {old: new for new, old in enumerate(used)}
    graph.tensors = [graph.tensors[i] for i in used]
    for op in graph.operators:
        op.inputs = [renumber[int(i)] if i >= 0 else -1 for i in op.inputs]
        op.outputs = [renumber[int(i)] for i in op.outputs]
    graph.inputs = [renumber[int(i)] for i in graph.inputs]
    graph.outputs = [renumber[int(i)] for i in graph.outputs]
    metadata = model.metadata or []
    buffers = sorted({0} | {t.buffer for t in graph.tensors} | {m.buffer for m in metadata})
    moved = {old: new for new, old in enumerate(buffers)}
    model.buffers = [model.buffers[i] for i in buffers]
    for item in list(graph.tensors) + list(metadata):
        item.buffer = moved[item.buffer]


def _tensor_map(schema: Any, graph: Any, index: int) -> Any:
    entry = schema.TensorMapT()
    name = graph.tensors[index].name
    entry.name, entry.tensorIndex = name.decode() if isinstance(name, bytes) else name, int(index)
    return entry


def quantize_int8(float_path: str, out_path: str, inputs: Sequence[np.ndarray], algorithm: str = "min_max") -> None:
    """Static int8 quantisation (weights and activations) of `float_path` calibrated on `inputs` (float32
    input tensors of the model's shape) with one of ALGORITHMS; writes `out_path`."""
    try:
        from ai_edge_quantizer import quantizer, recipe
    except ImportError as exc:
        raise QuantizeError("ai-edge-quantizer is not installed (%s): %s" % (exc, FIX_INSTALL)) from exc
    if algorithm not in ALGORITHMS:
        raise QuantizeError("quantisation algorithm %r is unknown: use one of %s" % (algorithm, ", ".join(ALGORITHMS)))
    if not inputs:
        raise QuantizeError("no calibration inputs for %s: give frames with a person in view" % float_path)
    with tempfile.TemporaryDirectory(prefix="edgepose-quantize-") as tmp:
        folded = os.path.join(tmp, "folded.tflite")
        fold_constants(float_path, folded)
        from ai_edge_litert.interpreter import Interpreter

        input_name = next(iter(Interpreter(model_path=folded).get_signature_runner(SIGNATURE).get_input_details()))
        engine = quantizer.Quantizer(folded)
        engine.load_quantization_recipe(recipe.static_wi8_ai8(ALGORITHMS[algorithm]))
        calibration = engine.calibrate({SIGNATURE: [{input_name: np.asarray(x, dtype=np.float32)} for x in inputs]})
        result = engine.quantize(calibration, enable_progress_bar=False, enable_progress_report=False)
        partial = out_path + ".partial"
        with open(partial, "wb") as f:
            f.write(bytes(result.quantized_model))
        os.replace(partial, out_path)


def detector_inputs(detector: Detector, frames: Iterable[np.ndarray]) -> List[np.ndarray]:
    """The detector's float input tensors of `frames`, made as `Detector.detect` makes them."""
    table = np.asarray(detector.model.pixel_table(detector.spec.input.value_range), dtype=np.float32)
    out = []
    for frame in frames:
        fitted, _ = fit_to_input(frame, detector.input_hw, detector.spec.input.resize)
        out.append(table[fitted[..., ::-1] if detector.spec.input.colour == "rgb" else fitted][np.newaxis])
    return out


def pose_inputs(detector: Detector, posenet: PoseNet, frames: Iterable[np.ndarray],
                scale: float = 1.25) -> List[np.ndarray]:
    """Float pose-net input crops of the best detected person of each frame, as the sensor warps them."""
    in_h, in_w = posenet.input_hw
    out = []
    for frame in frames:
        found = detector.detect(frame)
        if not len(found.boxes):
            continue
        box = cropping.crop_boxes(found.boxes[:1], aspect=in_w / float(in_h), scale=scale)[0]
        angle = 0.0 if found.angles is None else float(found.angles[0])
        tensor, _ = cropping.preprocess(frame, box, posenet.input_hw, quant=None, pixel_range=posenet.pixel_range,
                                        rgb=posenet.rgb, angle=angle)
        out.append(np.asarray(tensor, dtype=np.float32))
    return out


def quantize_models(directory: str, frames: Callable[[], Iterable[np.ndarray]], algorithm: str = "min_max",
                    log: Callable[[str], None] = lambda message: None) -> List[QuantizedModel]:
    """Write `*_int8.tflite` and `*_int8.spec.yaml` beside both float models in `directory`, calibrated on
    `frames()` (called once per model); existing files other than these are left alone."""
    import time

    from .model_spec import load_model_spec
    from .models_fetch import SOURCES
    from .runtime import ModelFiles, open_model

    paths = {s.role: os.path.join(directory, s.file) for s in SOURCES}
    specs = {s.role: os.path.join(directory, s.spec_file) for s in SOURCES}
    detector = Detector(open_model(ModelFiles(paths["detector"]), "cpu"), load_model_spec(specs["detector"]))
    posenet = PoseNet(open_model(ModelFiles(paths["pose"]), "cpu"), load_model_spec(specs["pose"]))
    made = {"detector": lambda: detector_inputs(detector, frames()),
            "pose": lambda: pose_inputs(detector, posenet, frames())}
    result = []
    for source in SOURCES:
        start = time.time()
        inputs = made[source.role]()
        log("calibrating %s on %d inputs" % (source.file, len(inputs)))
        target = os.path.join(directory, int8_name(source.file))
        quantize_int8(paths[source.role], target, inputs, algorithm)
        spec = _write_int8_spec(directory, source, _output_names(paths[source.role], target))
        result.append(QuantizedModel(source.role, paths[source.role], target, spec, len(inputs),
                                     round(time.time() - start, 1)))
    return result


def _output_names(float_path: str, int8_path: str) -> Dict[str, str]:
    """Float output name -> the int8 model's output at the same position (the quantiser renames an output
    it leaves in float, e.g. `Identity_3` -> `Identity_3_dequant`)."""
    from .runtime import ModelFiles, open_model

    names = [[t.name for t in open_model(ModelFiles(path), "cpu").outputs] for path in (float_path, int8_path)]
    if len(names[0]) != len(names[1]):
        raise QuantizeError("%s has %d outputs but its float model %s has %d: the quantiser changed the graph; "
                            "report it" % (int8_path, len(names[1]), float_path, len(names[0])))
    return dict(zip(names[0], names[1]))


def _renamed(value: Any, names: Dict[str, str]) -> Any:
    """A spec value with every output name replaced through `names`."""
    if isinstance(value, dict):
        return {key: _renamed(item, names) for key, item in value.items()}
    return names.get(value, value) if isinstance(value, str) else value


def _write_int8_spec(directory: str, source: Any, outputs: Dict[str, str]) -> str:
    """The int8 model's spec: the float model's (same tensors and decoding) with the int8 model's output
    names, under its own name."""
    import yaml

    from .model_spec import parse_model_spec

    spec: Dict[str, Any] = dict(source.spec, name=source.spec["name"] + " int8 (edgepose models quantize)")
    for key in ("outputs", "heatmap", "regression"):
        if key in spec:
            spec[key] = _renamed(spec[key], outputs)
    parse_model_spec(spec, source.spec_file)
    path = os.path.join(directory, source.spec_file.replace(".spec.yaml", "_int8.spec.yaml"))
    with open(path + ".partial", "w") as f:
        f.write("# Model spec for %s, written by `edgepose models quantize`.\n%s"
                % (int8_name(source.file), yaml.safe_dump(spec, default_flow_style=None)))
    os.replace(path + ".partial", path)
    return path

