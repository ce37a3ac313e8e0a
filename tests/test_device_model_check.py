"""Heatmap convention of the real BlazePose landmark model: the spec's map agrees with the model's regression
output and with the mirror test on real frames; the old cell-centre default does not (so the check can fail)."""
import glob
import itertools
import os

import helpers_device_media as media
import pytest
from edgepose.device import models_fetch
from edgepose.device.detector import Detector
from edgepose.device.model_check import check_convention, video_frames
from edgepose.device.model_spec import load_model_spec, parse_model_spec
from edgepose.device.posenet import PoseNet
from edgepose.device.runtime import ModelFiles, open_model

POSE2SIM = os.path.join(media.ROOT, ".cache", "pose2sim", "videos")


def frames():
    """Real frames: the portrait recording when fetched, else vtest.avi's pedestrians; and the astronaut."""
    videos = sorted(glob.glob(os.path.join(POSE2SIM, "*.mp4")))[:2]
    sources = [video_frames(path, every=20, limit=6) for path in videos]
    if not sources:
        sources = [video_frames(media.media("vtest.avi"), every=10, limit=12, start=500)]
    return itertools.chain(video_frames(media.media("astronaut.png")), *sources)


@pytest.fixture(scope="module")
def models():
    directory = media.models_dir()
    detector = Detector(open_model(ModelFiles(directory + "/pose_detection.tflite"), "cpu"),
                        load_model_spec(directory + "/pose_detection.spec.yaml"))
    return detector, directory + "/pose_landmark_full.tflite"


def posenet(model_path, spec):
    return PoseNet(open_model(ModelFiles(model_path), "cpu"), parse_model_spec(spec))


def test_fetched_spec_agrees_with_the_regression_head_and_the_mirror_test(models):
    detector, model_path = models
    result = check_convention(detector, posenet(model_path, models_fetch.POSE_SPEC), frames())
    assert result.frames >= 3 and result.joints >= 60
    assert max(abs(v) for v in result.median_cells) < 0.25, result
    assert abs(result.flip_error_px) <= 0.5, result


def test_cell_centre_default_is_half_a_cell_off_for_blazepose(models):
    detector, model_path = models
    spec = dict(models_fetch.POSE_SPEC, heatmap={k: v for k, v in models_fetch.POSE_SPEC["heatmap"].items()
                                                 if k not in ("stride", "offset_px")})
    result = check_convention(detector, posenet(model_path, spec), frames())
    assert result.offset_px == (1.5, 1.5)  # the default: the centre of input px 4k .. 4k + 3
    assert min(result.median_cells) > 0.3, result  # about half a cell right of and below the regression
    assert result.flip_error_px == pytest.approx(2.0, abs=0.5)
    assert max(abs(v + 0.5) for v in result.suggested_offset_px) < 1.0


def test_spec_without_regression_cannot_be_checked(models):
    detector, model_path = models
    spec = {k: v for k, v in models_fetch.POSE_SPEC.items() if k != "regression"}
    with pytest.raises(ValueError, match="names no regression output"):
        check_convention(detector, posenet(model_path, spec), frames())


def test_heatmap_map_defaults_to_cell_centres_and_takes_the_spec_values():
    from edgepose.device.model_spec import SpecError
    from edgepose.device.posenet import heatmap_to_input

    base = {"kind": "pose", "input": {"height": 256, "width": 192, "range": [0.0, 1.0]},
            "heatmap": {"output": 0, "layout": "coco17"}}
    default = heatmap_to_input(parse_model_spec(base), (256, 192), (64, 48))
    assert default.tolist() == [[4.0, 0.0, 1.5], [0.0, 4.0, 1.5]]
    spec = dict(base, heatmap=dict(base["heatmap"], stride=4, offset_px=-0.5),
                regression={"output": "Identity", "values_per_joint": 5, "offset_px": -0.5})
    parsed = parse_model_spec(spec)
    assert heatmap_to_input(parsed, (256, 192), (64, 48)).tolist() == [[4.0, 0.0, -0.5], [0.0, 4.0, -0.5]]
    assert parsed.regression == ("Identity", 5, -0.5)
    with pytest.raises(SpecError, match="heatmap.stride must be a positive number, got 0"):
        parse_model_spec(dict(base, heatmap=dict(base["heatmap"], stride=0)))
    with pytest.raises(SpecError, match="regression.values_per_joint must be an integer >= 2"):
        parse_model_spec(dict(spec, regression={"output": 0, "values_per_joint": 1}))


def test_models_check_command_reports_agreement_as_json(models, capsys):
    import json

    from edgepose.cli.main import main

    videos = sorted(glob.glob(os.path.join(POSE2SIM, "*.mp4")))[:1] or [media.media("vtest.avi")]
    code = main(["models", "check", "--dir", media.models_dir(), "--media", media.media("astronaut.png")] + videos
                + ["--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["agree"] is True
    assert report["offset_px"] == [-0.5, -0.5] and report["joints"] >= 20
