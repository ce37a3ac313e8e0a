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
from edgepose.backend.recording import RecordedSets, in_live_order, read_recording
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.calibration import save_calibration
from edgepose.proto.wire import encode_frame2d
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_backend_service import free_port

FPS = 15.0
FRAMES = 30


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 2-person, 4-camera session recorded by the real service."""
    tmp = tmp_path_factory.mktemp("rec")
    rig = ring_rig(4)
    save_calibration(str(tmp / "rig.toml"), rig)
    ports = [free_port() for _ in range(3)]
    (tmp / "backend.yaml").write_text(
        f"calibration: {tmp / 'rig.toml'}\n"
        f"endpoints: {{frames: 'tcp://127.0.0.1:{ports[0]}', feedback: 'tcp://127.0.0.1:{ports[1]}', "
        f"skeletons: 'tcp://127.0.0.1:{ports[2]}'}}\n"
        f"security: {{mode: plain}}\noutput: {{mcap: {tmp / 'run.mcap'}, jsonl: {tmp / 'live.jsonl'}}}\n")
    proc = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "backend", "run", "--config", str(tmp / "backend.yaml"),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        for line in proc.stderr:
            if "frames on" in line:
                break
        context = zmq.Context()
        push = context.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 1000)
        push.connect(f"tcp://127.0.0.1:{ports[0]}")
        truth = walking_persons(2, FRAMES, fps=FPS, speed_mps=0.5)
        rng = np.random.RandomState(1)
        t0 = time.time_ns()
        for k in range(FRAMES):
            for frame in frame_set(rig, truth[k], t0 + int(k * 1e9 / FPS), k, noise_px=1.0, rng=rng).values():
                push.send(encode_frame2d(frame))
            time.sleep(1.0 / FPS)
        time.sleep(0.5)
        push.close()
        context.term()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        counts = json.loads(out.strip().splitlines()[-1])
        assert counts["received"] == 4 * FRAMES and counts["malformed"] == 0 and counts["frame_sets"] >= FRAMES - 2
    finally:
        if proc.poll() is None:
            proc.kill()
    return tmp, rig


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


def test_replay_keeps_the_live_order_of_cameras_whose_names_sort_otherwise(tmp_path):
    """cam1..cam12: the Skeletons3D lists them sorted (cam1, cam10, cam11, cam12, cam2, ...), the live sync in the
    calibration's order, and the association depends on the order: the replay must step the live order."""
    from edgepose.backend.pipeline import pipeline_from_config
    from edgepose.backend.recording import McapRecorder, session_attachments
    from edgepose.backend.sync import FrameSync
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
    live = in_live_order(recorded.frame_set, [c.name for c in rig][::-1] + ["elsewhere"])
    assert list(live.frames) == [c.name for c in rig][::-1] and live.time_ns == recorded.frame_set.time_ns
    assert in_live_order(recorded.frame_set, ["cam3", "cam1"]).frames.keys() == recorded.frame_set.frames.keys()
