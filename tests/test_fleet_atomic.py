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

# Writes the next versions after the one on disk forever (the config agent's `write_atomic`), each padded with
# a comment so that a write takes long enough to be hit; says "writing" after its first one.
WRITER = """
import sys
from edgepose.proto.files import write_atomic
path = sys.argv[1]
first = version = int(open(path).readline().split()[1]) + 1
while True:
    text = "version: %d\\nsensor: {id: cam1}\\n# " % version + "x" * (50000 + 7919 * (version % 13)) + "\\n"
    write_atomic(path, text.encode("utf-8"))
    if version == first:
        print("writing", flush=True)
    version += 1
"""


def expected_text(version):
    return "version: %d\nsensor: {id: cam1}\n# " % version + "x" * (50000 + 7919 * (version % 13)) + "\n"


def test_killing_the_writer_at_random_moments_always_leaves_a_complete_config(tmp_path):
    path = tmp_path / "sensor.yaml"
    path.write_text(expected_text(1))
    rng = np.random.RandomState(7)
    versions = [1]
    for _ in range(30):
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline().strip() == "writing"
        time.sleep(rng.uniform(0.0, 0.03))
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        writer.stdout.close()
        text = path.read_text()
        config = parse_sensor_config(text, str(path))
        assert text == expected_text(config["version"]), "torn file at version %d" % config["version"]
        assert config["version"] > versions[-1]  # every run replaced the file at least once
        versions.append(config["version"])
    leftovers = [name for name in os.listdir(tmp_path) if name != "sensor.yaml"]
    assert all(name.startswith(".sensor.yaml.") for name in leftovers)  # only temp files, never the config
    assert len(leftovers) >= 5, "too few kills landed inside a write for the test to mean anything"
    files.remove_stale_temps(str(path))  # what the agent does when it starts
    assert os.listdir(tmp_path) == ["sensor.yaml"] and path.read_text() == text
