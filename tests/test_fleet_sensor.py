"""Remote configuration end to end over CURVE: `edgepose fleet serve` and its CLI as subprocesses, a sensor
process running the real app loop, pipeline and config agent (simulated detector/pose stages), and a test
backend receiving its frames and publishing feedback."""
import os

import pytest
import yaml
from edgepose.proto.config import MAX_CONFIG_BYTES, load_sensor_config
from helpers_fleet import PERSON, WRONG_NOSE_PX, Backend, Fleet, Site, nose_u, sensor_yaml, start_sensor, stop_process
from helpers_fleet import write_images as write_frames

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run

NOSE_U = PERSON[0, 0]


@pytest.fixture
def deployment(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    backend = Backend(site)
    config = tmp_path / "sensor" / "sensor.yaml"
    config.parent.mkdir()
    config.write_text(sensor_yaml(site, fleet, backend, write_frames(str(tmp_path / "frames"))))
    sensor = start_sensor(str(config))
    yield site, fleet, backend, config, sensor
    out, err = stop_process(sensor)
    fleet.stop()
    backend.close()
    print(err[-4000:])


def variant(config, drop=("version",), **sections):
    """The sensor's config file with `sections` merged in (and the `drop` keys left out), as YAML."""
    doc = yaml.safe_load(config.read_text())
    for key in drop:
        doc.pop(key, None)
    for key, values in sections.items():
        doc[key] = dict(doc.get(key, {}), **values)
    return yaml.safe_dump(doc)


def push(fleet, tmp_path, text, *target):
    path = tmp_path / "push.yaml"
    path.write_text(text)
    return fleet.command("push", *(target or ("--sensor", "cam1")), str(path))


def test_push_applies_live_gains_on_the_next_frames_and_status_shows_it(deployment, tmp_path):
    site, fleet, backend, config, sensor = deployment
    # Default gains: the feedback (the true nose) beats the detector's stronger wrong peak.
    backend.wait_frames(lambda f: f.config_version == 1 and nose_u(f) is not None and abs(nose_u(f) - NOSE_U) < 3)
    fleet.wait_for(lambda t: t.get("cam1", {}).get("online") and t["cam1"]["version"] == 1)
    code, out, err = push(fleet, tmp_path, variant(config, feedback={"alpha": 0.0, "beta": 0.0}))
    assert code == 0, err
    assert "version 2" in out
    table = fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("version") == 2)
    assert table["cam1"]["last_ack"] == {"version": 2, "result": "APPLIED", "error": ""}
    assert table["cam1"]["version"] == 2 and table["cam1"]["online"]
    # No feedback weight: the wrong peak wins on the following frames, which carry the new version.
    backend.wait_frames(lambda f: f.config_version == 2 and nose_u(f) is not None and abs(nose_u(f) - NOSE_U - WRONG_NOSE_PX) < 3)
    seqs = [f.seq for f in backend.frames]
    switch = [f.config_version for f in backend.frames].index(2)
    assert seqs[switch - 5:switch + 5] == list(range(seqs[switch - 5], seqs[switch - 5] + 10))  # no frame lost
    on_disk = load_sensor_config(str(config))
    assert on_disk["version"] == 2 and on_disk["feedback"]["alpha"] == 0.0 and on_disk["feedback"]["beta"] == 0.0
    assert (config.parent / "sensor.yaml.good").read_text() == config.read_text()
    table = fleet.wait_for(lambda t: t["cam1"]["fps"] is not None and t["cam1"]["fps"] > 5)
    assert table["cam1"]["uptime_s"] > 0 and table["cam1"]["drops"] is not None
    code, out, _ = fleet.command("status")
    assert code == 0 and "cam1" in out and "v2 APPLIED" in out
    assert sensor.poll() is None


def test_rollback_offers_the_previous_config_again(deployment, tmp_path):
    site, fleet, backend, config, sensor = deployment
    backend.wait_frames(lambda f: f.config_version == 1)
    fleet.wait_for(lambda t: t.get("cam1", {}).get("version") == 1)
    assert push(fleet, tmp_path, variant(config, feedback={"alpha": 0.05, "beta": 0.9}))[0] == 0
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("version") == 2)
    assert push(fleet, tmp_path, variant(config, feedback={"alpha": 0.0, "beta": 0.0}))[0] == 0
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("version") == 3)
    backend.wait_frames(lambda f: f.config_version == 3 and nose_u(f) is not None and abs(nose_u(f) - NOSE_U - WRONG_NOSE_PX) < 3)
    code, out, err = fleet.command("rollback", "--sensor", "cam1")
    assert code == 0, err
    assert "version 4" in out and "version 2" in out
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("version") == 4
                   and t["cam1"]["last_ack"]["result"] == "APPLIED")
    backend.wait_frames(lambda f: f.config_version == 4 and nose_u(f) is not None and abs(nose_u(f) - NOSE_U) < 3)
    assert load_sensor_config(str(config))["feedback"]["beta"] == 0.9


REFUSED = [
    ("camera: {fps: [}\n", "not valid YAML"),
    ("camera: {fps: thirty}\n", "camera.fps: expected an integer from 1 to 1000"),
    ("feedback: {alpha: 0.5, beta: 0.6}\n", "feedback.alpha + feedback.beta"),
    ("version: 1\n", "version 1 is not above the current version"),
    ("# " + "x" * MAX_CONFIG_BYTES + "\n", "larger than the"),
    ("sensor: {id: cam2}\n", "is not the target sensor"),
]


def test_push_refuses_bad_configs_with_the_config_check_message(deployment, tmp_path):
    site, fleet, backend, config, sensor = deployment
    fleet.wait_for(lambda t: t.get("cam1", {}).get("version") == 1)
    for text, message in REFUSED:
        code, out, err = push(fleet, tmp_path, text)
        assert code == 2 and message in err, err
    assert load_sensor_config(str(config))["version"] == 1
    assert fleet.status()["cam1"]["desired_version"] is None


def test_push_all_reaches_the_sensor_and_is_kept_for_later_sensors(deployment, tmp_path):
    site, fleet, backend, config, sensor = deployment
    fleet.wait_for(lambda t: t.get("cam1", {}).get("version") == 1)
    code, out, err = push(fleet, tmp_path, variant(config, drop=("version", "sensor"), detector={"period_s": 0.5}),
                          "--all")
    assert code == 0, err
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("result") == "APPLIED")
    assert load_sensor_config(str(config))["detector"]["period_s"] == 0.5
    stored = yaml.safe_load(open(os.path.join(site.state, "all.json")))
    assert stored["version"] == 2 and "period_s: 0.5" in stored["yaml"]


def test_process_level_change_is_acked_then_the_sensor_exits_for_systemd(deployment, tmp_path):
    site, fleet, backend, config, sensor = deployment
    fleet.wait_for(lambda t: t.get("cam1", {}).get("version") == 1)
    assert push(fleet, tmp_path, variant(config, camera={"fps": 15}))[0] == 0
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("result") == "APPLIED")
    sensor.wait(15)
    assert sensor.returncode == 3  # Restart=on-failure starts it again, with the new file
    assert load_sensor_config(str(config))["camera"]["fps"] == 15


def test_device_run_puts_the_last_known_good_back_when_a_new_config_fails_at_start(tmp_path):
    from helpers_fleet import cli

    config = tmp_path / "sensor.yaml"
    good = "version: 4\nsecurity: {mode: plain}\ncamera: {source: %s}\n" % write_frames(str(tmp_path / "frames"), 3)
    (tmp_path / "sensor.yaml.good").write_text(good)
    config.write_text("version: 5\nsecurity: {mode: plain}\ncamera: {source: /dev/video99}\n")
    code, _, err = cli("device", "run", "--config", config)
    assert code == 3 and "restored the last known good config" in err, err
    assert config.read_text() == good
    code, _, err = cli("device", "run", "--config", config.parent / "missing.yaml")
    assert code == 2  # nothing to restore: the usual one-line error
