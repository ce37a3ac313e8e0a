"""`edgepose view` against a running backend, both real subprocesses, read by a real Foxglove WebSocket client
(the Foxglove WebSocket protocol, foxglove.sdk.v1, over `websockets`): the channels are advertised with their protobuf schemas,
the camera frusta come from the calibration and the skeletons are the persons the sensors see; `edgepose record`
beside it writes the same scene to an MCAP file."""
import asyncio
import base64
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
from edgepose.backend.live_view import frustum_points
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.calibration import save_calibration
from edgepose.proto.wire import encode_frame2d
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from helpers_devapp import free_port
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

websockets = pytest.importorskip("websockets", reason="the WebSocket client: pip install websockets")


def _start(args, ready):
    proc = subprocess.Popen([sys.executable, "-m", "edgepose.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if ready in line:
            return proc, line
    raise AssertionError("".join(lines))


def _message_class(channel):
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _collect(url, topics, push_frames, wanted):
    """Subscribe to `topics`, push the frames, return {topic: [decoded messages]} once `wanted` says enough."""
    got = {t: [] for t in topics}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        channels = {}
        while set(topics) - {c["topic"] for c in channels.values()}:
            message = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if message["op"] == "advertise":
                channels.update({c["id"]: c for c in message["channels"]})
        by_topic = {c["topic"]: c for c in channels.values()}
        subs = {i: by_topic[t] for i, t in enumerate(topics, 1)}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        classes = {i: _message_class(c) for i, c in subs.items() if c["encoding"] == "protobuf"}
        loop = asyncio.get_running_loop()
        pushing = loop.run_in_executor(None, push_frames)
        deadline = time.monotonic() + 30
        while not wanted(got) and time.monotonic() < deadline:
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, bytes) and data[0] == 1:
                sub, _ = struct.unpack_from("<IQ", data, 1)
                payload = data[13:]
                decoded = classes[sub].FromString(payload) if sub in classes else json.loads(payload)
                got[subs[sub]["topic"]].append(decoded)
        await pushing
    return got


def test_live_view_shows_the_backend_in_foxglove(tmp_path):
    rig = ring_rig(4)
    save_calibration(str(tmp_path / "rig.toml"), rig)
    ports = [free_port() for _ in range(3)]
    (tmp_path / "backend.yaml").write_text(
        f"calibration: {tmp_path / 'rig.toml'}\nsecurity: {{mode: plain}}\n"
        f"endpoints: {{frames: 'tcp://127.0.0.1:{ports[0]}', feedback: 'tcp://127.0.0.1:{ports[1]}', "
        f"skeletons: 'tcp://127.0.0.1:{ports[2]}'}}\n")
    backend, _ = _start(["backend", "run", "--config", str(tmp_path / "backend.yaml")], "frames on")
    view = recorder = None
    try:
        recorder, _ = _start(["record", "--config", str(tmp_path / "backend.yaml"), "--out", str(tmp_path / "s.mcap"),
                              "--json"], "record: recording to")
        view, line = _start(["view", "--config", str(tmp_path / "backend.yaml"), "--port", "0", "--json"],
                            "view: ws://")
        url = line.strip().split("view: ")[1]
        truth = walking_persons(2, 200, fps=15.0, speed_mps=0.3)

        def push_frames():
            context = zmq.Context()
            push = context.socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 0)
            push.connect(f"tcp://127.0.0.1:{ports[0]}")
            rng = np.random.RandomState(0)
            t0 = time.time_ns()
            for k in range(60):
                for frame in frame_set(rig, truth[k], t0 + int(k * 1e9 / 15), k, noise_px=0.5, rng=rng).values():
                    push.send(encode_frame2d(frame))
                time.sleep(1 / 15)
            push.close()
            context.term()

        topics = ["/skeletons", "/cameras", "/feedback/" + rig[0].name, "/sensors"]
        got = asyncio.run(_collect(url, topics, push_frames,
                                   lambda g: sum(len(u.entities) == 2 for u in g["/skeletons"]) >= 5 and g["/cameras"]))
        cameras = got["/cameras"][-1].entities
        assert sorted(e.id for e in cameras) == sorted("camera/" + c.name for c in rig)
        first = next(e for e in cameras if e.id == "camera/" + rig[0].name)
        drawn = np.array([[p.x, p.y, p.z] for p in first.lines[0].points])
        np.testing.assert_allclose(drawn, frustum_points(rig[0]), atol=1e-6)
        two = [u for u in got["/skeletons"] if len(u.entities) == 2][-1]
        assert all(e.frame_id == "world" and len(e.spheres) == 17 for e in two.entities)
        spheres = np.array([[[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in e.spheres]
                            for e in two.entities])
        assert two.entities[0].timestamp.seconds > 0
        error = np.linalg.norm(spheres[:, None, None] - truth[None, :60], axis=-1).mean(axis=-1)   # (2, frames, 2)
        assert np.all(error.min(axis=(1, 2)) < 0.05), error.min(axis=(1, 2))
        assert got["/feedback/" + rig[0].name] and got["/sensors"][-1][rig[0].name]["in_last_set"] is True
        view.send_signal(signal.SIGTERM)
        out, err = view.communicate(timeout=20)
        assert view.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["skeletons"] >= 5
        recorder.send_signal(signal.SIGTERM)
        out, err = recorder.communicate(timeout=20)
        assert recorder.returncode == 0, err
        with open(tmp_path / "s.mcap", "rb") as handle:       # what Foxglove opens: the same scene
            reader = make_reader(handle, decoder_factories=[DecoderFactory()])
            scenes = [(channel.topic, len(decoded.entities)) for _, channel, _, decoded
                      in reader.iter_decoded_messages(topics=["/skeletons", "/cameras"])]
        assert ("/cameras", 4) in scenes and scenes.count(("/skeletons", 2)) >= 5
    finally:
        for proc in (view, recorder, backend):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()


@pytest.mark.parametrize("command", [["view", "--port", "0"], ["record", "--out", "s.mcap", "--seconds", "1"]])
def test_a_curve_consumer_without_its_key_is_told_the_option(tmp_path, command):
    """A curve-mode backend (the default) needs the consumer's own key: the error names `--secret-key`, the
    option it comes from, and the command (not the config's security.secret_key, which is the backend's key)."""
    save_calibration(str(tmp_path / "rig.toml"), ring_rig(4))
    (tmp_path / "backend.yaml").write_text(f"calibration: {tmp_path / 'rig.toml'}\n")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", command[0], "--config", str(tmp_path / "backend.yaml"),
                           *command[1:]], capture_output=True, text=True, timeout=60, cwd=str(tmp_path))
    assert done.returncode == 2 and not (tmp_path / "s.mcap").exists()
    assert done.stderr.strip().splitlines() == [
        f"edgepose: error: {command[0]}: --secret-key is not set: point it at this machine's NAME.key_secret "
        "(create one with `edgepose keys generate NAME`)"]


@pytest.mark.parametrize("command", [["view", "--port", "0"], ["record", "--out", "s.mcap", "--seconds", "1"]])
def test_a_consumer_refuses_a_connect_host_no_endpoint_can_name(tmp_path, command):
    """--connect replaces the * of the backend's endpoints: a value no tcp:// endpoint can hold is refused in one
    line before anything starts (it was a ZMQError traceback from the first connect)."""
    save_calibration(str(tmp_path / "rig.toml"), ring_rig(4))
    (tmp_path / "backend.yaml").write_text(f"calibration: {tmp_path / 'rig.toml'}\nsecurity: {{mode: plain}}\n")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", command[0], "--config", str(tmp_path / "backend.yaml"),
                           "--connect", "tcp://backend", *command[1:]], capture_output=True, text=True, timeout=60,
                          cwd=str(tmp_path))
    assert done.returncode == 2 and not (tmp_path / "s.mcap").exists()
    assert done.stderr.strip().splitlines()[-1] == (
        "edgepose: error: --connect 'tcp://backend': give the backend's host name or IP address (e.g. 10.0.0.2)")


def test_an_address_view_cannot_use_is_named_in_one_line_and_it_exits(tmp_path):
    """A --connect host ZeroMQ refuses raised ZMQError and then hung (the socket that failed to connect was never
    closed, and the context waited for it); a WebSocket address that cannot be bound raised RuntimeError."""
    save_calibration(str(tmp_path / "rig.toml"), ring_rig(2))
    (tmp_path / "backend.yaml").write_text(f"calibration: {tmp_path / 'rig.toml'}\nsecurity: {{mode: plain}}\n")
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        for args, message in (
                (["record", "--out", str(tmp_path / "s.mcap"), "--connect", "no such host"],
                 "edgepose: error: --connect 'no such host': give the backend's host name or IP address"),
                (["view", "--port", str(port)], "edgepose: error: WebSocket 127.0.0.1:%d: cannot serve there" % port)):
            run = subprocess.run([sys.executable, "-m", "edgepose.cli", "--log-level", "ERROR", args[0], "--config",
                                  str(tmp_path / "backend.yaml"), *args[1:]], capture_output=True, text=True,
                                 timeout=60)
            assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
            lines = run.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(message), lines
    finally:
        taken.close()
