"""`edgepose models quantize`: full-integer (int8) copies of the fetched float models, calibrated on real crops.

The Edge TPU runs only full-integer models compiled by `edgetpu_compiler`, so this is the step before it
(tools/compile-edgetpu.sh). The quantiser is Google's `ai-edge-quantizer` (static int8 weights and
activations, min/max calibration; the `quantize` extra installs it, a workstation tool, never on the board).

The mediapipe models keep their weights as float16 (DEQUANTIZE ops) and some as sparse tensors (DENSIFY),
which the quantiser cannot quantise (their biases are computed, not constant). So first `fold_constants`
runs the float model once with every tensor kept and turns the outputs of those ops into plain float32
constants; the graph it writes computes the same function. Then the detector's DEPTH_TO_SPACE ops, which
neither the quantiser nor the Edge TPU takes, are rewritten into the same data movement with ops both take
(`edgetpu_rewrite`), so that the whole detector is int8 and the Edge TPU can map all of it.

Before calibrating, `equalize_activations` rescales channels so that int8 activations lose less: in these
nets a conv's ReLU6 output may hold channels 500 times smaller than its largest one, and one per-tensor int8
scale then rounds them to nothing while the next layer multiplies them by weights 500 times larger (the
pose net's first depthwise conv). Each such channel of a CONV_2D / DEPTHWISE_CONV_2D with a fused ReLU or
ReLU6 whose only consumer (through a zero PAD at most) is a depthwise conv is scaled up, and that consumer's
weights of the channel scaled down by as much: the float function is unchanged on the calibration inputs
(ReLU(s z) = s ReLU(z) for s > 0, and a channel is scaled only up to EQUALIZE_FRACTION of the largest
channel's calibration maximum, clear of ReLU6's bound; an input that drives a scaled channel past
1 / EQUALIZE_FRACTION times its calibration maximum meets that bound sooner than the float model would: the
headroom), the depthwise conv's per-channel weight scales absorb the change exactly, and the
graph's ops and their order stay as they are (so does what the Edge TPU maps). This is the activation half
of cross-layer equalisation (Nagel et al., "Data-Free Quantization", ICCV 2019), with calibration maxima.
Activation ranges are the calibration inputs' true minimum and maximum per tensor: the quantiser's default,
a moving average of each input's range, follows the last inputs (the last media file) and cuts the peaks of
the others (the pose net's heatmap logits: 2.4 against a true maximum of 3.2).

The detector's outputs are concatenated over all 2254 anchors, so their calibrated ranges are those of the
background anchors (score logits down to about -580): `detector_output_bounds` narrows them to what can
become a detection (SCORE_LOGIT_FLOOR), back through the RESHAPE / CONCATENATION ops to the head convs.

Calibration inputs are what the sensor feeds each net: for the detector, frames letterboxed by its own
input path (`detector.fit_to_input`, the spec's colour order and range); for the pose net, crops warped by
`crops.preprocess` around the float detector's best person, turned by its angle, as `edgepose models check`
makes them. The int8 model takes an int8 input and gives int8 outputs (an output the quantiser leaves in
float is renamed `NAME_dequant`; the int8 spec names what is there); `runtime.Model` handles both.
"""
import collections
import os
import tempfile
from typing import Any, Callable, Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from . import crops as cropping
from .detector import Detector, fit_to_input
from .edgetpu_rewrite import rewrite_depth_to_space, tensor_name
from .posenet import PoseNet

FOLDED_OPS = ("DEQUANTIZE", "DENSIFY")  # ops on constants that the quantiser cannot see through
SIGNATURE = "serving_default"
INT8_SUFFIX = "_int8.tflite"
# ai-edge-quantizer's AlgorithmName values: min/max ranges, or weight ranges chosen to minimise the error.
ALGORITHMS = {"min_max": "min_max_uniform_quantize", "mse": "MSE", "octav": "OCTAV"}
FIX_INSTALL = "pip install -e '.[quantize]' (ai-edge-quantizer, a workstation tool)"
# Activation equalisation: a channel is scaled up to this fraction of its tensor's largest channel maximum
# (headroom below ReLU6's bound for inputs brighter than the calibration's), by at most EQUALIZE_MAX_SCALE.
EQUALIZE_FRACTION = 0.5
EQUALIZE_MAX_SCALE = 256.0
EQUALIZED_PRODUCERS = ("CONV_2D", "DEPTHWISE_CONV_2D")
EQUALIZED_CONSUMER = "DEPTHWISE_CONV_2D"
# Detector outputs (anchor decoder): the int8 steps go to values that can become a detection. Score logits
# below -SCORE_LOGIT_FLOOR (a score of 5e-5) all mean nobody; the box and keypoint regressors keep
# REGRESSOR_MARGIN times the largest magnitude they take at anchors scoring CANDIDATE_SCORE or more on the
# calibration inputs (a `detector.score_threshold` below it would see such anchors' boxes saturated).
SCORE_LOGIT_FLOOR = 10.0
CANDIDATE_SCORE = 0.1
REGRESSOR_MARGIN = 1.5
RANGE_KEEPING_OPS = ("RESHAPE", "CONCATENATION")  # a bound on their output holds for their inputs too


class QuantizeError(RuntimeError):
    """Quantisation could not run; the message says why and what to do."""


class QuantizedModel(NamedTuple):
    role: str
    float_path: str
    path: str
    spec: str
    calibration_inputs: int
    seconds: float
    equalized_pairs: int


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
    entry.name, entry.tensorIndex = tensor_name(graph, index), int(index)
    return entry


def _equalizable_pairs(model: Any, schema: Any, names: List[str]) -> List[Tuple[int, int]]:
    """(producer, consumer) op indices that `equalize_activations` may rescale (see the module docstring)."""
    graph = model.subgraphs[0]
    consumers = {}  # type: Dict[int, List[int]]
    for index, op in enumerate(graph.operators):
        for tensor in op.inputs:
            consumers.setdefault(int(tensor), []).append(index)
    outputs = {int(t) for t in graph.outputs}
    positive = (schema.ActivationFunctionType.RELU, schema.ActivationFunctionType.RELU6)

    def only_consumer(tensor: int) -> Optional[int]:
        users = consumers.get(tensor, [])
        return users[0] if len(users) == 1 and tensor not in outputs else None

    pairs = []
    for index, op in enumerate(graph.operators):
        if names[index] not in EQUALIZED_PRODUCERS \
                or getattr(op.builtinOptions, "fusedActivationFunction", None) not in positive:
            continue
        after = only_consumer(int(op.outputs[0]))
        if after is not None and names[after] == "PAD":
            after = only_consumer(int(graph.operators[after].outputs[0]))
        if after is not None and names[after] == EQUALIZED_CONSUMER \
                and getattr(graph.operators[after].builtinOptions, "depthMultiplier", None) == 1:
            pairs.append((index, after))
    return pairs


def _channel_maxima(path: str, tensors: Sequence[int], inputs: Sequence[np.ndarray]) -> Dict[int, np.ndarray]:
    """Per-channel maximum (last axis) of each of `tensors` over the float model's runs on `inputs`."""
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    interpreter = Interpreter(model_path=path, experimental_preserve_all_tensors=True,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interpreter.allocate_tensors()
    index = interpreter.get_input_details()[0]["index"]
    maxima = {}  # type: Dict[int, np.ndarray]
    for x in inputs:
        interpreter.set_tensor(index, np.asarray(x, dtype=np.float32))
        interpreter.invoke()
        for tensor in tensors:
            value = interpreter.get_tensor(tensor)
            peak = value.reshape(-1, value.shape[-1]).max(axis=0)
            maxima[tensor] = np.maximum(maxima[tensor], peak) if tensor in maxima else peak
    return maxima


def equalization_scales(maxima: np.ndarray, fraction: float = EQUALIZE_FRACTION,
                        max_scale: float = EQUALIZE_MAX_SCALE) -> np.ndarray:
    """Per-channel factors >= 1 that lift each channel's calibration maximum toward `fraction` of the largest
    (at most `max_scale`); channels that never fired keep 1."""
    maxima = np.asarray(maxima, dtype=np.float64)
    top = maxima.max() if maxima.size else 0.0
    safe = np.where(maxima > 0, maxima, 1.0)
    return np.where(maxima > 0, np.clip(fraction * top / safe, 1.0, max_scale), 1.0).astype(np.float32)


def equalize_activations(float_path: str, out_path: str, inputs: Sequence[np.ndarray]) -> int:
    """Write `float_path` (folded: constant float32 weights) with the activation ranges of its equalizable
    conv -> depthwise pairs evened out on `inputs` (module docstring); returns how many pairs changed."""
    schema, flatbuffer_utils = _schema()
    model = flatbuffer_utils.read_model(float_path)
    graph = model.subgraphs[0]
    names = [flatbuffer_utils.opcode_to_name(model, op.opcodeIndex) for op in graph.operators]
    pairs = _equalizable_pairs(model, schema, names)
    maxima = _channel_maxima(float_path, [int(graph.operators[a].outputs[0]) for a, _ in pairs], inputs)
    sharing = collections.Counter(t.buffer for t in graph.tensors)
    changed = 0
    for producer, consumer in pairs:
        weights, bias = int(graph.operators[producer].inputs[1]), int(graph.operators[producer].inputs[2])
        taps = int(graph.operators[consumer].inputs[1])
        if bias < 0 or any(sharing[graph.tensors[t].buffer] != 1 for t in (weights, bias, taps)):
            continue  # a constant another op reads too cannot be rescaled for this pair alone
        scale = equalization_scales(maxima[int(graph.operators[producer].outputs[0])])
        if np.all(scale == 1.0):
            continue
        # CONV_2D weights are [out, h, w, in], DEPTHWISE_CONV_2D's [1, h, w, channels]: the output channel
        # axis is 0 for the one, 3 for the other; a depthwise consumer's channel axis is 3.
        axis = 0 if names[producer] == "CONV_2D" else 3
        _scale_constant(model, graph, weights, scale, axis)
        _scale_constant(model, graph, bias, scale, 0)
        _scale_constant(model, graph, taps, 1.0 / scale, 3)
        changed += 1
    flatbuffer_utils.write_model(model, out_path)
    return changed


def _scale_constant(model: Any, graph: Any, tensor: int, factors: np.ndarray, axis: int) -> None:
    """Multiply the float32 constant `tensor` by `factors` along `axis`, in its buffer."""
    buffer = model.buffers[graph.tensors[tensor].buffer]
    value = np.frombuffer(bytes(bytearray(_data(buffer))), dtype=np.float32).reshape(graph.tensors[tensor].shape)
    shape = [1] * value.ndim
    shape[axis] = -1
    scaled = np.ascontiguousarray(value * np.asarray(factors, dtype=np.float32).reshape(shape), dtype=np.float32)
    buffer.data = np.frombuffer(scaled.tobytes(), dtype=np.uint8)


def detector_output_bounds(detector: Detector, inputs: Sequence[np.ndarray]) -> Dict[str, Tuple[float, float]]:
    """Output tensor name -> (lowest, highest) value the int8 detector has to represent, from the float
    detector's outputs on `inputs` (see SCORE_LOGIT_FLOOR); empty unless it decodes anchors with sigmoid
    scores. Without these the calibrated range of the score logits reaches down to about -580 (background
    anchors), one int8 step is 2.3 logits and every person's score is cut to 0.5."""
    spec = detector.spec
    if spec.decoder != "anchors" or not spec.decoding.sigmoid_score:
        return {}
    scores, boxes = (detector.model.output_name(spec.outputs[key]) for key in ("scores", "boxes"))
    candidate = float(np.log(CANDIDATE_SCORE / (1.0 - CANDIDATE_SCORE)))
    peak = 0.0
    for x in inputs:
        out = detector.model.run(np.asarray(x, dtype=np.float32))
        kept = out[scores].reshape(-1) >= candidate
        if kept.any():
            peak = max(peak, float(np.abs(out[boxes].reshape(len(kept), -1)[kept]).max()))
    bounds = {scores: (-SCORE_LOGIT_FLOOR, float("inf"))}
    if peak > 0:
        bounds[boxes] = (-REGRESSOR_MARGIN * peak, REGRESSOR_MARGIN * peak)
    return bounds


def _bound_ranges(path: str, qsvs: Dict[str, Any], bounds: Dict[str, Tuple[float, float]]) -> None:
    """Narrow the calibrated ranges `qsvs` of the tensors named in `bounds`, and of the tensors that reach
    them through RANGE_KEEPING_OPS only and feed nothing else, to those bounds (values outside saturate)."""
    _, flatbuffer_utils = _schema()
    model = flatbuffer_utils.read_model(path)
    graph = model.subgraphs[0]
    producer = {int(t): op for op in graph.operators for t in op.outputs}
    readers = collections.Counter(int(t) for op in graph.operators for t in op.inputs)
    readers.update(int(t) for t in graph.outputs)
    index = {tensor_name(graph, i): i for i in range(len(graph.tensors))}
    for name, (low, high) in bounds.items():
        pending, seen = [index[name]], set()
        while pending:
            tensor = pending.pop()
            seen.add(tensor)
            op = producer.get(tensor)
            kind = None if op is None else flatbuffer_utils.opcode_to_name(model, op.opcodeIndex)
            if kind in RANGE_KEEPING_OPS:  # RESHAPE's second input is its shape
                sources = op.inputs[:1] if kind == "RESHAPE" else op.inputs
                pending.extend(int(t) for t in sources if readers[int(t)] == 1 and int(t) not in seen)
        names = [tensor_name(graph, t) for t in seen]
        for qsv in (qsvs[n] for n in names if n in qsvs):  # tensors without one take their input's range
            qsv["min"] = np.minimum(np.maximum(qsv["min"], low), 0.0)
            qsv["max"] = np.maximum(np.minimum(qsv["max"], high), 0.0)


def quantize_int8(float_path: str, out_path: str, inputs: Sequence[np.ndarray], algorithm: str = "min_max",
                  equalize: bool = True, bounds: Optional[Dict[str, Tuple[float, float]]] = None) -> int:
    """Static int8 quantisation (weights and activations) of `float_path` calibrated on `inputs` (float32
    input tensors of the model's shape; min/max ranges, narrowed to `bounds`: tensor name -> lowest, highest
    value) with one of ALGORITHMS for the weights, after `equalize_activations` unless `equalize` is False;
    writes `out_path`, returns the pairs equalised."""
    try:
        from ai_edge_quantizer import calibrator, quantizer, recipe, recipe_manager
        from ai_edge_quantizer.utils import qsv_utils
    except ImportError as exc:
        raise QuantizeError("ai-edge-quantizer is not installed (%s): %s" % (exc, FIX_INSTALL)) from exc
    if algorithm not in ALGORITHMS:
        raise QuantizeError("quantisation algorithm %r is unknown: use one of %s" % (algorithm, ", ".join(ALGORITHMS)))
    if not inputs:
        raise QuantizeError("no calibration inputs for %s: give frames with a person in view" % float_path)
    with tempfile.TemporaryDirectory(prefix="edgepose-quantize-") as tmp:
        folded = os.path.join(tmp, "folded.tflite")
        fold_constants(float_path, folded)
        rewrite_depth_to_space(folded, folded)
        equalized = equalize_activations(folded, folded, inputs) if equalize else 0
        from ai_edge_litert.interpreter import Interpreter

        input_name = next(iter(Interpreter(model_path=folded).get_signature_runner(SIGNATURE).get_input_details()))
        static = recipe.static_wi8_ai8(ALGORITHMS[algorithm])
        engine = quantizer.Quantizer(folded)
        engine.load_quantization_recipe(static)
        ranges = recipe_manager.RecipeManager()
        ranges.load_quantization_recipe(static)
        # The inputs' true minimum and maximum per tensor, not the quantiser's default moving average.
        calibration = calibrator.Calibrator(folded, qsv_update_func=qsv_utils.min_max_update)
        calibration.calibrate({SIGNATURE: [{input_name: np.asarray(x, dtype=np.float32)} for x in inputs]}, ranges)
        qsvs = calibration.get_model_qsvs()
        _bound_ranges(folded, qsvs, bounds or {})
        result = engine.quantize(qsvs, enable_progress_bar=False,
                                 enable_progress_report=False)
        partial = out_path + ".partial"
        with open(partial, "wb") as f:
            f.write(bytes(result.quantized_model))
        os.replace(partial, out_path)
    return equalized


def calibration_frames(media: Sequence[str], per_file: int) -> Iterable[np.ndarray]:
    """Every 10th frame of each media file, `per_file` at most: vtest.avi from frame 500 (people near the
    camera), the Pose2Sim videos from frame 5 (the int8 error is measured on their even frames)."""
    import itertools

    from .model_check import video_frames

    def start(path: str) -> int:
        return 500 if path.endswith("vtest.avi") else 5 if os.sep + "pose2sim" + os.sep in path else 0

    return itertools.chain.from_iterable(video_frames(path, every=10, limit=per_file, start=start(path))
                                         for path in media)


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
                    log: Callable[[str], None] = lambda message: None, equalize: bool = True) -> List[QuantizedModel]:
    """Write `*_int8.tflite` and `*_int8.spec.yaml` beside both float models in `directory`, calibrated on
    `frames()` (called once per model), activations equalised unless `equalize` is False; existing files
    other than these are left alone."""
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
        bounds = detector_output_bounds(detector, inputs) if source.role == "detector" else None
        pairs = quantize_int8(paths[source.role], target, inputs, algorithm, equalize, bounds)
        spec = _write_int8_spec(directory, source, _output_names(paths[source.role], target))
        result.append(QuantizedModel(source.role, paths[source.role], target, spec, len(inputs),
                                     round(time.time() - start, 1), pairs))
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

