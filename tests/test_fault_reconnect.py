"""Self-healing sensor sockets on real CURVE sockets: a backend that refuses the sensor's key and is then
fixed, a foreign (non-ZeroMQ) service on the backend port and then the real backend, a rogue plain-mode fleet
and then the real one. In each case libzmq alone never connects again; the sensor must."""
import os
import socket
import threading
import time

import pytest
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.backend.receiver import Receiver
from edgepose.device.config_agent import ConfigAgent
from edgepose.device.feedback_receiver import FeedbackReceiver
from edgepose.device.reconnect import ABSENT, Backoff, HealingSocket
from edgepose.device.sender import FrameSender
from edgepose.fleet.server import FleetServer
from edgepose.proto import keys, security, topics, wire
from edgepose.proto.config import parse_sensor_config
from helpers_fleet import Site, free_port

WAIT_S = 15.0  # a bound on waiting, not a measurement: healing takes well under 5 s


def frame(seq):
    return wire.encode_frame2d(wire.Frame2D("cam1", seq, time.time_ns(), time.time_ns(), 640, 480, 1, 0, {},
                                            None, wire.Persons2D.empty()))


def retry(bind):
    """`bind()`, again while the port is still held by the previous owner's asynchronous close."""
    for _ in range(100):
        try:
            return bind()
        except (ValueError, zmq.ZMQError, OSError):
            time.sleep(0.05)
    return bind()


class Backend:
    """The backend's PULL and PUB as BackendService builds them: CURVE servers under one authenticator whose
    allow-list is `allowed`."""

    def __init__(self, site, allowed, port, pub_port):
        self.context = zmq.Context()
        sec = site.security("backend")
        self.auth = start_authenticator(self.context, sec, allowed, "backend")
        self.receiver = retry(lambda: Receiver("tcp://127.0.0.1:%d" % port, context=self.context, socket_security=sec))
        self.pub = self.context.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        security.secure_server(self.pub, sec, "feedback")
        retry(lambda: self.pub.bind("tcp://127.0.0.1:%d" % pub_port))

    def close(self):
        self.receiver.close()
        self.pub.close(0)
        self.auth.stop()
        self.context.term()


def pump(sender, feedback, backend, until, seconds):
    """Send frames (and publish feedback) until `until(frames, feedback_count)` holds or `seconds` pass."""
    frames, seen, seq = [], 0, 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until(frames, seen):
        seq += 1
        sender.send(frame(seq))
        if backend is not None:
            frames += backend.receiver.receive(20)
            backend.pub.send_multipart([topics.feedback_topic("cam1"), wire.encode_feedback2d(
                wire.Feedback2D("cam1", seq, 1, 0, wire.Persons2D.empty()))])
        else:
            time.sleep(0.02)
        feedback.poll()
        seen = feedback.received
    return frames, seen


@pytest.fixture
def sensor(tmp_path):
    site = Site(str(tmp_path))
    port, pub_port = free_port(), free_port()
    context = zmq.Context()
    sec, backend_key = site.security("cam1"), keys.load_public_key(site.public("backend"))
    sender = FrameSender("tcp://127.0.0.1:%d" % port, context=context, socket_security=sec, server_key=backend_key)
    feedback = FeedbackReceiver("tcp://127.0.0.1:%d" % pub_port, "cam1", context=context, socket_security=sec,
                                server_key=backend_key)
    yield site, port, pub_port, sender, feedback
    sender.close()
    feedback.close()
    context.term()


def test_sensor_comes_back_when_the_backend_allows_its_key(sensor, tmp_path):
    site, port, pub_port, sender, feedback = sensor
    empty = str(tmp_path / "empty-allow-list")
    os.makedirs(os.path.join(empty, "sensors"))
    os.makedirs(os.path.join(empty, "consumers"))
    backend = Backend(site, empty, port, pub_port)
    try:
        frames, seen = pump(sender, feedback, backend, lambda f, s: sender.link.rebuilds >= 2
                            and feedback.link.rebuilds >= 2, WAIT_S)
        assert not frames and not seen  # refused: nothing gets through
        assert sender.link.refusals >= 2 and sender.link.rebuilds >= 1 and feedback.link.rebuilds >= 1
    finally:
        backend.close()
    backend = Backend(site, site.backend_allowed(), port, pub_port)
    try:
        frames, seen = pump(sender, feedback, backend, lambda f, s: f and s, WAIT_S)
        assert {f.sensor_id for f in frames} == {"cam1"} and seen > 0
        assert sender.flowing(1.0)
    finally:
        backend.close()


class ForeignService:
    """A TCP listener that is not ZeroMQ: it answers every connection with an HTTP error and keeps it open."""

    def __init__(self, port):
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        retry(lambda: self.listener.bind(("127.0.0.1", port)))
        self.listener.listen(16)
        self.listener.settimeout(0.05)
        self.stopped = threading.Event()
        self.connections = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self.stopped.is_set():
            try:
                conn, _ = self.listener.accept()
            except socket.timeout:
                continue
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            self.connections.append(conn)

    def close(self):
        self.stopped.set()
        self._thread.join()
        self.listener.close()
        for conn in self.connections:
            conn.close()


def test_sensor_comes_back_after_a_foreign_service_held_the_backend_port(sensor):
    site, port, pub_port, sender, feedback = sensor
    foreign = [ForeignService(port), ForeignService(pub_port)]
    try:
        frames, _ = pump(sender, feedback, None, lambda f, s: sender.link.rebuilds >= 2
                         and feedback.link.rebuilds >= 2, WAIT_S)
        assert sender.link.refusals >= 2 and feedback.link.refusals >= 2
        assert sender.sent == 0 and not sender.flowing(0.0)  # something answers, nothing is taken
    finally:
        for service in foreign:
            service.close()
    backend = Backend(site, site.backend_allowed(), port, pub_port)
    try:
        frames, seen = pump(sender, feedback, backend, lambda f, s: f and s, WAIT_S)
        assert {f.sensor_id for f in frames} == {"cam1"} and seen > 0
    finally:
        backend.close()


def test_a_stopped_backend_reads_as_down_not_as_refusing(tmp_path):
    context = zmq.Context()
    sender = FrameSender("tcp://127.0.0.1:%d" % free_port(), context=context)
    try:
        deadline = time.monotonic() + WAIT_S
        while sender.link.peer != ABSENT and time.monotonic() < deadline:
            sender.send(b"x")
            time.sleep(0.05)
        assert sender.link.peer == ABSENT and sender.sent == 0
        assert sender.flowing(0.0)  # nothing listens: the watchdog keeps being fed
        assert sender.link.rebuilds == 0
    finally:
        sender.close()
        context.term()


def test_oversized_frames_are_counted_and_the_largest_allowed_arrives_under_curve(sensor, tmp_path):
    site, port, pub_port, sender, feedback = sensor
    backend = Backend(site, site.backend_allowed(), port, pub_port)
    try:
        pump(sender, feedback, backend, lambda f, s: f, WAIT_S)
        assert not sender.send(b"\0" * (topics.MAX_PAYLOAD_BYTES + 1)) and sender.oversized == 1
        before = backend.receiver.received
        deadline = time.monotonic() + WAIT_S
        while backend.receiver.received == before and time.monotonic() < deadline:
            sender.send(b"\0" * topics.MAX_PAYLOAD_BYTES)
            backend.receiver.receive(50)
        assert backend.receiver.received > before  # arrives (as a malformed frame, counted), not lost unseen
        assert sender.oversized == 1
    finally:
        backend.close()


def test_config_agent_reconnects_after_a_rogue_plain_fleet(tmp_path):
    site = Site(str(tmp_path))
    port = free_port()
    endpoint = "tcp://127.0.0.1:%d" % port
    text = "version: 1\nsensor: {id: cam1}\nsecurity: {mode: curve}\n"
    config_path = str(tmp_path / "sensor.yaml")
    with open(config_path, "w") as handle:
        handle.write(text)
    running = parse_sensor_config(text, config_path, str(tmp_path))
    rogue_context = zmq.Context()
    rogue = rogue_context.socket(zmq.ROUTER)
    rogue.setsockopt(zmq.LINGER, 0)
    rogue.bind(endpoint)
    agent = ConfigAgent(endpoint, config_path, running, text, lambda config, changed: None, site.security("cam1"),
                        keys.load_public_key(site.public("fleet")), status_interval_s=0.2)
    try:
        deadline = time.monotonic() + WAIT_S
        while agent.link.rebuilds < 2 and time.monotonic() < deadline:
            agent.poll()
            assert not rogue.poll(20)  # the rogue never hears the sensor
        assert agent.link.refusals >= 2 and agent.link.rebuilds >= 1
    finally:
        rogue.close(0)
        rogue_context.term()
    fleet_sec = security.load_security(security.CURVE, os.path.join(site.state, "keys", "fleet.key_secret"), "fleet")
    server = FleetServer(site.state, endpoint, "tcp://127.0.0.1:*", fleet_sec, site.fleet_allowed())
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while "cam1" not in server.sensors and time.monotonic() < deadline:
            agent.poll()
            time.sleep(0.02)
        assert "cam1" in server.sensors  # the real fleet heard the hello
    finally:
        server.stop.set()
        thread.join()
        server.close()
        agent.close()


def test_backoff_is_bounded_jittered_and_resets():
    import random

    backoff = Backoff(first_s=0.1, max_s=0.8, jitter=0.5, rng=random.Random(7))
    delays = [backoff.delay() for _ in range(8)]
    assert all(0.05 <= d <= 0.8 for d in delays) and max(delays[4:]) > 0.4
    assert len(set(delays)) == len(delays)  # jittered: no two equal
    backoff.reset()
    assert backoff.delay() <= 0.1
    with pytest.raises(ValueError, match="first_s"):
        Backoff(first_s=0)


def test_healing_socket_rebuilds_only_after_a_handshake_failure(tmp_path):
    site = Site(str(tmp_path))
    context = zmq.Context()
    plain = context.socket(zmq.PULL)
    port = plain.bind_to_random_port("tcp://127.0.0.1")

    def make(watch):
        sock = context.socket(zmq.PUSH)
        sock.setsockopt(zmq.LINGER, 0)
        security.secure_client(sock, site.security("cam1"), keys.load_public_key(site.public("backend")))
        watch(sock)
        sock.connect("tcp://127.0.0.1:%d" % port)
        return sock

    link = HealingSocket(make, "test", Backoff(first_s=0.05, max_s=0.1))
    try:
        deadline = time.monotonic() + WAIT_S
        while link.rebuilds == 0 and time.monotonic() < deadline:
            link.check()
            time.sleep(0.02)
        assert link.refusals >= 1 and link.rebuilds >= 1  # a plain server cannot complete a CURVE handshake
    finally:
        link.close(0)
        plain.close(0)
        context.term()


def test_watchdog_is_fed_while_the_backend_is_down_but_not_while_something_refuses_the_frames(sensor, tmp_path):
    from edgepose.device.sdnotify import Notifier, WatchdogPinger

    site, port, pub_port, sender, feedback = sensor
    path = str(tmp_path / "notify")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(path)
    pinger = WatchdogPinger(Notifier({"NOTIFY_SOCKET": path}), lambda: sender.flowing(0.2), interval_s=1.0)
    try:
        deadline = time.monotonic() + WAIT_S
        while sender.link.peer != ABSENT and time.monotonic() < deadline:
            sender.send(frame(1))
            time.sleep(0.02)
        time.sleep(0.3)  # frames offered and refused for longer than the 0.2 s bound
        assert sender.link.peer == ABSENT and pinger.tick()  # nothing listens: down on purpose, fed
        assert listener.recv(64) == b"WATCHDOG=1"
        foreign = ForeignService(port)
        try:
            while sender.link.refusals == 0 and time.monotonic() < deadline:
                sender.send(frame(2))
                time.sleep(0.02)
            time.sleep(0.3)
            sender.send(frame(3))
            assert sender.link.peer != ABSENT and not pinger.tick()  # something answers and takes nothing
        finally:
            foreign.close()
    finally:
        listener.close()
