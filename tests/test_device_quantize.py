"""The Edge TPU model path short of the compiler: the op report on real and tiny models, the constant folding
the quantiser needs (same outputs as the float model), the int8 models on the CPU interpreter with real
frames against the float ones, the CLI, and the compile script's refusal where edgetpu_compiler is missing."""
import importlib.util
import json
import os
import shutil
import subprocess
import sys

import helpers_device_media as media
import helpers_device_tflite as tiny
import numpy as np
import pytest
from edgepose.device.detector import Detector
from edgepose.device.edgetpu_ops import EDGETPU_OPS, op_report
from edgepose.device.model_check import video_frames
from edgepose.device.model_spec import load_model_spec
from edgepose.device.posenet import PoseNet
from edgepose.device.quantize_error import measure_detector_agreement, measure_int8_error, pose2sim_frames
from edgepose.device.runtime import ModelFiles, open_model
from helpers_int8_models import built_int8_models

SCRIPT = os.path.join(media.ROOT, "tools", "compile-edgetpu.sh")
POSE2SIM = os.path.join(media.ROOT, ".cache", "pose2sim")


def _needs_tflite():
    if importlib.util.find_spec("tflite") is None:
        pytest.skip("the tflite package is not installed: pip install tflite (dev extra)")


@pytest.fixture(scope="module")
def int8_dir():
    """The folder with the float and int8 models, built once (helpers_int8_models), or skip with the command
    that is missing."""
    return built_int8_models()


def load(kind, directory, stem):
    return kind(open_model(ModelFiles(os.path.join(directory, stem + ".tflite")), "cpu"),
                load_model_spec(os.path.join(directory, stem + ".spec.yaml")))


def test_op_report_of_the_float_pose_net_counts_every_op_and_stops_at_the_first():
    _needs_tflite()
    report = op_report(os.path.join(media.models_dir(interpreter=False), "pose_landmark_full.tflite"))
    counts = {o.op: o for o in report.ops}
    assert sum(o.count for o in report.ops) == report.total
    assert not counts["DEQUANTIZE"].supported  # the float16 weights' ops are not Edge TPU ops
    assert counts["CONV_2D"].supported and counts["CONV_2D"].quantised == 0  # listed, but float
    assert report.first_cpu_op == 0 and report.mapped_prefix == 0 and not report.compiled


def test_op_report_of_tiny_int8_and_compiled_models(tmp_path):
    quantised = tiny.write(tmp_path, "q.tflite", tiny.quantised_heatmap_model((8, 8)))
    report = op_report(quantised)
    assert [o.op for o in report.ops] == ["CONV_2D"] and report.ops[0].edgetpu
    assert report.first_cpu_op is None and report.mapped_prefix == report.total == 1
    compiled = op_report(tiny.write(tmp_path, "c_edgetpu.tflite", tiny.edgetpu_like_model((8, 8))))
    assert compiled.compiled and compiled.first_cpu_op is None


def test_op_report_rejects_a_file_that_is_not_tflite(tmp_path):
    _needs_tflite()
    path = tmp_path / "x.tflite"
    path.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match="not a TFLite flatbuffer"):
        op_report(str(path))


def test_supported_op_table_uses_tflite_builtin_names():
    _needs_tflite()
    import tflite

    builtin = {k for k in vars(tflite.BuiltinOperator) if not k.startswith("_")}
    assert set(EDGETPU_OPS) <= builtin


def test_folded_float_model_computes_what_the_fetched_one_does(tmp_path):
    pytest.importorskip("ai_edge_litert.tools.flatbuffer_utils", reason="pip install ai-edge-litert (device extra)")
    from ai_edge_litert.interpreter import Interpreter
    from edgepose.device.quantize import fold_constants

    source = os.path.join(media.models_dir(), "pose_landmark_full.tflite")
    folded = str(tmp_path / "folded.tflite")
    assert fold_constants(source, folded) > 0
    image = video_frames(media.media("astronaut.png")).__next__()
    crop = np.ascontiguousarray(image[:256, :256, ::-1], dtype=np.float32)[None] / 255.0
    outputs = []
    for path in (source, folded):
        interpreter = Interpreter(model_path=path)
        interpreter.allocate_tensors()
        interpreter.set_tensor(interpreter.get_input_details()[0]["index"], crop)
        interpreter.invoke()
        outputs.append({d["name"]: interpreter.get_tensor(d["index"]) for d in interpreter.get_output_details()})
    for name, value in outputs[0].items():
        np.testing.assert_allclose(outputs[1][name], value, rtol=1e-4, atol=1e-3 * (np.abs(value).max() + 1e-6))


def test_int8_models_run_on_the_cpu_interpreter_on_real_frames(int8_dir):
    directory = int8_dir
    detector, int8_detector = load(Detector, directory, "pose_detection"), load(Detector, directory, "pose_detection_int8")
    float_pose, int8_pose = load(PoseNet, directory, "pose_landmark_full"), load(PoseNet, directory,
                                                                             "pose_landmark_full_int8")
    assert int8_pose.model.input.dtype in (np.int8, np.uint8) and int8_pose.input_quant is not None
    assert int8_detector.model.input.dtype in (np.int8, np.uint8)
    frames = [(frame, None) for frame in video_frames(media.media("astronaut.png"))]
    frames += [(frame, None) for frame in video_frames(media.media("vtest.avi"), every=20, limit=4, start=500)]
    error = measure_int8_error(detector, float_pose, int8_pose, frames)
    assert error.frames >= 1 and error.joints > 0
    # Frames of 512 to 768 px with persons of a few hundred px: int8 joints stay within 5 % of the frame.
    assert error.int8_vs_float_px[0] < 0.05 * 512
    boxes = measure_detector_agreement(detector, int8_detector, [frame for frame, _ in frames])
    assert boxes.float_boxes > 0 and boxes.recall >= 0.5 and boxes.precision >= 0.5 and boxes.iou[0] > 0.6, boxes
    assert max(int8_detector.detect(frame).scores.max(initial=0.0) for frame, _ in frames) > 0.6  # not cut at 0.5


def test_detector_agreement_of_a_detector_with_itself_and_with_a_stricter_one():
    directory = media.models_dir()
    detector = load(Detector, directory, "pose_detection")
    frames = list(video_frames(media.media("vtest.avi"), every=20, limit=4, start=505))
    same = measure_detector_agreement(detector, load(Detector, directory, "pose_detection"), frames)
    assert same.frames == 4 and same.float_boxes == same.int8_boxes == same.matched >= 2
    assert same.recall == same.precision == 1.0 and same.iou == (1.0, 1.0)
    best = max(detector.detect(frame).scores.max(initial=0.0) for frame in frames)
    strict = Detector(open_model(ModelFiles(os.path.join(directory, "pose_detection.tflite")), "cpu"),
                      load_model_spec(os.path.join(directory, "pose_detection.spec.yaml")), score_threshold=best)
    fewer = measure_detector_agreement(detector, strict, frames)  # only the best box is left
    assert fewer.int8_boxes == fewer.matched == 1 and fewer.precision == 1.0
    assert fewer.recall == 1.0 / same.float_boxes


def test_int8_pose_net_error_against_the_openpose_reference_is_reported_beside_the_float_one(int8_dir):
    directory = int8_dir
    if not os.path.isdir(os.path.join(POSE2SIM, "videos")):
        pytest.skip("the Pose2Sim demo is not fetched: run tools/fetch-pose2sim-demo.sh")
    error = measure_int8_error(load(Detector, directory, "pose_detection"),
                               load(PoseNet, directory, "pose_landmark_full"),
                               load(PoseNet, directory, "pose_landmark_full_int8"),
                               pose2sim_frames(POSE2SIM, every=30, limit=2))
    assert error.reference_joints > 0
    assert error.float_vs_reference_px is not None and error.int8_vs_reference_px is not None
    assert all(np.isfinite(error.reference_increase))


def test_models_ops_cli_prints_json():
    _needs_tflite()
    model = os.path.join(media.models_dir(interpreter=False), "pose_detection.tflite")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "models", "ops", model, "--json"],
                          capture_output=True, text=True, check=True)
    report = json.loads(done.stdout)
    assert report["total"] == sum(o["count"] for o in report["ops"]) and "coral.ai" in report["source"]


def test_compile_script_says_edgetpu_compiler_is_missing(tmp_path):
    if shutil.which("edgetpu_compiler"):
        pytest.skip("edgetpu_compiler is installed here: the refusal path cannot be shown")
    done = subprocess.run(["bash", SCRIPT, str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 2
    assert "edgetpu_compiler is not installed" in done.stderr and "DEPLOY.md" in done.stderr


def test_rewritten_detector_computes_exactly_what_the_float_one_does_without_depth_to_space(tmp_path):
    pytest.importorskip("ai_edge_litert.tools.flatbuffer_utils", reason="pip install ai-edge-litert (device extra)")
    _needs_tflite()
    from edgepose.device.edgetpu_rewrite import rewrite_depth_to_space

    directory = media.models_dir()
    rewritten = str(tmp_path / "pose_detection.tflite")
    assert rewrite_depth_to_space(os.path.join(directory, "pose_detection.tflite"), rewritten) == 3
    shutil.copy(os.path.join(directory, "pose_detection.spec.yaml"), str(tmp_path))
    ops = {o.op: o.count for o in op_report(rewritten).ops}
    assert "DEPTH_TO_SPACE" not in ops and ops["SPLIT"] == 3
    detectors = [load(Detector, directory, "pose_detection"), load(Detector, str(tmp_path), "pose_detection")]
    frames = list(video_frames(media.media("vtest.avi"), every=20, limit=3, start=505))
    frames.append(next(video_frames(media.media("astronaut.png"))))
    found = 0
    for frame in frames:
        original, moved = (d.detect(frame) for d in detectors)
        assert np.array_equal(original.boxes, moved.boxes) and np.array_equal(original.scores, moved.scores)
        found += len(original.boxes)
    assert found >= len(frames) - 1


def test_int8_detector_is_full_integer_and_the_edgetpu_can_map_all_its_ops(int8_dir):
    _needs_tflite()
    model = open_model(ModelFiles(os.path.join(int8_dir, "pose_detection_int8.tflite")), "cpu")
    assert model.input.dtype == np.int8 and model.input.quantised
    report = op_report(os.path.join(int8_dir, "pose_detection_int8.tflite"))
    ops = {o.op: o for o in report.ops}
    assert "DEQUANTIZE" not in ops and "DEPTH_TO_SPACE" not in ops
    assert report.first_cpu_op is None and report.mapped_prefix == report.total, report
    assert all(o.edgetpu for o in report.ops)
    assert op_report(os.path.join(int8_dir, "pose_landmark_full_int8.tflite")).first_cpu_op is None
    from edgepose.device.quantize import SCORE_LOGIT_FLOOR

    spec = load_model_spec(os.path.join(int8_dir, "pose_detection_int8.spec.yaml"))
    scores = next(t for t in model.outputs if t.name == model.output_name(spec.outputs["scores"]))
    lowest, highest = (np.array([-128, 127]) - scores.zero_point) * scores.scale
    assert -SCORE_LOGIT_FLOOR - scores.scale <= lowest < 0.0 < highest  # not the background anchors' range


def test_quantize_int8_names_an_unknown_algorithm(tmp_path):
    pytest.importorskip("ai_edge_quantizer", reason="pip install -e '.[quantize]'")
    from edgepose.device.quantize import QuantizeError, quantize_int8

    source = os.path.join(media.models_dir(), "pose_detection.tflite")
    with pytest.raises(QuantizeError, match="algorithm 'best'.*min_max"):
        quantize_int8(source, str(tmp_path / "x.tflite"), [np.zeros((1, 224, 224, 3), np.float32)], "best")


def _pose_crops(count):
    """Float pose-net input crops of real frames (vtest.avi's pedestrians), as calibration makes them."""
    from edgepose.device.quantize import pose_inputs

    directory = media.models_dir()
    frames = list(video_frames(media.media("vtest.avi"), every=15, limit=count, start=500))
    return pose_inputs(load(Detector, directory, "pose_detection"), load(PoseNet, directory, "pose_landmark_full"),
                       frames)


def _heatmaps(path, crop):
    from ai_edge_litert.interpreter import Interpreter

    interpreter = Interpreter(model_path=path)
    interpreter.allocate_tensors()
    detail = interpreter.get_input_details()[0]
    if detail["dtype"] == np.float32:
        interpreter.set_tensor(detail["index"], crop)
    else:
        scale, zero = detail["quantization"]
        interpreter.set_tensor(detail["index"], np.clip(np.round(crop / scale + zero), -128, 127).astype(np.int8))
    interpreter.invoke()
    out = next(d for d in interpreter.get_output_details() if d["name"].startswith("Identity_3"))
    value = interpreter.get_tensor(out["index"]).astype(np.float64)
    scale, zero = out["quantization"]
    return (value - zero) * scale if scale else value


def test_equalization_scales_lift_small_channels_only_and_leave_dead_ones():
    from edgepose.device.quantize import equalization_scales

    scale = equalization_scales(np.array([6.0, 3.0, 0.01, 0.0, 1e-6]), fraction=0.5, max_scale=100.0)
    np.testing.assert_allclose(scale, [1.0, 1.0, 100.0, 1.0, 100.0])
    np.testing.assert_allclose(equalization_scales(np.array([4.0, 1.0]), fraction=0.5), [1.0, 2.0])


def test_equalized_pose_net_computes_the_same_and_loses_less_in_int8(tmp_path):
    pytest.importorskip("ai_edge_quantizer", reason="pip install -e '.[quantize]'")
    from edgepose.device.quantize import equalize_activations, fold_constants, quantize_int8

    crops = _pose_crops(6)
    assert len(crops) >= 4, "vtest.avi frames 500- should show pedestrians"
    calibration, held_out = crops[:-2], crops[-2:]
    source = os.path.join(media.models_dir(), "pose_landmark_full.tflite")
    folded, equalized = str(tmp_path / "folded.tflite"), str(tmp_path / "equalized.tflite")
    fold_constants(source, folded)
    assert equalize_activations(folded, equalized, calibration) > 0
    for crop in calibration[:2]:  # the same function in float (exactly, on the inputs the maxima came from)
        reference = _heatmaps(folded, crop)
        np.testing.assert_allclose(_heatmaps(equalized, crop), reference, atol=1e-3 * np.abs(reference).max())
    errors = {}
    for equalize in (False, True):
        target = str(tmp_path / ("int8_%s.tflite" % equalize))
        quantize_int8(source, target, calibration, equalize=equalize)
        errors[equalize] = np.mean([np.linalg.norm(_heatmaps(target, c) - _heatmaps(folded, c))
                                    / np.linalg.norm(_heatmaps(folded, c)) for c in held_out])
    assert errors[True] < errors[False], errors
