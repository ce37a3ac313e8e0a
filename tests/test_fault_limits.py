"""Input limits on real sockets: the fleet's admin socket answers malformed requests (deep JSON, wrong
types) with an error instead of dying; plain-mode hellos from thousands of new ids create no state files;
the backend's receiver drops and counts capture stamps outside the window around its clock."""
import json
import os
import stat
import threading
import time

import pytest
import zmq
from edgepose.backend.receiver import Receiver
from edgepose.fleet.requests import FleetError
from edgepose.fleet.server import MAX_UNPROVISIONED, FleetServer
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import topics, wire

WAIT_S = 15.0  # a bound on waiting, not a measurement


@pytest.fixture
def fleet(tmp_path):
    server = FleetServer(str(tmp_path / "state"), "tcp://127.0.0.1:*")  # plain: the admin socket is ipc://
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    context = zmq.Context()
    admin = context.socket(zmq.REQ)
    admin.setsockopt(zmq.LINGER, 0)
    admin.connect(server.admin_endpoint)

    def ask(data: bytes):
        admin.send(data)
        assert admin.poll(int(WAIT_S * 1000)), "the fleet did not answer"
        return json.loads(admin.recv())

    yield server, context, ask
    server.stop.set()
    thread.join()
    admin.close(0)
    context.term()
    server.close()


@pytest.mark.parametrize("data, expected", [
    (b"[" * 100000 + b"]" * 100000, "nests 100000 deep"),
    (b'{"cmd": "status", "x": ' + b"[" * 5000 + b"]" * 5000 + b"}", "nests"),
    (json.dumps({"cmd": "push", "yaml_text": 5, "to_all": True}).encode(), "yaml_text"),
    (json.dumps({"cmd": "push", "yaml_text": None, "sensor": "cam1"}).encode(), "yaml_text"),
    (json.dumps({"cmd": "push", "yaml_text": "a: 1\n", "sensor": ["cam1"]}).encode(), "sensor"),
    (json.dumps({"cmd": "push", "yaml_text": "a: 1\n", "sensor": "bad id!"}).encode(), "not a sensor id"),
    (json.dumps({"cmd": "rollback", "sensor": {"a": 1}}).encode(), "rollback: sensor"),
    (b"\xff\xfe", "UTF-8"),
    (b"[1, 2]", "JSON object"),
    (b'{"cmd": "status"', "JSON"),
])
def test_malformed_admin_requests_get_an_error_reply(fleet, data, expected):
    server, _, ask = fleet
    reply = ask(data)
    assert reply["ok"] is False and expected in reply["error"]
    status = ask(b'{"cmd": "status"}')  # still serving
    assert status["ok"] is True and status["sensors"] == []


def hello(sensor_id: str, version: int = 1) -> list:
    return [topics.FLEET_HELLO, pb.SensorHello(sensor_id=sensor_id, config_version=version).SerializeToString()]


def test_hellos_from_unprovisioned_ids_create_no_state_files(fleet, tmp_path):
    server, context, ask = fleet
    assert ask(json.dumps({"cmd": "push", "yaml_text": "detector: {period_s: 0.5}\n", "to_all": True}).encode())["ok"]
    assert ask(json.dumps({"cmd": "push", "yaml_text": "detector: {period_s: 0.5}\n", "sensor": "cam7"}).encode())["ok"]
    dealer = context.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.setsockopt(zmq.SNDHWM, 0)
    dealer.connect(server.endpoint)
    try:
        for n in range(3000):
            dealer.send_multipart(hello("scan%d" % n))
        dealer.send_multipart(hello("cam7"))
        deadline = time.monotonic() + WAIT_S
        while "cam7" not in server.sensors and time.monotonic() < deadline:
            time.sleep(0.05)
        assert dealer.poll(int(WAIT_S * 1000))  # cam7, pushed to by name, is offered its config
        kind, payload = dealer.recv_multipart()
        offer = pb.ConfigOffer.FromString(payload)
        assert kind == topics.FLEET_OFFER and offer.sensor_id == "cam7"
    finally:
        dealer.close(0)
    state_files = sorted(os.listdir(os.path.join(str(tmp_path / "state"), "sensors")))
    assert state_files == ["cam7.json"]
    assert len(server.sensors) <= MAX_UNPROVISIONED + 1 and server.dropped >= 3000 - MAX_UNPROVISIONED


def frame(sensor_id: str, seq: int, capture_ns: int) -> bytes:
    return wire.encode_frame2d(wire.Frame2D(sensor_id, seq, capture_ns, capture_ns, 640, 480, 1, 0, {}, None,
                                            wire.Persons2D.empty()))


def test_receiver_drops_and_counts_capture_stamps_outside_the_window():
    context = zmq.Context()
    receiver = Receiver("tcp://127.0.0.1:*", context=context, max_future_s=0.5, max_past_s=30.0)
    push = context.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(receiver.endpoint)
    try:
        now = time.time_ns()
        stamps = {"cam1": [now + int(1e9), now - int(60e9), now], "cam2": [now + int(1e9)] * 3 + [now - int(1e8)]}
        for sensor_id, times in stamps.items():
            for seq, capture in enumerate(times):
                push.send(frame(sensor_id, seq, capture))
        got = []
        deadline = time.monotonic() + WAIT_S
        while receiver.received < 7 and time.monotonic() < deadline:
            got += receiver.receive(100)
        assert sorted((f.sensor_id, f.seq) for f in got) == [("cam1", 2), ("cam2", 3)]
        assert receiver.out_of_window == {"cam1": {"future": 1, "past": 1}, "cam2": {"future": 3, "past": 0}}
        assert receiver.malformed == 0
    finally:
        push.close(0)
        receiver.close()
        context.term()


def test_receiver_window_must_not_be_negative():
    with pytest.raises(ValueError, match="sync.max_future_s"):
        Receiver("tcp://127.0.0.1:*", max_future_s=-1.0)


def test_plain_mode_binds_loopback_and_the_admin_socket_is_owner_only(fleet, tmp_path):
    server, _, ask = fleet
    assert server.endpoint.startswith("tcp://127.0.0.1:")  # asked for tcp://127.0.0.1:*; the wildcard below
    wildcard = FleetServer(str(tmp_path / "state2"), "tcp://*:*")
    try:
        assert wildcard.endpoint.startswith("tcp://127.0.0.1:")
        path = wildcard.admin_endpoint[len("ipc://"):]
        assert wildcard.admin_endpoint.startswith("ipc://") and path.startswith(str(tmp_path / "state2"))
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    finally:
        wildcard.close()
    with pytest.raises(FleetError, match="ipc://PATH"):
        FleetServer(str(tmp_path / "state3"), "tcp://127.0.0.1:*", "tcp://127.0.0.1:*")
    assert topics.bind_endpoint("tcp://*:5555", plain=True) == "tcp://127.0.0.1:5555"
    assert topics.bind_endpoint("tcp://0.0.0.0:5555", plain=True) == "tcp://0.0.0.0:5555"  # named: as given
    assert topics.bind_endpoint("tcp://*:5555", plain=False) == "tcp://*:5555"


def test_backend_never_publishes_a_stale_frame_set(tmp_path):
    """Frame sets captured 5 s ago (what a stalled backend finds queued) are counted, not fused and published;
    fresh ones after them are."""
    import numpy as np
    from edgepose.backend.service import BackendService
    from edgepose.sim.chaos import _backend_config, _valid_frame_sets

    service = BackendService(_backend_config(str(tmp_path)))
    thread = threading.Thread(target=service.run, kwargs={"poll_ms": 2}, daemon=True)
    thread.start()
    context = zmq.Context()
    push = context.socket(zmq.PUSH)
    sub = context.socket(zmq.SUB)
    for sock in (push, sub):
        sock.setsockopt(zmq.LINGER, 0)
    for topic in (topics.SKELETONS_TOPIC, topics.RECEIPTS_TOPIC):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(service.skeletons_pub.socket.getsockopt_string(zmq.LAST_ENDPOINT))
    push.connect(service.receiver.endpoint)
    rng = np.random.RandomState(0)

    def skeletons_arrived(wait_ms: int = 0) -> bool:
        """Whether a Skeletons3D arrived (within `wait_ms`); what arrived is read (receipts too)."""
        found = False
        while sub.poll(wait_ms):
            topic = sub.recv_multipart()[0]
            found = found or topic == topics.SKELETONS_TOPIC
            wait_ms = 0
        return found

    try:
        # The backend's receipts (each second, on the same socket) show the subscription is live, so that
        # "nothing published" below is a finding, not a subscription still on its way.
        assert sub.poll(int(WAIT_S * 1000)), "no receipts from the backend within %s s" % WAIT_S
        assert not skeletons_arrived()
        # One set at a time, each once the one before was counted, its frames at one capture time: pushed all at
        # once, how many sets the sync forms (a sensor's frames beyond its buffer are superseded, a frame that
        # comes after its set went out starts one of its own) depends on when its thread runs, not on the rule
        # under test; at one capture time such a frame is late.
        stale = _valid_frame_sets(service.cameras, 0, 20, rng)
        for k, frames in enumerate(stale):
            capture_ns = time.time_ns() - int(5e9)
            for f in frames.values():
                push.send(wire.encode_frame2d(f._replace(capture_ns=capture_ns)))
            deadline = time.monotonic() + WAIT_S
            while service.stale_sets < k + 1 and time.monotonic() < deadline:
                time.sleep(0.01)
        assert service.stale_sets == len(stale) and not skeletons_arrived()  # counted, nothing published
        published, seq = 0, 100
        deadline = time.monotonic() + WAIT_S
        while not published and time.monotonic() < deadline:
            for frames in _valid_frame_sets(service.cameras, seq, 10, rng):
                for f in frames.values():
                    push.send(wire.encode_frame2d(f._replace(capture_ns=time.time_ns())))
                time.sleep(1 / 30)
            published = skeletons_arrived(100)
            seq += 10
        assert published and thread.is_alive()
    finally:
        service.stop_event.set()
        thread.join()
        push.close(0)
        sub.close(0)
        context.term()
        service.close()
