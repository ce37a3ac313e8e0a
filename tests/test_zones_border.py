"""A border camera of a zone split, end to end: `edgepose zones split` writes each camera's sensor-side
endpoint lists; a real `edgepose device run` (CPU models, real video frames) sends every frame to two real
`edgepose backend run` processes on loopback (and to the test's own PULL, which plays both zones' feedback
back as two backends' copies of each person); one backend killed, the other still takes every frame its socket
was given, and the two backends' copies of a person are fused once. Waits on what the processes report (the
backends' receipts, the sensor's statistics lines and counters); the deadlines only bound a hang."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
import yaml
import zmq
from edgepose.backend.synthetic import ring_rig
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import topics, wire
from edgepose.proto.calibration import save_calibration
from edgepose.proto.config import parse_sensor_config
from edgepose.sim.rigs import make_rig
from helpers_devapp import free_port, models_config, vtest_clip
from test_device_app import SensorLog, finish


def test_split_writes_the_endpoint_lists_of_every_camera(tmp_path):
    rig = make_rig("corridor")
    path = str(tmp_path / "site.toml")
    save_calibration(path, list(rig.cameras))
    x0, y0, x1, y1 = rig.area
    (tmp_path / "base.yaml").write_text("association: {volume_m: [%g, %g, 0.0, %g, %g, 2.2]}\nsecurity: {mode: plain}\n"
                                        % (x0 - 0.8, y0 - 0.8, x1 + 0.8, y1 + 0.8))
    out = tmp_path / "split"
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path,
                          "--zones", "3", "--config", str(tmp_path / "base.yaml"), "--out", str(out),
                          "--base-port", "6200", "--hosts", "h1,h2,h3"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    manifest = yaml.safe_load((out / "zones.yaml").read_text())
    text = (out / manifest["sensors"]).read_text()
    body = [line for line in text.splitlines() if not line.startswith("#")]
    assert not any("[" in line for line in body)   # block lists: PyYAML 3.13 (the board) reads no tcp://h:p in [..]
    sensors = yaml.safe_load(text)
    border = {name for zone in manifest["zones"] for name in zone["shared"]}
    in_rig_order = [camera.name for camera in rig.cameras if camera.name in border]
    assert border and "border cameras, to each of their zones: " + ", ".join(in_rig_order) in run.stdout
    for name, keys in sensors.items():
        config = parse_sensor_config(yaml.safe_dump(keys), "sensors.yaml: " + name)  # a valid sensor config
        holders = [zone for zone in manifest["zones"] if name in zone["cameras"]]
        assert config["sender"]["endpoints"] == [z["endpoints"]["frames"].replace("*", z["host"]) for z in holders]
        assert config["feedback"]["endpoints"] == [
            z["endpoints"]["feedback"].replace("*", z["host"]) for z in holders]
        assert (len(holders) >= 2) == (name in border)
    assert sorted(sensors) == sorted(camera.name for camera in rig.cameras)


# ---- the real sensor, two real backends -----------------------------------------------------------------------

class ZoneBackend:
    """`edgepose backend run` on loopback (plain), its receipts of the sensor's frames read by a thread."""

    def __init__(self, tmp_path, name, calibration):
        self.ports = [free_port() for _ in range(3)]
        folder = tmp_path / name
        folder.mkdir()
        (folder / "backend.yaml").write_text(
            f"calibration: {calibration}\n"
            f"endpoints: {{frames: 'tcp://127.0.0.1:{self.ports[0]}', feedback: 'tcp://127.0.0.1:{self.ports[1]}', "
            f"skeletons: 'tcp://127.0.0.1:{self.ports[2]}'}}\nsecurity: {{mode: plain}}\n")
        self.process = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "backend", "run", "--config",
                                         str(folder / "backend.yaml")], stderr=subprocess.PIPE, text=True,
                                        env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.log = []
        self.frames = "tcp://127.0.0.1:%d" % self.ports[0]
        self.taken = 0   # frames of the sensor under its config version, by the newest receipt
        self.arrived = threading.Condition()
        self._context = ClosingContext()
        self._sub = self._context.socket(zmq.SUB)
        self._sub.setsockopt(zmq.SUBSCRIBE, topics.RECEIPTS_TOPIC)
        self._sub.connect("tcp://127.0.0.1:%d" % self.ports[2])
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def wait_ready(self):
        """Once the backend's log says its sockets are bound (the log is read on by a thread after)."""
        for line in self.process.stderr:
            self.log.append(line)
            if "frames on" in line:
                break
        assert self.process.poll() is None, "".join(self.log)
        threading.Thread(target=lambda: self.log.extend(self.process.stderr), daemon=True).start()

    def _read(self):
        while not self._stop.is_set():
            if self._sub.poll(100):
                receipts = pb.parse(pb.BackendReceipts, self._sub.recv_multipart()[1])
                with self.arrived:
                    self.taken = max([r.frames for r in receipts.sensors if r.sensor_id == "cam1"] or [0])
                    self.arrived.notify_all()

    def wait_taken(self, condition, what, hang_guard_s=60.0):
        with self.arrived:
            assert self.arrived.wait_for(lambda: condition(self.taken), hang_guard_s), (
                "%s: the backend took %d frames\n%s" % (what, self.taken, "".join(self.log[-20:])))
            return self.taken

    def kill(self):
        self.process.kill()
        self.process.wait()

    def close(self):
        self._stop.set()
        self._reader.join(5)
        self._context.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            self.process.wait(20)


class EchoZones:
    """The test's own frames endpoint (a third backend to the sensor) and two feedback publishers, zone A and
    zone B, that play each frame's persons back to the sensor as both zones' prediction of them (B's a pixel
    off, as a second zone's estimate of one person is), in a thread."""

    def __init__(self):
        self.context = ClosingContext()
        self.pull = self.context.socket(zmq.PULL)
        self.port = self.pull.bind_to_random_port("tcp://127.0.0.1")
        self.pubs = [self.context.socket(zmq.PUB) for _ in range(2)]
        self.feedback = ["tcp://127.0.0.1:%d" % pub.bind_to_random_port("tcp://127.0.0.1") for pub in self.pubs]
        self.echoed = 0   # frames with persons played back by both zones
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        topic = topics.feedback_topic("cam1")
        while not self._stop.is_set():
            if not self.pull.poll(100):
                continue
            frame = wire.decode_frame2d(self.pull.recv())
            if not len(frame.persons.ids):
                continue
            for offset, pub in zip((0.0, 1.0), self.pubs):
                persons = frame.persons._replace(joints=frame.persons.joints + offset,
                                                 ids=np.arange(len(frame.persons.ids)))
                echo = wire.Feedback2D("cam1", frame.capture_ns, time.time_ns(), 0, persons)
                pub.send_multipart([topic, wire.encode_feedback2d(echo)])
            self.echoed += 1

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.context.close()


@pytest.fixture
def zones(tmp_path):
    calibration = tmp_path / "rig.toml"
    save_calibration(str(calibration), ring_rig(2))
    backends = [ZoneBackend(tmp_path, name, calibration) for name in ("zoneA", "zoneB")]
    for backend in backends:   # started together, then waited for
        backend.wait_ready()
    echo = EchoZones()
    yield backends, echo
    echo.close()
    for backend in backends:
        backend.close()


def test_a_border_sensor_feeds_both_zones_and_one_dead_zone_costs_the_other_nothing(tmp_path, zones):
    (zone_a, zone_b), echo = zones
    clip = vtest_clip(str(tmp_path / "clip.avi"), frames=200)   # 20 s paced: outlasts the test's phases
    endpoints = [zone_a.frames, zone_b.frames, "tcp://127.0.0.1:%d" % echo.port]
    config = tmp_path / "sensor.yaml"
    config.write_text(textwrap.dedent(f"""
        version: 2
        sensor: {{id: cam1}}
        camera: {{source: {clip}}}
        runtime: {{device: cpu}}
        models: {json.dumps(models_config())}
        sender: {{endpoints: {json.dumps(endpoints)}, sndhwm: 4, linger_ms: 100}}
        feedback: {{endpoints: {json.dumps(echo.feedback)}}}
        logging: {{interval_s: 0.2}}
        security: {{mode: plain}}
    """))
    sensor = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "device", "run", "--config", str(config),
                               "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = SensorLog(sensor)
    try:
        zone_a.wait_taken(lambda n: n >= 10, "both zones take the border camera's frames")
        zone_b.wait_taken(lambda n: n >= 10, "both zones take the border camera's frames")
        zone_b.kill()
        endpoints_at_kill = log.wait_for_counter("endpoints", lambda e: True)
        log.wait_for_counter("endpoints", lambda e: e[zone_b.frames]["dropped"]
                             >= endpoints_at_kill[zone_b.frames]["dropped"] + 10)   # B's frames refused now
        sensor.send_signal(signal.SIGINT)
        counters, _ = finish(sensor, timeout=30, stderr=log)
    finally:
        if sensor.poll() is None:
            sensor.kill()
            sensor.wait()
    a, b = counters["endpoints"][zone_a.frames], counters["endpoints"][zone_b.frames]
    # Zone A lost nothing to B's death: no frame refused since B died, and it took every frame its socket took.
    assert a["dropped"] == endpoints_at_kill[zone_a.frames]["dropped"]
    assert a["sent"] >= endpoints_at_kill[zone_a.frames]["sent"] + 10   # and it went on taking them
    zone_a.wait_taken(lambda n: n == a["sent"], "zone A took every frame its socket was given")
    assert a["sent"] == counters["frames"] - a["dropped"] and a["sent"] > b["sent"]
    assert b["dropped"] >= 10 and b["peer"] != "up"
    assert counters["sent"] == a["sent"]   # a frame counts as sent when a backend took it
    assert counters["send_dropped"] == sum(e["dropped"] for e in counters["endpoints"].values())
    # Both zones' copies of each person arrived and were taken for one (fused once: test_device_fanout).
    feedback = counters["feedback"]
    assert all(n["received"] > 0 for n in feedback["endpoints"].values()), feedback
    assert feedback["used"] > 0 and feedback["duplicates"] > 0, feedback
