"""Config loading: defaults, merging, and errors that name the file, key, value and what is allowed."""
import pytest
from edgepose.proto import config
from edgepose.proto.config_schema import describe
from edgepose.proto.config_sensor import SENSOR_SCHEMA


def write(tmp_path, text, name="sensor.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_empty_sensor_file_gives_the_reference_defaults(tmp_path):
    effective = config.load_sensor_config(write(tmp_path, ""))
    assert effective["detector"] == {"period_s": 1.0, "score_threshold": 0.5, "nms_iou": 0.4}
    assert effective["feedback"]["alpha"] == 0.056 and effective["feedback"]["beta"] == 0.876
    assert effective["heatmap"]["cov_window"] == 15


def test_values_merge_over_defaults_and_paths_resolve_next_to_the_file(tmp_path):
    path = write(tmp_path, "sensor: {id: ceiling-3}\ncamera: {fps: 15}\nmodels: {pose: {cpu: m/pose.tflite}}\n")
    effective = config.load_sensor_config(path)
    assert effective["sensor"]["id"] == "ceiling-3"
    assert effective["camera"] == {"source": "/dev/video0", "width": 640, "height": 480, "fps": 15}
    assert effective["models"]["pose"]["cpu"] == str(tmp_path / "m" / "pose.tflite")


@pytest.mark.parametrize("text, message", [
    ("camera: {fps: thirty}", 'camera.fps: expected an integer from 1 to 1000, got "thirty"'),
    ("camera: {fps: true}", "camera.fps: expected an integer from 1 to 1000, got true"),
    ("camera: {fps: 100000000000000000000000}", "camera.fps: expected an integer from 1 to 1000, got 1"),
    ("camera: {width: 100000000000000000000000}", "camera.width: expected an integer from 1 to 16384, got 1"),
    ("camera: {height: 0}", "camera.height: expected an integer from 1 to 16384, got 0"),
    ("camera: {fsp: 30}", "camera.fsp: unknown key; known keys at camera: fps, height, source, width"),
    ("colour: red", "colour: unknown key"),
    ("camera: 5", "camera: expected a mapping of keys, got 5"),
    ("runtime: {device: tpu}", "runtime.device: expected one of auto, cpu, pci:0, usb, :0"),
    ("feedback: {alpha: 0.5, beta: 0.6}", "feedback.alpha + feedback.beta: expected a sum below 1"),
    ("feedback: {alpha: 1.0}", "feedback.alpha: expected a number in [0, 1)"),
    ("sender: {endpoint: localhost}", "sender.endpoint: expected a ZeroMQ endpoint"),
    ("sensor: {id: 'a b'}", "sensor.id: expected 1 to 64 letters"),
    ("camera: {fps: [1", "not valid YAML at line 1"),
    ("- 1\n- 2", "top level: expected a mapping of keys"),
])
def test_errors_name_file_key_value_and_allowed(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(config.ConfigError) as error:
        config.load_sensor_config(path)
    assert str(error.value).startswith(path + ": ")
    assert message in str(error.value)


def test_oversized_and_unreadable_files(tmp_path):
    with pytest.raises(config.ConfigError, match="larger than"):
        config.parse_sensor_config("# " + "x" * config.MAX_CONFIG_BYTES, "offer v9")
    with pytest.raises(config.ConfigError, match="cannot read"):
        config.load_sensor_config(str(tmp_path / "missing.yaml"))
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe")
    with pytest.raises(config.ConfigError, match="not UTF-8"):
        config.load_sensor_config(str(tmp_path / "bin.yaml"))


def test_yaml_tags_that_build_objects_are_refused():
    with pytest.raises(config.ConfigError, match="not valid YAML"):
        config.parse_sensor_config("camera: !!python/object/apply:os.system ['true']")


def test_backend_config_and_kind_detection(tmp_path):
    path = write(tmp_path, "calibration: cal.toml\nsync: {max_skew_s: 0.05}\n", "backend.yaml")
    assert config.detect_kind(path) == "backend"
    effective = config.load_backend_config(path)
    assert effective["calibration"] == str(tmp_path / "cal.toml")
    assert effective["sync"] == {"max_skew_s": 0.05, "max_wait_s": 0.1, "sensor_timeout_s": 2.0, "max_future_s": 0.5,
                                  "max_past_s": 30.0, "max_publish_age_s": 1.0}
    assert config.detect_kind(write(tmp_path, "camera: {fps: 5}")) == "sensor"
    with pytest.raises(config.ConfigError, match="--kind"):
        config.detect_kind(write(tmp_path, "version: 3"))


def test_every_key_is_documented():
    lines = describe(SENSOR_SCHEMA)
    assert any(line.startswith("feedback.alpha (default 0.056): ") for line in lines)
    assert all(line.split(": ", 1)[1] for line in lines)


@pytest.mark.parametrize("name", ["sensor.example.yaml", "backend.example.yaml"])
def test_example_configs_are_valid(name):
    import os
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", name)
    assert config.detect_kind(path) in ("sensor", "backend")
    (config.load_sensor_config if name.startswith("sensor") else config.load_backend_config)(path)


def test_the_backend_example_is_calibrated_by_the_fetched_shelf_fixture():
    """configs/backend.example.yaml is the Shelf rig: its calibration is where tools/fetch-shelf-campus.sh puts
    the fixture (a path of another machine's layout leaves `config check` failing on every checkout)."""
    import os
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    effective = config.load_backend_config(os.path.join(root, "configs", "backend.example.yaml"))
    assert effective["calibration"] == os.path.join(root, ".cache", "shelf-campus", "shelf", "calibration_shelf.json")
