"""Crash safety of the config file: a writer process replacing the sensor config over and over (as the
config agent does) is killed with SIGKILL at random moments, many times; the file is always one complete,
valid config that was written, never a torn or empty one."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
from edgepose.proto import files
from edgepose.proto.config import parse_sensor_config

# Writes version 2, 3, ... forever, each padded with a comment so a write takes long enough to be hit.
WRITER = """
import sys
from edgepose.device.config_agent import write_atomic
path = sys.argv[1]
version = 2
while True:
    write_atomic(path, "version: %d\\nsensor: {id: cam1}\\n# " % version + "x" * (50000 + 7919 * (version % 13)) + "\\n")
    if version == 2:
        print("writing", flush=True)
    version += 1
"""


def expected_text(version):
    return "version: %d\nsensor: {id: cam1}\n# " % version + "x" * (50000 + 7919 * (version % 13)) + "\n"


def test_killing_the_writer_at_random_moments_always_leaves_a_complete_config(tmp_path):
    path = tmp_path / "sensor.yaml"
    path.write_text(expected_text(1))
    rng = np.random.RandomState(7)
    versions = set()
    for _ in range(40):
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline().strip() == "writing"
        time.sleep(rng.uniform(0.0, 0.03))
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        writer.stdout.close()
        text = path.read_text()
        config = parse_sensor_config(text, str(path))
        assert text == expected_text(config["version"]), "torn file at version %d" % config["version"]
        versions.add(config["version"])
    assert len(versions) > 10  # the kills did land at many different points of the write sequence
    leftovers = [name for name in os.listdir(tmp_path) if name != "sensor.yaml"]
    assert all(name.startswith(".sensor.yaml.") for name in leftovers)  # only temp files, never the config
    files.remove_stale_temps(str(path))  # what the agent does when it starts
    assert os.listdir(tmp_path) == ["sensor.yaml"] and path.read_text() == text
