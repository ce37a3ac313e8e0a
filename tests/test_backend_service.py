"""End to end: `edgepose backend run` as a subprocess; test sensors push Frame2D over real sockets; the test
receives Skeletons3D and every sensor's Feedback2D and checks them against the synthetic 3D truth; garbage
on the PULL socket is counted and dropped while the service keeps running; SIGTERM stops it cleanly."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
from edgepose.backend.evaluate import read_poses_jsonl
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.calibration import save_calibration
from edgepose.proto.topics import SKELETONS_TOPIC, feedback_topic
from edgepose.proto.wire import Frame2D, Persons2D, decode_feedback2d, decode_skeletons3d, encode_frame2d
from helpers_devapp import free_port

FPS = 15.0
FRAMES = 40


def truth_at(truth: np.ndarray, t0_ns: int, time_ns: int) -> np.ndarray:
    """The persons walk at constant velocity: the truth at any time by linear extrapolation."""
    velocity = (truth[1] - truth[0]) * FPS
    return truth[0] + velocity * ((time_ns - t0_ns) * 1e-9)


@pytest.fixture
def service(tmp_path):
    rig = ring_rig(4)
    save_calibration(str(tmp_path / "rig.yaml"), rig)
    ports = [free_port() for _ in range(3)]
    (tmp_path / "backend.yaml").write_text(
        f"calibration: {tmp_path / 'rig.yaml'}\n"
        f"endpoints: {{frames: 'tcp://127.0.0.1:{ports[0]}', feedback: 'tcp://127.0.0.1:{ports[1]}', "
        f"skeletons: 'tcp://127.0.0.1:{ports[2]}'}}\n"
        "logging: {interval_s: 0.3}\nsecurity: {mode: plain}\n"
        f"output: {{jsonl: {tmp_path / 'out.jsonl'}}}\n")
    proc = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "backend", "run", "--config",
                             str(tmp_path / "backend.yaml")], stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    started = []
    for line in proc.stderr:          # the service says when its sockets are bound
        started.append(line)
        if "frames on" in line:
            break
    assert proc.poll() is None, "".join(started)
    yield rig, ports, proc, tmp_path / "out.jsonl"
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_backend_service_end_to_end(service):
    rig, ports, proc, jsonl = service
    context = zmq.Context()
    push = context.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(f"tcp://127.0.0.1:{ports[0]}")
    skel_sub = context.socket(zmq.SUB)
    skel_sub.setsockopt(zmq.SUBSCRIBE, SKELETONS_TOPIC)
    skel_sub.connect(f"tcp://127.0.0.1:{ports[2]}")
    fb_sub = context.socket(zmq.SUB)
    for cam in rig:
        fb_sub.setsockopt(zmq.SUBSCRIBE, feedback_topic(cam.name))
    fb_sub.connect(f"tcp://127.0.0.1:{ports[1]}")
    poller = zmq.Poller()
    poller.register(skel_sub, zmq.POLLIN)
    poller.register(fb_sub, zmq.POLLIN)

    truth = walking_persons(2, FRAMES, fps=FPS, speed_mps=0.5)
    rng = np.random.RandomState(0)
    garbage = [rng.bytes(n) for n in (3, 40, 700)] + [b"", b"\x0a\xff\xff\xff\xff\x0f"]
    skeletons, feedback = [], {cam.name: [] for cam in rig}
    t0 = None
    time.sleep(0.3)   # let the subscriptions reach the service
    for k in range(FRAMES):
        now = time.time_ns()
        t0 = now - int(k * 1e9 / FPS) if t0 is None else t0
        capture = t0 + int(k * 1e9 / FPS)
        for f in frame_set(rig, truth_at(truth, t0, capture), capture, k, noise_px=0.5, rng=rng).values():
            push.send(encode_frame2d(f))
        if k % 8 == 4:
            push.send(garbage[(k // 8) % len(garbage)])
            push.send(encode_frame2d(Frame2D("intruder", k, capture, capture, 640, 480, 1, 0, {}, None,
                                             Persons2D.empty())))
        deadline = time.monotonic() + 1.0 / FPS
        while time.monotonic() < deadline:
            for sock, _ in poller.poll(max(1, int((deadline - time.monotonic()) * 1000))):
                topic, payload = sock.recv_multipart()
                if topic == SKELETONS_TOPIC:
                    skeletons.append(decode_skeletons3d(payload))
                else:
                    fb = decode_feedback2d(payload)
                    assert topic == feedback_topic(fb.sensor_id)
                    feedback[fb.sensor_id].append(fb)
        assert proc.poll() is None, proc.stderr.read()

    # Skeletons: both persons, each joint within centimetres of the truth at its capture time.
    late = [s for s in skeletons if len(s.ids) == 2][-10:]
    assert len(late) == 10, [len(s.ids) for s in skeletons]
    assert len({tuple(sorted(s.ids)) for s in late}) == 1     # ids stay stable
    for s in late:
        assert set(s.capture_ns) == {cam.name for cam in rig}
        gt = truth_at(truth, t0, s.time_ns)
        error = np.linalg.norm(gt[:, None] - s.joints[None], axis=-1).mean(axis=-1)   # (truth, estimate)
        assert np.all(error.min(axis=0) < 0.03), error

    # Feedback: every sensor gets the persons predicted for target_ns, reprojected within a few pixels.
    for cam in rig:
        got = [fb for fb in feedback[cam.name] if len(fb.persons.ids) == 2][-10:]
        assert len(got) == 10, cam.name
        for fb in got:
            assert fb.target_ns >= fb.send_ns - int(1e9) and fb.delay_ns >= 0
            expected = cam.project(truth_at(truth, t0, fb.target_ns))          # (2, 17, 2)
            seen = fb.persons.conf > 0
            assert seen.mean() > 0.9
            px = np.linalg.norm(expected[:, None] - fb.persons.joints[None], axis=-1)   # (2, P, 17)
            per_person = np.where(seen[None], px, 0).sum(-1) / seen.sum(-1)
            assert np.all(per_person.min(axis=0) < 4.0), per_person

    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "SIGTERM, stopping" in err and "stopped after" in err
    counts = [int(n) for n in re.findall(r"malformed (\d+)", err)]
    assert counts and counts[-1] == len(range(4, FRAMES, 8)), err[-2000:]
    assert re.findall(r"failed sets (\d+)", err)[-1] == "0"
    unknown = [int(n) for n in re.findall(r"unknown sensors 'intruder' (\d+)", err)]
    assert unknown and unknown[-1] == len(range(4, FRAMES, 8)), err[-2000:]
    # The JSON lines output has every published frame set, the same persons as Skeletons3D.
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    poses = read_poses_jsonl(str(jsonl))
    assert len(lines) >= len(skeletons) and [f["frame"] for f in lines] == list(range(len(lines)))
    times = np.array([f["t"] for f in lines])
    for s in late:
        nearest = int(np.argmin(np.abs(times - s.time_ns / 1e9)))
        assert abs(times[nearest] - s.time_ns / 1e9) < 1e-6
        got = poses[lines[nearest]["frame"]]
        np.testing.assert_allclose(np.sort(got[..., 0].ravel()), np.sort(s.joints[..., 0].ravel()),
                                   atol=1e-4)
    for sock in (push, skel_sub, fb_sub):
        sock.close()
    context.term()


def test_backend_run_rejects_a_bad_config(tmp_path):
    (tmp_path / "backend.yaml").write_text("calibration: /nonexistent/rig.yaml\n")
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "backend", "run", "--config",
                          str(tmp_path / "backend.yaml")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "edgepose: error:" in run.stderr and "rig.yaml" in run.stderr
