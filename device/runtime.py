"""Inference runtime shim: one TFLite model on the Edge TPU when there is one, else on the CPU interpreter.

A model entry names two files (`ModelFiles`): the `_edgetpu.tflite` compiled by `edgetpu_compiler`, which only
the Edge TPU can run (its graph is one `edgetpu-custom-op`), and a plain TFLite file for the CPU. `open_model`
picks the file for the device string (`auto | cpu | pci | pci:N | usb | usb:N | :N`), checks the file before
an interpreter sees it, and wraps the interpreter in `Model`, which quantises inputs and dequantises outputs
with each tensor's own (scale, zero point).

Threading: a TFLite interpreter is not thread-safe and only one process can own the Edge TPU, so the sensor
app creates both models (detector and pose net) in one inference thread and calls them only from there.

Back ends, in the order tried: Edge TPU through pycoral's `make_interpreter` or `load_delegate('libedgetpu.so.1')`
(Coral's apt packages on the board); CPU interpreter from `ai_edge_litert`, `tflite_runtime`, then
`tensorflow.lite`. Every failure raises `ModelError`, whose message names the file and the fix.
"""
import ctypes
import importlib
import logging
import os
import platform
import re
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np
from edgepose.device.pixel_table import Quantisation, pixel_table

TFLITE_IDENTIFIER = b"TFL3"  # flatbuffer file identifier, bytes 4..8 of every TFLite model
EDGETPU_CUSTOM_OP = b"edgetpu-custom-op"
CPU_INTERPRETER_MODULES = ("ai_edge_litert.interpreter", "tflite_runtime.interpreter", "tensorflow.lite")
DELEGATE_MODULES = ("tflite_runtime.interpreter", "ai_edge_litert.interpreter")
_DEVICE_RE = re.compile(r"^(auto|cpu|pci|usb|pci:\d+|usb:\d+|:\d+)$")
_log = logging.getLogger(__name__)
_FIX_FETCH = "run `edgepose models fetch` or fix the path in the sensor config (models.*)"


class ModelError(RuntimeError):
    """A model file or device that cannot be used; the message names the file or device and the fix."""


class ModelFiles(NamedTuple):
    """The two files of one model entry: `cpu` for the CPU interpreter, `edgetpu` compiled for the Edge TPU."""

    cpu: Optional[str]
    edgetpu: Optional[str] = None


class TensorInfo(NamedTuple):
    """One input or output tensor: name, interpreter index, shape, dtype and affine quantisation."""

    name: str
    index: int
    shape: Tuple[int, ...]
    dtype: Any
    scale: float
    zero_point: int

    @property
    def quantised(self) -> bool:
        return self.scale != 0.0 and np.issubdtype(self.dtype, np.integer)


def edgetpu_library() -> str:
    """File name of the Edge TPU runtime library on this OS (as pycoral names it)."""
    return {"Darwin": "libedgetpu.1.dylib", "Windows": "edgetpu.dll"}.get(platform.system(), "libedgetpu.so.1")


def check_device(device: str) -> str:
    """Validate a runtime device string; returns it stripped."""
    value = str(device).strip()
    if not _DEVICE_RE.match(value):
        raise ModelError(
            "runtime device %r is not valid: use auto, cpu, pci, pci:N, usb, usb:N or :N (runtime.device)" % device
        )
    return value


def read_model_file(path: str) -> bytes:
    """The bytes of a TFLite model file, after checking it exists and carries the TFLite identifier."""
    if not path:
        raise ModelError("no model file given: " + _FIX_FETCH)
    if not os.path.isfile(path):
        raise ModelError("model file %s does not exist: %s" % (path, _FIX_FETCH))
    with open(path, "rb") as f:
        content = f.read()
    if len(content) < 8 or content[4:8] != TFLITE_IDENTIFIER:
        raise ModelError(
            "model file %s is not a TFLite flatbuffer (bytes 4..8 are %r, expected %r): the file is corrupt or "
            "truncated; %s" % (path, content[4:8], TFLITE_IDENTIFIER, _FIX_FETCH.replace("run", "re-run", 1))
        )
    return content


def is_edgetpu_model(content: bytes) -> bool:
    """Whether a model holds the Edge TPU custom op (op names are stored as plain strings in the flatbuffer)."""
    return EDGETPU_CUSTOM_OP in content


def cpu_interpreter_class() -> Any:
    """The first CPU `Interpreter` class importable from CPU_INTERPRETER_MODULES."""
    for name in CPU_INTERPRETER_MODULES:
        try:
            return importlib.import_module(name).Interpreter
        except ImportError:
            continue
    raise ModelError(
        "no TFLite interpreter found (tried %s): install ai-edge-litert (pip), or python3-tflite-runtime on the "
        "board" % ", ".join(CPU_INTERPRETER_MODULES)
    )


def _edgetpu_interpreter(path: str, device: Optional[str]) -> Tuple[Any, str]:
    """An interpreter with the Edge TPU delegate for `device` (None: any), or ModelError with every reason."""
    reasons = []
    try:
        from pycoral.utils.edgetpu import make_interpreter

        return make_interpreter(path, device=device), "edgetpu (pycoral)"
    except (ImportError, ValueError, RuntimeError, OSError) as exc:
        reasons.append("pycoral: %s" % exc)
    options = {"device": device} if device else {}
    try:
        ctypes.CDLL(edgetpu_library())
    except OSError as exc:
        reasons.append(str(exc))
        modules: Tuple[str, ...] = ()
    else:
        modules = DELEGATE_MODULES
    for name in modules:
        try:
            module = importlib.import_module(name)
            delegate = module.load_delegate(edgetpu_library(), options)
            return module.Interpreter(model_path=path, experimental_delegates=[delegate]), "edgetpu (%s)" % name
        except (ImportError, ValueError, RuntimeError, OSError) as exc:
            reasons.append("%s: %s" % (name, exc))
    raise ModelError(
        "no Edge TPU at %s for %s (%s): check the board's /dev/apex_0 or the USB accelerator, that no other process "
        "holds the TPU, and libedgetpu1-std; or set runtime.device to auto or cpu"
        % (device or "any device", path, "; ".join(reasons))
    )


def _cpu_interpreter(path: str) -> Tuple[Any, str]:
    cls = cpu_interpreter_class()
    try:
        return cls(model_path=path), "cpu (%s)" % cls.__module__
    except (ValueError, RuntimeError) as exc:
        raise ModelError("the CPU interpreter cannot load %s (%s): %s" % (path, exc, _FIX_FETCH)) from exc


def make_interpreter(files: ModelFiles, device: str = "auto") -> Tuple[Any, str, str]:
    """An interpreter for one model entry on `device`; returns (interpreter, path used, back end description).

    `auto` uses the Edge TPU file when one is named and a TPU loads, else the CPU file; `cpu` always the CPU
    file; `pci`, `usb`, `:N` demand the TPU and fail when there is none.
    """
    device = check_device(device)
    if device != "cpu" and files.edgetpu:
        content = read_model_file(files.edgetpu)
        if not is_edgetpu_model(content):
            raise ModelError(
                "model file %s is named as the Edge TPU model but was not compiled for it: compile it with "
                "edgetpu_compiler or name it under `cpu:`" % files.edgetpu
            )
        try:
            interpreter, backend = _edgetpu_interpreter(files.edgetpu, None if device == "auto" else device)
            return interpreter, files.edgetpu, backend
        except ModelError as exc:
            if device != "auto":
                raise
            _log.warning("%s; using the CPU file %s", exc, files.cpu)
    elif device not in ("auto", "cpu"):
        raise ModelError(
            "runtime device %s demands the Edge TPU but the model entry (cpu: %s) names no edgetpu file: add "
            "`edgetpu: FILE_edgetpu.tflite` or set runtime.device to auto or cpu" % (device, files.cpu)
        )
    content = read_model_file(files.cpu or "")
    if is_edgetpu_model(content):
        raise ModelError(
            "model file %s is compiled for the Edge TPU (it holds %s) and cannot run on the CPU: name the "
            "uncompiled .tflite under `cpu:` and this file under `edgetpu:`" % (files.cpu, EDGETPU_CUSTOM_OP.decode())
        )
    interpreter, backend = _cpu_interpreter(files.cpu)
    return interpreter, files.cpu, backend


def _tensor_info(detail: Dict[str, Any]) -> TensorInfo:
    scale, zero_point = detail.get("quantization", (0.0, 0))
    return TensorInfo(
        str(detail["name"]), int(detail["index"]), tuple(int(d) for d in detail["shape"]),
        np.dtype(detail["dtype"]), float(scale), int(zero_point),
    )


def quantise(values: np.ndarray, info: TensorInfo) -> np.ndarray:
    """Real values -> the tensor's dtype: q = round(x / scale) + zero_point, clipped to the dtype's range."""
    if not info.quantised:
        return np.asarray(values, dtype=info.dtype)
    limits = np.iinfo(info.dtype)
    q = np.round(np.asarray(values, dtype=np.float32) / info.scale) + info.zero_point
    return np.clip(q, limits.min, limits.max).astype(info.dtype)


def dequantise(values: np.ndarray, info: TensorInfo) -> np.ndarray:
    """Tensor values -> float32 reals: x = (q - zero_point) * scale (float tensors are only cast)."""
    if not info.quantised:
        return np.asarray(values, dtype=np.float32)
    return (values.astype(np.float32) - info.zero_point) * np.float32(info.scale)


class Model:
    """A loaded model: `run(input) -> {output name: float32 array}`; not thread-safe (one inference thread)."""

    def __init__(self, interpreter: Any, path: str, backend: str):
        self.path = path
        self.backend = backend
        self._interpreter = interpreter
        try:
            interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as exc:
            raise ModelError("cannot allocate the tensors of %s (%s): %s" % (path, exc, _FIX_FETCH)) from exc
        self.inputs: List[TensorInfo] = [_tensor_info(d) for d in interpreter.get_input_details()]
        self.outputs: List[TensorInfo] = [_tensor_info(d) for d in interpreter.get_output_details()]
        if len(self.inputs) != 1:
            raise ModelError("model %s has %d inputs; edgepose models take one image input" % (path, len(self.inputs)))
        self.input = self.inputs[0]

    def check_input_hw(self, height: int, width: int, channels: int = 3) -> None:
        """Fail unless the input tensor is (1, height, width, channels), as the model spec says."""
        expected = (1, int(height), int(width), int(channels))
        if self.input.shape != expected:
            raise ModelError(
                "model %s takes input %s but its model spec says %s: use the spec written for this model "
                "(`edgepose models fetch` writes both) or fix the spec's input size" % (self.path, self.input.shape, expected)
            )

    def output_name(self, ref: Any) -> str:
        """Resolve a spec's output reference (tensor name, or position in the output list) to a tensor name."""
        names = [t.name for t in self.outputs]
        if isinstance(ref, int) and not isinstance(ref, bool):
            if 0 <= ref < len(names):
                return names[ref]
        elif ref in names:
            return str(ref)
        raise ModelError(
            "model %s has no output %r: its outputs are %s (by name or position 0..%d); fix the model spec"
            % (self.path, ref, names, len(names) - 1)
        )

    def pixel_table(self, value_range: Tuple[float, float]) -> np.ndarray:
        """The 256-entry table uint8 pixel -> this input tensor's value (`pixel_table.pixel_table`) for inputs
        scaled linearly to `value_range`: indexing with it (`table[pixels]`) normalises and quantises an image
        in one gather."""
        info = self.input
        quant = Quantisation(info.scale, info.zero_point, info.dtype.type) if info.quantised else None
        return pixel_table((float(value_range[0]), float(value_range[1])), quant)

    def run(self, tensor: np.ndarray) -> Dict[str, np.ndarray]:
        """Invoke on one input; returns every output dequantised to float32, keyed by tensor name.

        Input of the tensor's own dtype is taken as already quantised; other input is taken as real values
        and quantised here. A missing batch axis is added.
        """
        tensor = np.asarray(tensor)
        if tensor.shape == self.input.shape[1:]:
            tensor = tensor[np.newaxis]
        if tensor.shape != self.input.shape:
            raise ModelError(
                "input of shape %s given to model %s, which takes %s: resize or crop to the model's input"
                % (tensor.shape, self.path, self.input.shape)
            )
        if tensor.dtype != self.input.dtype:
            tensor = quantise(tensor, self.input)
        self._interpreter.set_tensor(self.input.index, np.ascontiguousarray(tensor))
        self._interpreter.invoke()
        return {t.name: dequantise(self._interpreter.get_tensor(t.index), t) for t in self.outputs}


def open_model(files: ModelFiles, device: str = "auto") -> Model:
    """Load one model entry on `device` (see make_interpreter) and wrap it in a Model."""
    interpreter, path, backend = make_interpreter(files, device)
    return Model(interpreter, path, backend)
