"""`edgepose device run` with the real models under the fleet: a live change is applied and acked, and a
config whose pipeline cannot start (a missing model file) is rolled back automatically while frames go on.
Needs the fetched models (skips naming `edgepose models fetch` otherwise)."""
import time

import pytest
import yaml
from edgepose.proto.config import load_sensor_config
from helpers_devapp import models_config
from helpers_fleet import Backend, Fleet, Site, sensor_yaml, stop_process, write_images
from test_fleet_sensor import push, variant


@pytest.fixture
def device(tmp_path):
    import subprocess
    import sys

    models = models_config()
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    backend = Backend(site)
    config = tmp_path / "sensor" / "sensor.yaml"
    config.parent.mkdir()
    text = sensor_yaml(site, fleet, backend, write_images(str(tmp_path / "frames")))
    doc = yaml.safe_load(text)
    doc.update(models=models, runtime={"device": "cpu"})
    doc["camera"]["fps"] = 10
    config.write_text(yaml.safe_dump(doc))
    sensor = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "device", "run", "--config", str(config)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield fleet, backend, config, sensor
    out, err = stop_process(sensor, timeout=30)
    fleet.stop()
    backend.close()
    print(err[-4000:])


def test_missing_model_is_rolled_back_and_the_sensor_keeps_running(device, tmp_path):
    fleet, backend, config, sensor = device
    fleet.wait_for(lambda t: t.get("cam1", {}).get("online") and t["cam1"]["version"] == 1, timeout=60)
    assert push(fleet, tmp_path, variant(config, detector={"period_s": 0.5}))[0] == 0
    fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("result") == "APPLIED")
    backend.wait_frames(lambda f: f.config_version == 2, timeout=30)
    good = config.read_text()
    doc = yaml.safe_load(good)
    doc.pop("version")
    doc["models"]["pose"]["cpu"] = str(tmp_path / "missing_pose.tflite")
    assert push(fleet, tmp_path, yaml.safe_dump(doc))[0] == 0
    table = fleet.wait_for(lambda t: (t["cam1"]["last_ack"] or {}).get("version") == 3, timeout=60)
    ack = table["cam1"]["last_ack"]
    assert ack["result"] == "ROLLED_BACK", ack
    assert "version 3 failed to start" in ack["error"] and "missing_pose.tflite" in ack["error"]
    assert "rolled back to version 2" in ack["error"] and table["cam1"]["version"] == 2
    assert config.read_text() == good and load_sensor_config(str(config))["version"] == 2
    seen = len(backend.frames)
    deadline = time.monotonic() + 30
    while len(backend.frames) < seen + 5 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert [f.config_version for f in backend.frames[seen:]] == [2] * (len(backend.frames) - seen)
    assert len(backend.frames) >= seen + 5 and sensor.poll() is None  # frames go on under version 2
    code, out, _ = fleet.command("status")
    assert code == 0 and "v3 ROLLED_BACK: version 3 failed to start" in out
