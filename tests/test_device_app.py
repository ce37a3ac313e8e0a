"""The sensor app: the pipeline's wiring in-process with analytic heatmaps, and end to end `edgepose device
run` as a real subprocess with the real models on real video frames, talking to real loopback sockets."""
import ast
import json
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import zlib

import numpy as np
import pytest
import zmq
from edgepose.device.app import model_set_id
from edgepose.device.crop_tracker import CropTracker
from edgepose.device.crops import apply_affine, crop_affine, invert_affine
from edgepose.device.detector import Detections
from edgepose.device.pipeline import SensorPipeline
from edgepose.device.settings import default_feedback_settings
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import topics, wire
from helpers_devapp import free_port, models_config, vtest_clip

# A standing person in COCO-17 order, image px.
PERSON = np.array([
    [150, 60], [143, 53], [157, 53], [135, 58], [165, 58], [120, 100], [180, 100], [110, 150], [190, 150],
    [105, 200], [195, 200], [130, 200], [170, 200], [128, 270], [172, 270], [126, 340], [174, 340]], float)
NOSE = 0


class FixedDetector:
    """The person's joint box, every time it is asked."""

    def __init__(self):
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        box = np.concatenate([PERSON.min(0), PERSON.max(0)])[None]
        return Detections(box, np.array([0.9]), np.zeros((1, 0, 2)))


class GaussianPose:
    """Heatmaps (N, 17, 64, 48) with a Gaussian of sigma 1.5 heatmap px at each joint of PERSON; the nose
    also gets a weaker second peak `wrong_nose` px away when asked (a confusion feedback should fix)."""

    aspect = 0.75

    def __init__(self, wrong_nose=None, unseen=()):
        self.wrong_nose = wrong_nose
        self.unseen = list(unseen)  # joints the net does not see (flat maps)

    def heatmaps(self, image, boxes, angles=None):
        to_heatmap = crop_affine(boxes, (48, 64), angles)
        centres = apply_affine(to_heatmap, np.broadcast_to(PERSON, (len(boxes),) + PERSON.shape))
        y, x = np.mgrid[0:64, 0:48]
        d2 = (x - centres[..., 0, None, None]) ** 2 + (y - centres[..., 1, None, None]) ** 2
        maps = 0.9 * np.exp(-d2 / (2 * 1.5 ** 2))
        if self.wrong_nose is not None:
            wrong = apply_affine(to_heatmap, (PERSON[NOSE] + self.wrong_nose)[None, None])[:, 0]
            d2 = (x - wrong[:, 0, None, None]) ** 2 + (y - wrong[:, 1, None, None]) ** 2
            maps[:, NOSE] = 0.5 * maps[:, NOSE] + 0.6 * np.exp(-d2 / (2 * 1.5 ** 2))
        maps[:, self.unseen] = 0.02
        return maps.astype(np.float32), invert_affine(to_heatmap)


def make_pipeline(pose, detector=None):
    tracker = CropTracker(period_s=1.0, aspect=0.75, scale=1.25)
    return SensorPipeline("cam1", detector or FixedDetector(), pose, tracker, config_version=7, model_set_id=99,
                          feedback=default_feedback_settings())


def feedback_at(joints, target_ns):
    persons = wire.Persons2D(np.concatenate([joints.min(0), joints.max(0)])[None], np.ones(1),
                             np.array([3]), joints[None], np.ones((1, 17)), np.full((1, 17, 3), [4.0, 0.0, 4.0]))
    return wire.Feedback2D("cam1", target_ns, target_ns, 0, persons)


IMAGE = np.zeros((400, 300, 3), np.uint8)


def test_pipeline_frame_carries_joints_times_and_ids():
    detector = FixedDetector()
    pipeline = make_pipeline(GaussianPose(), detector)
    start = time.time_ns()
    frames = [pipeline.process(IMAGE, start + k * 33000000)[0] for k in range(5)]
    decoded = [wire.decode_frame2d(wire.encode_frame2d(f)) for f in frames]  # what the backend gets
    assert [f.seq for f in decoded] == [0, 1, 2, 3, 4]
    assert detector.calls == 1  # the tracker carries the crop between detector runs
    for f in decoded:
        assert (f.sensor_id, f.width, f.height, f.config_version, f.model_set_id) == ("cam1", 300, 400, 7, 99)
        assert f.feedback_age_ns is None
        assert f.persons.ids.tolist() == [0]
        np.testing.assert_allclose(f.persons.joints[0], PERSON, atol=2.5)  # within a quarter heatmap px
        assert np.all(f.persons.conf[0] > 0.8)
        assert set(wire.STAGES) <= set(f.stage_ms)


def test_pipeline_fuses_fresh_feedback_and_reports_its_age():
    pipeline = make_pipeline(GaussianPose(wrong_nose=np.array([30.0, 0.0])))
    capture = time.time_ns()
    alone, use = pipeline.process(IMAGE, capture)
    assert use.outcome == "none"
    assert alone.persons.joints[0, NOSE, 0] == pytest.approx(PERSON[NOSE, 0] + 30, abs=3)  # the wrong peak won
    fused, use = pipeline.process(IMAGE, capture + 40000000, feedback_at(PERSON, capture + 10000000))
    assert use.outcome == "used" and fused.feedback_age_ns == 30000000
    np.testing.assert_allclose(fused.persons.joints[0, NOSE], PERSON[NOSE], atol=2.5)  # feedback fixed it


@pytest.mark.parametrize("target_offset_s, outcome", [(-2.0, "stale"), (0.5, "stale")])
def test_pipeline_ignores_old_or_future_feedback(target_offset_s, outcome):
    pipeline = make_pipeline(GaussianPose(wrong_nose=np.array([30.0, 0.0])))
    capture = time.time_ns()
    frame, use = pipeline.process(IMAGE, capture, feedback_at(PERSON, capture + int(target_offset_s * 1e9)))
    assert use.outcome == outcome and frame.feedback_age_ns is None
    assert frame.persons.joints[0, NOSE, 0] == pytest.approx(PERSON[NOSE, 0] + 30, abs=3)  # unchanged


def test_pipeline_ignores_feedback_of_someone_else():
    pipeline = make_pipeline(GaussianPose())
    capture = time.time_ns()
    frame, use = pipeline.process(IMAGE, capture, feedback_at(PERSON + [400.0, 0.0], capture))
    assert use.outcome == "unmatched" and frame.feedback_age_ns is None


def _echo(frame, target_ns):
    """The backend's prediction for the next frame as the pipeline's own output coming back (the echo)."""
    persons = frame.persons
    return wire.Feedback2D("cam1", target_ns, target_ns, 0, wire.Persons2D(persons.boxes, persons.scores,
                                                                           np.array([3]), persons.joints,
                                                                           persons.conf, persons.cov))


@pytest.mark.parametrize("echo", [True, False])
def test_feedback_cannot_sustain_a_joint_the_net_does_not_see(echo):
    """No detection of the nose, feedback every frame: its confidence stays below the feedback's, its
    covariance is the feedback's (never 0), and fed back as the backend would echo it, it fades out; fed
    the same confident prediction every frame, it stays bounded at the share. Detected joints are raised."""
    pipeline = make_pipeline(GaussianPose(unseen=[NOSE]))
    capture = time.time_ns()
    alone, _ = pipeline.process(IMAGE, capture)
    assert alone.persons.conf[0, NOSE] == 0.0
    feedback = feedback_at(PERSON, capture + 30000000)  # conf 1, cov 4 px^2 for every joint
    history = []
    for k in range(1, 7):
        frame, use = pipeline.process(IMAGE, capture + k * 33000000 + 1000, feedback)
        assert use.outcome == "used"
        conf, cov = frame.persons.conf[0, NOSE], frame.persons.cov[0, NOSE]
        assert conf <= feedback.persons.conf[0, NOSE] * 0.5 + 0.05
        if conf > 0:
            assert cov[0] >= 4.0 and cov[2] >= 4.0  # the feedback's own, floored
        assert np.all(frame.persons.conf[0, 1:] > alone.persons.conf[0, 1:])  # eq. 5 raises detections
        assert np.all(frame.persons.conf[0, 1:] < 1.0)
        history.append(conf)
        if echo:
            feedback = _echo(frame, capture + (k + 1) * 33000000)
        else:
            feedback = feedback_at(PERSON, capture + (k + 1) * 33000000)
    if echo:
        assert history[0] > 0 and all(b < a or b == 0 for a, b in zip(history, history[1:])) and history[-1] == 0
    else:
        assert max(history) - min(history) < 0.05 and 0.3 < history[-1] <= 0.55


def test_the_next_crop_leans_toward_the_backends_box_of_the_person():
    """Feedback matched to a crop is the prior of its next crop (crop.prior_weight times the share of joints
    missing of the way to it)."""
    def pipeline(weight):
        tracker = CropTracker(period_s=1.0, aspect=0.75, scale=1.25, prior_weight=weight)
        pose = GaussianPose(unseen=range(5))  # the face missing: the prior weighs 5 / 17 of its weight
        return SensorPipeline("cam1", FixedDetector(), pose, tracker, feedback=default_feedback_settings())

    capture = time.time_ns()
    shifted = PERSON + [12.0, 0.0]  # the backend sees the person 12 px further right
    boxes = {}
    for weight in (0.0, 0.5):
        sensor = pipeline(weight)
        sensor.process(IMAGE, capture)  # detection, then the crop's fit to the joints
        feedback = feedback_at(shifted, capture + 30000000)
        # At confidence 0.5 the feedback alone does not make the face confident (0.5 of 0.5 < 0.3).
        feedback = feedback._replace(persons=feedback.persons._replace(conf=feedback.persons.conf * 0.5))
        _, use = sensor.process(IMAGE, capture + 33000000, feedback)
        assert use.outcome == "used"
        boxes[weight] = sensor.tracker.crops.boxes[0]
    # The same joints (fused alike), only the prior differs: toward the backend's person, and taller, since
    # its skeleton has the face this view misses.
    centre = {w: 0.5 * (b[:2] + b[2:]) for w, b in boxes.items()}
    height = {w: b[3] - b[1] for w, b in boxes.items()}
    assert 0.0 < centre[0.5][0] - centre[0.0][0] <= 0.5 * 5 / 17 * 12.0 + 1e-6
    assert height[0.5] > height[0.0] + 1.0 and centre[0.5][1] < centre[0.0][1]


def test_model_set_id_is_crc32_of_sha256s(tmp_path):
    a, b = tmp_path / "a.tflite", tmp_path / "b.tflite"
    a.write_bytes(b"model a")
    b.write_bytes(b"model b")
    import hashlib
    digests = ",".join(hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b))
    assert model_set_id([str(a), str(b)]) == zlib.crc32(digests.encode())
    assert model_set_id([str(b), str(a)]) != model_set_id([str(a), str(b)])


# ---- end to end: the real command, the real models, real frames of a real video ---------------------------

RECEIVER = textwrap.dedent("""
    import sys, zmq
    from edgepose.proto import topics, wire
    pull = zmq.Context().socket(zmq.PULL)
    pull.setsockopt(zmq.RCVHWM, 4)
    pull.setsockopt(zmq.MAXMSGSIZE, topics.MAX_MESSAGE_BYTES)
    pull.bind(sys.argv[1])
    print("ready", flush=True)
    while True:
        print(wire.decode_frame2d(pull.recv()).seq, flush=True)
""")


def write_config(tmp_path, source, frames_port, feedback_port, enabled=True, log_interval_s=1.0):
    path = tmp_path / "sensor.yaml"
    path.write_text(textwrap.dedent(f"""
        version: 3
        sensor: {{id: cam7}}
        camera: {{source: {source}}}
        runtime: {{device: cpu}}
        models: {json.dumps(models_config())}
        sender: {{endpoint: "tcp://127.0.0.1:{frames_port}", sndhwm: 4, linger_ms: 100}}
        feedback: {{enabled: {str(enabled).lower()}, endpoint: "tcp://127.0.0.1:{feedback_port}"}}
        logging: {{interval_s: {log_interval_s}}}
        security: {{mode: plain}}
    """))
    return str(path)


def start_sensor(config, *extra):
    return subprocess.Popen([sys.executable, "-m", "edgepose.cli", "device", "run", "--config", config, "--json"]
                            + list(extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(process, timeout=20, code=0, stderr=None):
    """The --json counters and the log of a sensor that stops within `timeout` (a hang guard); `stderr` is the
    SensorLog already reading the process's stderr, if any."""
    if stderr is None:
        out, err = process.communicate(timeout=timeout)
    else:
        process.wait(timeout)
        out = process.stdout.read()
        err = stderr.text()
    assert process.returncode == code, err[-3000:]
    return json.loads(out.strip().splitlines()[-1]), err


@pytest.fixture
def pull():
    context = ClosingContext()
    socket = context.socket(zmq.PULL)
    socket.setsockopt(zmq.MAXMSGSIZE, topics.MAX_MESSAGE_BYTES)
    port = socket.bind_to_random_port("tcp://127.0.0.1")
    yield socket, port, context
    context.close()


def test_device_run_pushes_valid_frame2d(tmp_path, pull):
    socket, port, _ = pull
    clip = vtest_clip(str(tmp_path / "clip.avi"), frames=12)
    sensor = start_sensor(write_config(tmp_path, clip, port, free_port(), enabled=False), "--unpaced")
    received = []
    deadline = time.monotonic() + 30
    while (sensor.poll() is None or socket.poll(500)) and time.monotonic() < deadline:
        if socket.poll(100):
            received.append(wire.decode_frame2d(socket.recv()))
    counters, _ = finish(sensor)
    assert counters["frames"] == 12 and counters["sent"] == len(received) and len(received) >= 10
    assert counters["send_dropped"] == 12 - counters["sent"]
    assert isinstance(counters["redetections"], int)  # the tracker's count reaches the statistics line
    models = models_config()
    expected_id = model_set_id([models["detector"]["cpu"], models["pose"]["cpu"]])
    seqs = [f.seq for f in received]
    assert seqs == sorted(seqs) and seqs[-1] == 11
    now = time.time_ns()
    for f in received:
        assert (f.sensor_id, f.width, f.height, f.config_version, f.model_set_id) == ("cam7", 768, 576, 3,
                                                                                    expected_id)
        assert now - 60e9 < f.capture_ns <= f.send_ns <= now
        assert f.feedback_age_ns is None
    people = [f.persons for f in received if len(f.persons.ids)]
    assert len(people) >= len(received) // 2, "the real models found nobody in vtest.avi frames 520-"
    for persons in people:
        present = persons.conf > 0
        assert np.all(persons.joints[present] > -50) and np.all(persons.joints[present, 0] < 768 + 50)
        assert np.all(persons.cov[present][:, [0, 2]] > 0)


def test_device_run_reports_feedback_age(tmp_path, pull):
    """The test is the backend: it echoes each frame's persons as feedback predicted for that frame's
    capture time; first stale (5 s old), then fresh. The sensor runs unpaced on a long clip and is stopped
    once frames report using the fresh echoes: a sensor that runs ahead of its echoes cannot end first."""
    socket, port, context = pull
    pub = context.socket(zmq.PUB)
    feedback_port = pub.bind_to_random_port("tcp://127.0.0.1")
    clip = vtest_clip(str(tmp_path / "clip.avi"), frames=150)
    sensor = start_sensor(write_config(tmp_path, clip, port, feedback_port), "--unpaced")
    topic = topics.feedback_topic("cam7")
    received = []

    def used():
        return [f for f in received if f.feedback_age_ns is not None]

    while len(used()) < 5 and socket.poll(15000):
        frame = wire.decode_frame2d(socket.recv())
        received.append(frame)
        if len(frame.persons.ids):
            stale = len(received) <= 10
            target = frame.capture_ns - (5 * 10 ** 9 if stale else 0)
            echo = wire.Feedback2D("cam7", target, time.time_ns(), 0, frame.persons._replace(
                ids=np.arange(len(frame.persons.ids))))
            pub.send_multipart([topic, wire.encode_feedback2d(echo)])
    sensor.send_signal(signal.SIGINT)
    while socket.poll(2000):   # what it sent until it stopped
        received.append(wire.decode_frame2d(socket.recv()))
    counters, _ = finish(sensor)
    ages = [(f.seq, f.feedback_age_ns) for f in used()]
    assert len(ages) >= 5, "too few frames report a feedback age; counters: %s" % counters
    assert all(seq > 10 for seq, _ in ages)  # the stale phase used none
    assert all(0 <= age <= 1e9 for _, age in ages)  # one frame back or so: never older than max_age
    unheard = counters["sent"] - len(received)   # sent, but lost in the sensor's LINGER at its stop
    assert len(ages) <= counters["feedback"]["used"] <= len(ages) + unheard
    assert counters["feedback"]["stale"] > 0
    assert counters["feedback"]["malformed"] == 0


def test_receiver_killed_and_restarted_loses_at_most_hwm_and_never_blocks(tmp_path):
    """Waits on what the processes report (seqs received, the sensor's logged counters), never on the clock:
    the deadlines only bound a hang."""
    port = free_port()
    clip = vtest_clip(str(tmp_path / "clip.avi"), frames=150)  # 15 s: outlasts the test on a busy machine
    config = write_config(tmp_path, clip, port, free_port(), enabled=False, log_interval_s=0.2)
    sensor = start_sensor(config)  # paced, 10 fps
    log = SensorLog(sensor)

    first = Receiver(port)
    first.wait_for(lambda seqs: len(seqs) >= 5, "the sensor sent nothing")
    seen_first = first.kill()
    dropped_at_kill = log.wait_for_counter("send_dropped", lambda n: True)
    log.wait_for_counter("send_dropped", lambda n: n >= dropped_at_kill + 3)  # it runs on while nobody listens
    second = Receiver(port)
    second.wait_for(lambda seqs: len(seqs) >= 5, "the sensor sent nothing after the receiver came back")
    sensor.send_signal(signal.SIGINT)
    counters, _ = finish(sensor, timeout=10, stderr=log)  # stops promptly: bounded joins and LINGER
    hwm = 4 + 4  # what ZeroMQ had taken: at most the sender's plus the receiver's HWM
    second.wait_for(lambda seqs: len(seen_first) + len(seqs) >= counters["sent"] - hwm,
                    "more frames lost than the two HWMs hold")  # what the sensor's LINGER flushed
    seen_second = second.kill()
    unheard = seen_second[0] - seen_first[-1] - 1
    assert unheard >= 3  # it kept processing while nobody listened
    lost = counters["sent"] - len(seen_first) - len(seen_second)
    assert 0 <= lost <= hwm
    assert counters["send_dropped"] >= unheard - hwm  # refused and counted instead of queued
    assert counters["frames"] == counters["sent"] + counters["send_dropped"]


class Receiver:
    """The receiving side as its own process, its printed seqs collected by a thread."""

    def __init__(self, port):
        self.process = subprocess.Popen([sys.executable, "-c", RECEIVER, f"tcp://127.0.0.1:{port}"],
                                        stdout=subprocess.PIPE, text=True)
        assert self.process.stdout.readline().strip() == "ready"
        self.seqs = []
        self.arrived = threading.Condition()
        self.thread = threading.Thread(target=self._collect)
        self.thread.start()

    def _collect(self):
        for line in self.process.stdout:
            with self.arrived:
                self.seqs.append(int(line))
                self.arrived.notify_all()

    def wait_for(self, condition, failure, hang_guard_s=30.0):
        with self.arrived:
            assert self.arrived.wait_for(lambda: condition(self.seqs), hang_guard_s), failure

    def kill(self):
        self.process.kill()
        self.process.wait()
        self.thread.join(5)
        return self.seqs


class SensorLog:
    """The sensor's stderr read by a thread: the counters of its periodic statistics line, and the whole text."""

    COUNTERS = "{'frames'"

    def __init__(self, process):
        self.lines = []
        self.counters = None
        self.arrived = threading.Condition()
        self.thread = threading.Thread(target=self._collect, args=(process.stderr,))
        self.thread.start()

    def _collect(self, stream):
        for line in stream:
            with self.arrived:
                self.lines.append(line)
                start = line.find(self.COUNTERS)
                if start >= 0:
                    self.counters = ast.literal_eval(line[start:line.rindex("}") + 1])
                self.arrived.notify_all()

    def wait_for_counter(self, name, condition, hang_guard_s=30.0):
        """The counter's value once a statistics line satisfies the condition."""
        def met():
            return self.counters is not None and condition(self.counters[name])
        with self.arrived:
            assert self.arrived.wait_for(met, hang_guard_s), "no statistics line with %s; log: %s" % (
                name, "".join(self.lines)[-2000:])
            return self.counters[name]

    def text(self):
        self.thread.join(10)
        return "".join(self.lines)


def test_device_run_bad_input_is_one_line_with_exit_2(tmp_path):
    config = tmp_path / "sensor.yaml"
    config.write_text("camera: {source: /does/not/exist.avi}\nsecurity: {mode: plain}\n")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "device", "run", "--config", str(config)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("edgepose: error: source '/does/not/exist.avi'")


def frames_dropped(messages):
    """The frames dropped by each sd_notify STATUS in `messages` of a sensor that sent none."""
    return re.findall(r"^STATUS=.* fps, sent 0, dropped (\d+)", "\n".join(messages), re.MULTILINE)


def test_device_run_under_systemd_without_backend_never_blocks_and_stops_on_sigterm(tmp_path):
    """The unit is Type=notify with WatchdogSec: the test plays systemd's notify socket. Nobody binds the
    sensor's endpoints; it runs on regardless, then SIGTERM stops it promptly."""
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    notify.bind(path)
    notify.settimeout(30.0)
    clip = vtest_clip(str(tmp_path / "clip.avi"), frames=100)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="400000")  # ping every 0.2 s
    sensor = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "device", "run", "--json", "--config",
                               write_config(tmp_path, clip, free_port(), free_port())],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    messages = [notify.recv(4096).decode()]
    try:
        assert messages[0].startswith("READY=1\nSTATUS=sensor cam7: running")
        # 5 pings and a status of 5 frames dropped (all of them: IMMEDIATE and nobody listening), however slowly
        # a loaded machine runs the sensor.
        while messages.count("WATCHDOG=1") < 5 or not any(int(n) >= 5 for n in frames_dropped(messages)):
            messages.append(notify.recv(4096).decode())  # the socket's timeout bounds a hang
        sensor.send_signal(signal.SIGTERM)
        while not messages[-1].startswith("STOPPING=1"):
            messages.append(notify.recv(4096).decode())
    finally:
        counters, log = finish(sensor, timeout=10, code=4)  # stops promptly (bounded joins and LINGER); nothing
        notify.close()                                      # took a frame: --json says so by its code
    assert "none of the" in log and "frames was delivered" in log
    assert any(m.startswith("STATUS=") and " fps, sent 0, dropped " in m for m in messages)
    assert "sensor cam7: {'fps'" in log  # the statistics line, every logging.interval_s
    assert counters["frames"] >= 5 and counters["sent"] == 0  # it ran on, dropping every frame
    assert counters["send_dropped"] == counters["frames"]
