"""Runtime shim: file checks, device selection, quantisation, on the real TFLite interpreter."""
import ctypes.util

import helpers_device_tflite as helpers
import numpy as np
import pytest
from edgepose.device import runtime
from edgepose.device.runtime import ModelError, ModelFiles, TensorInfo, open_model


@pytest.fixture
def int8_model(tmp_path):
    return helpers.write(tmp_path, "heat_int8.tflite", helpers.quantised_heatmap_model((8, 6)))


@pytest.fixture
def edgetpu_file(tmp_path):
    return helpers.write(tmp_path, "model_edgetpu.tflite", helpers.edgetpu_like_model((8, 6)))


def has_edgetpu_runtime():
    return ctypes.util.find_library("edgetpu") is not None


def test_missing_file_names_path_and_fix(tmp_path):
    path = str(tmp_path / "nope.tflite")
    with pytest.raises(ModelError, match="nope.tflite does not exist.*models fetch"):
        open_model(ModelFiles(path), "cpu")


@pytest.mark.parametrize("content", [b"", b"\x89PNG\r\n\x1a\n" + b"\0" * 64, b"1234TFL"])
def test_corrupt_file_is_rejected_before_the_interpreter(tmp_path, content):
    path = helpers.write(tmp_path, "bad.tflite", content)
    with pytest.raises(ModelError, match="bad.tflite is not a TFLite flatbuffer.*TFL3"):
        open_model(ModelFiles(path), "cpu")


def test_truncated_model_fails_with_model_error(tmp_path, int8_model):
    with open(int8_model, "rb") as f:
        content = f.read()
    path = helpers.write(tmp_path, "cut.tflite", content[: len(content) // 2])
    with pytest.raises(ModelError, match="cut.tflite"):
        open_model(ModelFiles(path), "cpu")


def test_edgetpu_model_on_cpu_is_refused(edgetpu_file):
    with pytest.raises(ModelError, match="compiled for the Edge TPU.*cannot run on the CPU"):
        open_model(ModelFiles(cpu=edgetpu_file), "cpu")


def test_plain_model_named_as_edgetpu_is_refused(int8_model):
    with pytest.raises(ModelError, match="not compiled for it"):
        open_model(ModelFiles(cpu=int8_model, edgetpu=int8_model), "auto")


@pytest.mark.skipif(has_edgetpu_runtime(), reason="this machine has the Edge TPU runtime")
def test_demanding_pci_without_tpu_fails(edgetpu_file, int8_model):
    with pytest.raises(ModelError, match="no Edge TPU at pci:0.*runtime.device"):
        open_model(ModelFiles(cpu=int8_model, edgetpu=edgetpu_file), "pci:0")


def test_demanding_tpu_without_edgetpu_file_fails(int8_model):
    with pytest.raises(ModelError, match="names no edgetpu file"):
        open_model(ModelFiles(cpu=int8_model), "usb")


@pytest.mark.skipif(has_edgetpu_runtime(), reason="this machine has the Edge TPU runtime")
def test_auto_falls_back_to_the_cpu_file(edgetpu_file, int8_model):
    model = open_model(ModelFiles(cpu=int8_model, edgetpu=edgetpu_file), "auto")
    assert model.path == int8_model
    assert model.backend.startswith("cpu")


@pytest.mark.parametrize("device", ["gpu", "pci:x", "", "usb:"])
def test_bad_device_string(device, tmp_path):
    with pytest.raises(ModelError, match="runtime device"):
        open_model(ModelFiles(str(tmp_path / "any.tflite")), device)


def test_wrong_input_shape_against_spec_and_at_run(int8_model):
    model = open_model(ModelFiles(int8_model), "cpu")
    model.check_input_hw(8, 6)
    with pytest.raises(ModelError, match=r"takes input \(1, 8, 6, 3\) but its model spec says \(1, 256, 192, 3\)"):
        model.check_input_hw(256, 192)
    with pytest.raises(ModelError, match="input of shape"):
        model.run(np.zeros((1, 6, 8, 3), np.float32))


@pytest.mark.parametrize("dtype,zero_point", [(np.int8, helpers.IN_ZP), (np.uint8, 0)])
def test_quantisation_from_tensor_parameters(tmp_path, dtype, zero_point):
    path = helpers.write(tmp_path, "heat.tflite", helpers.quantised_heatmap_model((8, 6), dtype=dtype))
    model = open_model(ModelFiles(path), "cpu")
    assert model.input.quantised and model.input.dtype == dtype
    assert model.input.scale == pytest.approx(helpers.IN_SCALE) and model.input.zero_point == zero_point
    pixels = np.random.RandomState(0).randint(0, 256, size=(8, 6, 3)).astype(np.uint8)
    real = pixels / 255.0
    want = helpers.quantised_heatmap_reference(real)
    # Real-valued input is quantised by the shim; the pixel table gives the same tensor directly.
    from_real = model.run(real.astype(np.float32))["heatmaps"][0]
    table = model.pixel_table((0.0, 1.0))
    assert table.dtype == dtype and np.array_equal(table[pixels], pixels.astype(np.int16) + zero_point)
    from_table = model.run(table[pixels])["heatmaps"][0]
    assert from_real.dtype == np.float32
    assert np.abs(from_real - want).max() <= helpers.OUT_SCALE / 2 + 1e-6
    assert np.array_equal(from_real, from_table)


def test_output_reference_by_name_or_position(int8_model):
    model = open_model(ModelFiles(int8_model), "cpu")
    assert model.output_name(0) == model.output_name("heatmaps") == "heatmaps"
    with pytest.raises(ModelError, match="no output 'Identity_3'"):
        model.output_name("Identity_3")


@pytest.mark.parametrize("dtype,scale,zero_point", [(np.uint8, 0.05, 128), (np.int8, 0.1, -3)])
def test_quantise_dequantise_round_trip(dtype, scale, zero_point):
    info = TensorInfo("t", 0, (5,), np.dtype(dtype), scale, zero_point)
    q = np.arange(np.iinfo(dtype).min, np.iinfo(dtype).max + 1).astype(dtype)
    assert np.array_equal(runtime.quantise(runtime.dequantise(q, info), info), q)
    assert runtime.quantise(np.array([1e9, -1e9]), info).tolist() == [np.iinfo(dtype).max, np.iinfo(dtype).min]


def test_cpu_interpreter_is_tried_in_order():
    available = [n for n in runtime.CPU_INTERPRETER_MODULES if _importable(n)]
    if not available:
        with pytest.raises(ModelError, match="no TFLite interpreter found"):
            runtime.cpu_interpreter_class()
        return
    assert runtime.cpu_interpreter_class().__module__.startswith(available[0].split(".")[0])


def _importable(name):
    try:
        __import__(name)
        return True
    except ImportError:
        return False
