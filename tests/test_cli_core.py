"""The `edgepose` command itself: help, config check and bench wire, as a real subprocess."""
import json
import os
import re
import subprocess
import sys

import pytest
from edgepose.cli.main import build_parser


def edgepose(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True, timeout=120)


def test_help_lists_commands():
    result = edgepose("--help")
    assert result.returncode == 0 and "config" in result.stdout and "bench" in result.stdout


def test_a_bad_argument_is_one_line_naming_it_and_the_help_at_every_level():
    cases = ((["demo", "--seconds", "abc"], "edgepose demo", "--seconds"), (["demo", "--rig", "x"], "edgepose demo", "--rig"),
             (["replay"], "edgepose replay", "--out"), (["bogus"], "edgepose", "bogus"),
             (["bench", "device", "--runs"], "edgepose bench device", "--runs"))
    for args, prog, named in cases:
        result = edgepose(*args)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1, (args, result.stderr)
        assert lines[0].startswith(prog + ": error: ") and named in lines[0], (args, lines)
        assert lines[0].endswith("(`%s --help` lists the options)" % prog), (args, lines)


def test_config_check_prints_effective_config_and_fails_in_one_line(tmp_path):
    good = tmp_path / "s.yaml"
    good.write_text("sensor: {id: cam4}\n")
    result = edgepose("config", "check", str(good), "--json", "--no-files")
    assert result.returncode == 0
    assert json.loads(result.stdout)["sensor"]["id"] == "cam4"
    bad = tmp_path / "b.yaml"
    bad.write_text("camera: {fps: thirty}\n")
    result = edgepose("config", "check", str(bad))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        'edgepose: error: %s: camera.fps: expected an integer from 1 to 1000, got "thirty"' % bad]


def test_config_check_names_every_missing_input_file_but_not_outputs(tmp_path):
    (tmp_path / "rig.toml").write_text("")
    config = tmp_path / "backend.yaml"
    config.write_text("calibration: rig.toml\nsecurity: {mode: plain}\noutput: {jsonl: out/poses.jsonl}\n")
    assert edgepose("config", "check", str(config)).returncode == 0
    config.write_text("calibration: nowhere.toml\nsecurity: {mode: curve, secret_key: k/backend.key_secret}\n")
    result = edgepose("config", "check", str(config))
    assert result.returncode == 2
    assert "calibration: %s does not exist" % (tmp_path / "nowhere.toml") in result.stderr
    assert "security.secret_key: %s does not exist" % (tmp_path / "k" / "backend.key_secret") in result.stderr
    sensor = tmp_path / "sensor.yaml"
    sensor.write_text("security: {mode: plain}\nmodels: {pose: {cpu: missing.tflite}}\n")
    result = edgepose("config", "check", str(sensor))
    assert result.returncode == 2 and "models.pose.cpu: %s does not exist" % (tmp_path / "missing.tflite") in result.stderr
    assert "security." not in result.stderr


def test_bench_wire_json_reports_sizes():
    result = edgepose("bench", "wire", "--json")
    assert result.returncode == 0
    sizes = json.loads(result.stdout)["frame2d_bytes"]
    assert set(sizes) == {"1", "6"} and 0 < sizes["1"] < sizes["6"]


def test_config_keys_lists_every_key_with_its_default():
    result = edgepose("config", "keys", "--kind", "backend")
    assert result.returncode == 0
    assert "sync.max_skew_s (default 0.067): " in result.stdout
    assert "feedback.alpha (default 0.056): " in edgepose("config", "keys").stdout


def test_version_is_the_release_in_pyproject():
    with open(os.path.join(os.path.dirname(__file__), "..", "pyproject.toml")) as handle:
        release = re.search(r'(?m)^version = "([^"]+)"', handle.read()).group(1)
    result = edgepose("--version")
    assert result.returncode == 0 and result.stdout.strip() == "edgepose " + release


def test_global_options_work_before_and_after_the_subcommand():
    parser = build_parser()
    assert parser.parse_args(["config", "keys"]).log_level == "INFO"
    assert parser.parse_args(["--log-level", "ERROR", "config", "keys"]).log_level == "ERROR"
    assert parser.parse_args(["config", "keys", "--log-level", "DEBUG"]).log_level == "DEBUG"
    assert parser.parse_args(["fleet", "status", "--log-level", "WARNING"]).log_level == "WARNING"


def test_config_check_refuses_a_tcp_port_zeromq_would_bind_elsewhere(tmp_path):
    """ZeroMQ binds tcp://*:99999 on port 34463 (mod 65536), :-1 on 65535 and :0 on any free port: such
    configs passed the check, and the backend ran on a port nobody had written down."""
    config = tmp_path / "backend.yaml"
    for port in ("99999", "-1", "0", "", "x"):
        config.write_text("security: {mode: plain}\nendpoints: {frames: 'tcp://*:%s'}\n" % port)
        result = edgepose("config", "check", str(config), "--no-files")
        assert result.returncode == 2 and result.stderr.strip().splitlines() == [
            'edgepose: error: %s: endpoints.frames: expected a tcp port from 1 to 65535 (or * for any free one) '
            'after the host, such as tcp://host:5555, got "tcp://*:%s"' % (config, port)]
    for good in ("tcp://*:65535", "tcp://127.0.0.1:*", "tcp://[::1]:5555", "ipc:///tmp/frames"):
        config.write_text("security: {mode: plain}\nendpoints: {frames: '%s'}\n" % good)
        assert edgepose("config", "check", str(config), "--no-files").returncode == 0, good


@pytest.mark.parametrize("args, message", [
    (["fleet", "status", "--plain", "--timeout", "nan"], "argument --timeout: --timeout must be a finite positive "
                                                        "number, got 'nan'"),
    (["fleet", "push", "--plain", "--sensor", "s", "x.yaml", "--timeout", "-1"],
     "argument --timeout: --timeout must be a finite positive number, got '-1'"),
    (["fleet", "rollback", "--plain", "--sensor", "s", "--timeout", "inf"],
     "argument --timeout: --timeout must be a finite positive number, got 'inf'"),
    (["fleet", "serve", "--plain", "--resend-s", "nan"], "argument --resend-s: --resend-s must be a finite positive "
                                                        "number, got 'nan'"),
    (["record", "--config", "b.yaml", "--out", "x.mcap", "--seconds", "nan"], "--seconds must be >= 0, got nan"),
    (["models", "check", "--tolerance-cells", "nan"], "argument --tolerance-cells: --tolerance-cells must be a "
                                                      "finite positive number, got 'nan'")])
def test_waits_that_are_not_finite_and_positive_are_refused(tmp_path, args, message):
    """fleet --timeout nan or inf raised a traceback (cannot convert to integer) and -1 waited forever;
    fleet serve --resend-s nan never re-offered a config; record --seconds nan never stopped; models check
    --tolerance-cells nan or -1 failed every spec as DISAGREE."""
    result = edgepose(*args, "--state", str(tmp_path)) if args[0] == "fleet" else edgepose(*args)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stderr


def test_fleet_endpoints_are_checked_before_use(tmp_path):
    """fleet --admin-endpoint bogus raised ZMQError as a traceback, and ports past 65535 were taken modulo
    65536 (fleet serve --endpoint tcp://127.0.0.1:99999 served on 34463, --backend read from it)."""
    for name in ("admin", "fleet"):
        assert edgepose("keys", "generate", name, "--dir", str(tmp_path / "keys")).returncode == 0
    for args, message in (
            (["status", "--admin-endpoint", "bogus"], "argument --admin-endpoint: --admin-endpoint 'bogus': "
                                                      "expected a ZeroMQ endpoint such as tcp://host:5555"),
            (["status", "--admin-endpoint", "tcp://no host:5561"], "edgepose: error: admin endpoint tcp://no host:"
                                                                   "5561: cannot connect (Invalid argument"),
            (["serve", "--plain", "--endpoint", "tcp://127.0.0.1:99999"],
             "argument --endpoint: --endpoint 'tcp://127.0.0.1:99999': expected a tcp port from 1 to 65535"),
            (["serve", "--plain", "--backend", "tcp://127.0.0.1:99999"],
             "edgepose: error: fleet serve: --backend 'tcp://127.0.0.1:99999' is not a ZeroMQ endpoint")):
        result = edgepose("--log-level", "ERROR", "fleet", *args, "--state", str(tmp_path))
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
        assert message in result.stderr.strip().splitlines()[-1]


PROBLEM = "not valid YAML at line 2, column 1: expected the node content, but found '<stream end>'"


def _bad_yaml(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras: [\n")
    return bad


def _assert_one_line(args, message):
    result = edgepose("--log-level", "ERROR", *args)
    assert result.returncode == 2 and result.stderr.strip().splitlines() == ["edgepose: error: " + message], result.stderr


def test_yaml_errors_are_one_line_wherever_yaml_is_read(tmp_path):
    """PyYAML's message spans lines (the place, then the offending line drawn with a caret): calibration,
    --errors, fleet and model spec errors printed it as is."""
    bad = _bad_yaml(tmp_path)
    for args, message in (
            (["calibration", "convert", str(bad), str(tmp_path / "x.toml")], "%s: %s" % (bad, PROBLEM)),
            (["sim", "detections", "--errors", str(bad), "--out", str(tmp_path / "sim")], "--errors %s: %s" % (bad, PROBLEM)),
            (["fleet", "serve", "--plain", "--state", str(tmp_path), "--config", str(bad)],
             "fleet config %s: %s" % (bad, PROBLEM))):
        _assert_one_line(args, message)


def test_yaml_errors_of_the_zones_are_one_line(tmp_path):
    """The merger's config printed PyYAML's message as is; zones play raised it as a traceback."""
    pytest.importorskip("numba", reason="the zones run the backend: pip install 'edgepose[backend]'")
    bad = _bad_yaml(tmp_path)
    (tmp_path / "split").mkdir()
    (tmp_path / "split" / "zones.yaml").write_text("zones: [\n")
    _assert_one_line(["zones", "merge", "--config", str(bad)], "%s: %s" % (bad, PROBLEM))
    _assert_one_line(["zones", "play", "--split", str(tmp_path / "split"), "--openpose", str(tmp_path), "--layout",
                      "coco17", "--fps", "10"], "--split %s: zones.yaml is %s" % (tmp_path / "split", PROBLEM))


def test_provision_names_a_bad_inventory_in_one_line(tmp_path):
    """The inventory's YAML error was PyYAML's own message, over four lines."""
    (tmp_path / "inventory.yaml").write_text("boards: [\n")
    result = edgepose("provision", "--inventory", str(tmp_path / "inventory.yaml"), "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        "edgepose: error: inventory %s is not valid YAML at line 2, column 1: expected the node content, but found "
        "'<stream end>'" % (tmp_path / "inventory.yaml")]


def test_keys_generate_names_a_dir_it_cannot_write(tmp_path):
    """An OSError came out as '[Errno 17] File exists: ...', naming neither --dir nor the fix."""
    (tmp_path / "file").write_text("")
    for folder, reason in ((tmp_path / "file", "File exists"), (tmp_path / "file" / "keys", "Not a directory")):
        result = edgepose("keys", "generate", "cam1", "--dir", str(folder))
        assert result.returncode == 2 and result.stderr.strip().splitlines() == [
            "edgepose: error: --dir %s: cannot write the keys there (%s); pick a writable folder" % (folder, reason)]


def test_fleet_serve_names_a_state_folder_it_cannot_use(tmp_path):
    """A file as --state gave '[Errno 20] Not a directory: 'STATE/sensors'', naming neither --state nor the fix."""
    (tmp_path / "file").write_text("")
    result = edgepose("--log-level", "ERROR", "fleet", "serve", "--plain", "--state", str(tmp_path / "file"))
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        "edgepose: error: --state %s: cannot keep the fleet's state there (Not a directory: %s); pick a writable "
        "folder" % (tmp_path / "file", tmp_path / "file" / "sensors")]
