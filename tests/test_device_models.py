"""Model spec validation and `edgepose models fetch` (caching, hash checks, the written specs)."""
import copy
import os
import shutil
import subprocess
import sys
import zipfile

import helpers_device_media as media
import pytest
import yaml
from edgepose.device import models_fetch
from edgepose.device.model_spec import DetectorSpec, PoseSpec, SpecError, load_model_spec, parse_model_spec
from edgepose.device.models_fetch import DETECTOR_SPEC, POSE_SPEC, SOURCES, FetchError, fetch_models
from edgepose.proto.joints import TO_COCO17


def test_fetch_specs_are_valid():
    detector = parse_model_spec(DETECTOR_SPEC)
    pose = parse_model_spec(POSE_SPEC)
    assert isinstance(detector, DetectorSpec) and detector.decoding.num_boxes == 2254
    assert isinstance(pose, PoseSpec) and pose.channels == TO_COCO17["blazepose33"]
    assert pose.activation == "sigmoid"


def edited(spec, path, value):
    """A deep copy of `spec` with the dotted key `path` set to `value` (or removed when value is None)."""
    spec = copy.deepcopy(spec)
    keys = path.split(".")
    node = spec
    for key in keys[:-1]:
        node = node[key]
    if value is None:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return spec


@pytest.mark.parametrize("spec,path,value,message", [
    (DETECTOR_SPEC, "kind", "segmenter", "kind must be one of detector, pose"),
    (DETECTOR_SPEC, "input.height", None, "input.height must be given"),
    (DETECTOR_SPEC, "input.range", [1.0, -1.0], "input.range must be .low, high. with low < high"),
    (DETECTOR_SPEC, "input.colour", "rbg", "input.colour must be one of rgb, bgr"),
    (DETECTOR_SPEC, "anchors.strides", [8, 16], "anchors.strides must be a list of 5 integers"),
    (DETECTOR_SPEC, "anchors.min_scale", "small", "anchors.min_scale must be a positive number"),
    (DETECTOR_SPEC, "decoding.num_coords", 8, "decoding.num_coords must be >= 12"),
    (DETECTOR_SPEC, "decoding.sigmoid_score", "yes", "decoding.sigmoid_score must be true or false"),
    (DETECTOR_SPEC, "person_box.scale_keypoint", 4, "person_box.scale_keypoint must be < num_keypoints"),
    (DETECTOR_SPEC, "outputs.scores", None, "outputs.scores must be given"),
    (DETECTOR_SPEC, "anchors.strides_", [8], "anchors.strides_ must be absent .unknown key"),
    (POSE_SPEC, "heatmap.channels", [0] * 17, "heatmap.layout must be given, or else `channels`"),
    (POSE_SPEC, "heatmap.layout", "coco19", "heatmap.layout must be one of"),
    (POSE_SPEC, "heatmap.activation", "softmax", "heatmap.activation must be one of sigmoid, none"),
])
def test_spec_errors_name_key_and_fix(spec, path, value, message):
    with pytest.raises(SpecError, match=message + ".*models fetch"):
        parse_model_spec(edited(spec, path, value), "my.yaml")


def test_channel_map_must_cover_coco17():
    spec = edited(edited(POSE_SPEC, "heatmap.layout", None), "heatmap.channels", [0] * 16)
    with pytest.raises(SpecError, match="heatmap.channels must be a list of 17 integers"):
        parse_model_spec(spec)
    assert parse_model_spec(edited(spec, "heatmap.channels", list(range(16)) + [-1])).channels[-1] == -1


def test_load_model_spec_file_errors(tmp_path):
    with pytest.raises(SpecError, match="cannot be read"):
        load_model_spec(str(tmp_path / "none.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: [pose\n")
    with pytest.raises(SpecError) as error:
        load_model_spec(str(bad))
    assert str(error.value) == ("model spec %s is not valid YAML at line 2, column 1: expected ',' or ']', but got "
                                "'<stream end>'; fix or re-write it with `edgepose models fetch`" % bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(SpecError, match="the file must be a mapping"):
        load_model_spec(str(bad))


def fake_wheel(path, members):
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return str(path)


def test_extract_checks_the_hash(tmp_path):
    source = SOURCES[0]
    wheel = fake_wheel(tmp_path / "mediapipe.whl", {source.member: b"not the model"})
    with pytest.raises(FetchError, match="sha256 .* expected %s" % source.sha256):
        models_fetch._extract(wheel, source, str(tmp_path / source.file))
    assert not os.path.exists(str(tmp_path / source.file))
    with pytest.raises(FetchError, match="has no"):
        models_fetch._extract(fake_wheel(tmp_path / "empty.whl", {"x": b""}), source, str(tmp_path / "y"))


def test_failed_download_is_a_fetch_error(tmp_path):
    # An interpreter that is not there: pip cannot run, and the error says what to do.
    with pytest.raises(FetchError, match="pip could not download mediapipe==0.10.21.*models fetch"):
        fetch_models(str(tmp_path), python=str(tmp_path / "no-python"))


def test_cached_models_are_not_fetched_again(tmp_path):
    directory = media.models_dir(interpreter=False)
    for source in SOURCES:
        shutil.copy(os.path.join(directory, source.file), str(tmp_path / source.file))
    # No pip here: fetching anything would fail.
    fetched = fetch_models(str(tmp_path), python=str(tmp_path / "no-python"))
    assert [m.downloaded for m in fetched] == [False, False]
    for m in fetched:
        assert models_fetch.sha256_of(m.path) == m.sha256
        assert load_model_spec(m.spec).name == yaml.safe_load(open(m.spec))["name"]
    # A damaged model is noticed and fetched again (which fails here without pip).
    with open(fetched[1].path, "r+b") as f:
        f.write(b"\0" * 16)
    with pytest.raises(FetchError):
        fetch_models(str(tmp_path), python=str(tmp_path / "no-python"))


def test_cli_models_fetch_json(tmp_path):
    directory = media.models_dir(interpreter=False)
    for source in SOURCES:
        shutil.copy(os.path.join(directory, source.file), str(tmp_path / source.file))
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "models", "fetch", "--dir", str(tmp_path), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = yaml.safe_load(done.stdout)
    assert set(report) == {"detector", "pose"}
    assert report["pose"]["downloaded"] is False and os.path.isfile(report["pose"]["spec"])


def test_default_models_dir_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("EDGEPOSE_MODELS", str(tmp_path))
    assert models_fetch.default_models_dir() == str(tmp_path)
    monkeypatch.delenv("EDGEPOSE_MODELS")
    assert models_fetch.default_models_dir().endswith("models")


def test_cli_bench_models_reports_figures():
    directory = media.models_dir()
    video = media.media("vtest.avi")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "models", "--dir", directory, "--video", video,
                           "--frames", "2", "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    figures = yaml.safe_load(done.stdout)
    assert figures["frames"] == 2 and figures["detect_ms"] > 0 and figures["fps"] > 0
    assert figures["backend"]["pose"].startswith("cpu")
