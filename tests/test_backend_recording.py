"""Sessions as MCAP: `edgepose backend run` with `output.mcap` records every Frame2D it gets and every Feedback2D
and Skeletons3D it sends (real sockets, real subprocess); the file opens with the `mcap` reader and its embedded
protobuf schemas; `edgepose replay --mcap` runs the backend again on it and gets the same Skeletons3D."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
from edgepose.backend.recording import RecordedSets, read_recording
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto.calibration import save_calibration
from edgepose.proto.topics import RECEIPTS_TOPIC
from edgepose.proto.wire import encode_frame2d
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import simulate
from helpers_devapp import free_port
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run

FPS = 15.0
FRAMES = 30


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 2-person, 4-camera session recorded by the real service."""
    tmp = tmp_path_factory.mktemp("rec")
    rig = ring_rig(4)
    truth = walking_persons(2, FRAMES, fps=FPS, speed_mps=0.5)
    counts = record_session(tmp, rig, truth, FPS)
    assert counts["received"] == 4 * FRAMES and counts["malformed"] == 0 and counts["frame_sets"] >= FRAMES - 2
    return tmp, rig


def record_session(tmp, cameras, truth: np.ndarray, fps: float) -> dict:
    """Run `backend run` recording to tmp/run.mcap (and tmp/live.jsonl) while the test plays every camera of
    `truth` (T, P, 17, 3) as Frame2D with 1 px noise, live: frame k stamped and sent at start + k / fps (the
    backend rejects capture stamps far from its clock, so a session cannot run faster than real time).
    Returns the service's --json counts."""
    save_calibration(str(tmp / "rig.toml"), cameras)
    ports = [free_port() for _ in range(3)]
    (tmp / "backend.yaml").write_text(
        f"calibration: {tmp / 'rig.toml'}\n"
        f"endpoints: {{frames: 'tcp://127.0.0.1:{ports[0]}', feedback: 'tcp://127.0.0.1:{ports[1]}', "
        f"skeletons: 'tcp://127.0.0.1:{ports[2]}'}}\n"
        f"security: {{mode: plain}}\noutput: {{mcap: {tmp / 'run.mcap'}, jsonl: {tmp / 'live.jsonl'}}}\n")
    proc = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "backend", "run", "--config", str(tmp / "backend.yaml"),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    context = zmq.Context()
    try:
        for line in proc.stderr:
            if "frames on" in line:
                break
        push = context.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 1000)
        push.connect(f"tcp://127.0.0.1:{ports[0]}")
        receipts = context.socket(zmq.SUB)
        receipts.setsockopt(zmq.SUBSCRIBE, RECEIPTS_TOPIC)
        receipts.connect(f"tcp://127.0.0.1:{ports[2]}")
        rng = np.random.RandomState(1)
        t0 = time.time_ns()
        for k in range(len(truth)):
            capture_ns = t0 + int(k * 1e9 / fps)
            time.sleep(max(0.0, (capture_ns - time.time_ns()) * 1e-9))
            for frame in frame_set(cameras, truth[k], capture_ns, k, noise_px=1.0, rng=rng).values():
                push.send(encode_frame2d(frame))
        wait_until_taken(receipts, [cam.name for cam in cameras], len(truth))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        return json.loads(out.strip().splitlines()[-1])
    finally:
        context.destroy(linger=1000)
        if proc.poll() is None:
            proc.kill()


def wait_until_taken(receipts, names, frames: int, timeout_s: float = 60.0) -> None:
    """Until the backend's receipts (published every second) count `frames` frames taken of every camera in
    `names`, or `timeout_s` passed (the caller's counts then show what is missing). The service stops at
    SIGTERM without draining its socket: a fixed wait lost the last frames on a loaded machine."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if receipts.poll(200):
            taken = {r.sensor_id: r.frames for r in pb.BackendReceipts.FromString(receipts.recv_multipart()[1]).sensors}
            if all(taken.get(name, 0) >= frames for name in names):
                return


def test_recording_has_every_message_with_its_schema(recorded):
    tmp, rig = recorded
    topics = {}
    with open(tmp / "run.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append(decoded)
            assert schema.encoding == "protobuf" and schema.name.startswith("edgepose.v1.")
    for cam in rig:
        assert len(topics["/edgepose/frame2d/" + cam.name]) == FRAMES
        assert topics["/edgepose/frame2d/" + cam.name][3].sensor_id == cam.name
        assert len(topics["/edgepose/feedback2d/" + cam.name]) == len(topics["/edgepose/skeletons3d"])
    live = (tmp / "live.jsonl").read_text().splitlines()
    assert len(topics["/edgepose/skeletons3d"]) == len(live) >= FRAMES - 2
    recording = read_recording(str(tmp / "run.mcap"))
    assert sorted(recording.attachments) == ["backend.yaml", "calibration.toml"]
    assert recording.attachments["calibration.toml"] == (tmp / "rig.toml").read_bytes()


def test_replay_of_the_recording_gives_the_same_skeletons(recorded):
    tmp, _ = recorded
    result = _cli("replay", "--mcap", str(tmp / "run.mcap"), "--out", str(tmp / "again.jsonl"), "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    live = (tmp / "live.jsonl").read_text().splitlines()
    assert summary["sets"] == len(live) and summary["identical"] == summary["sets"] and summary["unused_frames"] <= 4
    again = [json.loads(line) for line in (tmp / "again.jsonl").read_text().splitlines()]
    assert [p["persons"] for p in again] == [json.loads(line)["persons"] for line in live]
    assert sum(len(p["persons"]) for p in again) > FRAMES    # the persons were there, not an empty replay


def test_replay_with_another_config_differs_and_bad_files_are_named(recorded, tmp_path):
    tmp, _ = recorded
    result = _cli("replay", "--mcap", str(tmp / "run.mcap"), "--out", str(tmp_path / "raw.jsonl"),
                  "--no-skeleton-model", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["identical"] < summary["sets"]
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file at all")
    result = _cli("replay", "--mcap", str(tmp_path / "bad.mcap"), "--out", str(tmp_path / "x.jsonl"))
    assert result.returncode == 2 and "not a readable edgepose MCAP" in result.stderr


def test_an_empty_recording_says_what_is_wrong_with_it(tmp_path):
    """The MCAP reader's EndOfFile has no message: the error ended in an empty '()'."""
    (tmp_path / "empty.mcap").write_bytes(b"")
    result = _cli("replay", "--mcap", str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "x.jsonl"))
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"edgepose: error: recording {tmp_path / 'empty.mcap'}: not a readable edgepose MCAP (it ends before its "
        "records do)"]


@pytest.mark.timeout(900)
def test_a_minute_of_sixteen_cameras_replays_to_the_skeletons_it_recorded(tmp_path):
    """The issue's goal at full size: 60 s of the demo's 16-camera room (lab16) with 6 simulated persons at 15 Hz,
    recorded live, then `replay --mcap` gives every set's persons again."""
    rig = make_rig("lab16")
    seconds, fps = 60.0, 15.0
    truth = simulate(rig.area, persons=6, seconds=seconds, fps=fps, seed=0).joints
    counts = record_session(tmp_path, rig.cameras, truth, fps)
    frames = len(truth)
    assert counts["received"] == len(rig.cameras) * frames and counts["malformed"] == 0
    result = _cli("replay", "--mcap", str(tmp_path / "run.mcap"), "--out", str(tmp_path / "again.jsonl"), "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    live = (tmp_path / "live.jsonl").read_text().splitlines()
    assert summary["sets"] == len(live) == summary["identical"], summary
    again = [json.loads(line)["persons"] for line in (tmp_path / "again.jsonl").read_text().splitlines()]
    assert again == [json.loads(line)["persons"] for line in live]
    # Every set is accounted for: published (and replayed) or, when the machine is too busy for the live run to
    # keep up, counted stale; on an idle 2-core machine all are published.
    assert counts["frame_sets"] == len(live) + counts["stale_sets"] and counts["failed_sets"] == 0, counts
    assert sum(len(persons) == 6 for persons in again) >= min(len(again) // 2, 20)  # the six persons were there


def test_replay_of_cameras_whose_names_sort_otherwise_is_identical_with_every_reader(tmp_path):
    """cam1..cam12: the Skeletons3D lists them sorted (cam1, cam10, cam11, cam12, cam2, ...), the live sync in its
    own order; the pipeline steps them in the calibration's order whatever order they come in, so the replay
    (with either reader) gives the live bytes."""
    from edgepose.backend.pipeline import pipeline_from_config
    from edgepose.backend.recording import McapRecorder, session_attachments
    from edgepose.backend.sync import FrameSet, FrameSync
    from edgepose.proto.config import parse_backend_config
    from edgepose.proto.wire import decode_frame2d
    rig = ring_rig(12)
    assert [c.name for c in rig] != sorted(c.name for c in rig)
    save_calibration(str(tmp_path / "rig.toml"), rig)
    config = parse_backend_config("{}")
    config["calibration"] = str(tmp_path / "rig.toml")
    recorder = McapRecorder(str(tmp_path / "run.mcap"), session_attachments(config))
    pipeline, sync = pipeline_from_config(rig, config), FrameSync([c.name for c in rig])
    truth, rng = walking_persons(3, 20, fps=FPS), np.random.RandomState(2)
    for k in range(20):
        capture = 10 ** 18 + int(k * 1e9 / FPS)
        for frame in frame_set(rig, truth[k], capture, k, noise_px=2.0, rng=rng).values():
            payload = encode_frame2d(frame)
            recorder.frame(frame.sensor_id, payload, capture + 1000)
            sync.push(decode_frame2d(payload), capture + 1000)
        result = pipeline.step(sync.pop(capture + 2000, flush=True), now_ns=capture + 3000)
        recorder.skeletons(result.skeletons_payload, capture + 4000, capture + 3000)
    recorder.close()
    for reader in ("process", "inline"):
        run = _cli("replay", "--mcap", str(tmp_path / "run.mcap"), "--out", str(tmp_path / f"{reader}.jsonl"), "--json",
                   "--reader", reader)
        assert run.returncode == 0, run.stderr
        summary = json.loads(run.stdout)
        assert summary["sets"] == summary["identical"] == 20 and summary["unused_frames"] == 0
        assert summary["reader"] == reader and summary["stage_ms_per_frame"]["fusion"] > 0
    assert (tmp_path / "process.jsonl").read_bytes() == (tmp_path / "inline.jsonl").read_bytes()
    recorded = next(iter(RecordedSets(str(tmp_path / "run.mcap"))))
    assert list(recorded.frame_set.frames) == sorted(c.name for c in rig)   # as the Skeletons3D names them
    reversed_set = FrameSet(recorded.frame_set.time_ns, dict(reversed(list(recorded.frame_set.frames.items()))))
    steps = [pipeline_from_config(rig, config).step(frames, now_ns=recorded.now_ns).skeletons_payload
             for frames in (recorded.frame_set, reversed_set)]
    assert steps[0] == steps[1] == recorded.payload
