"""The sensor's config agent against a test fleet ROUTER over real CURVE sockets: every offer gets one ack,
bad ones are rejected with the `config check` message and leave the running config and the file alone,
failed starts roll back, only the fleet's key is trusted, and mutated YAML never crashes it."""
import os
import time

import pytest
import yaml
import zmq
from edgepose.device.config_agent import ACK, HELLO, OFFER, ConfigAgent, sha256_text
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import keys, security
from edgepose.proto.config import MAX_CONFIG_BYTES, parse_sensor_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

RUNNING = "version: 3\nsensor: {id: cam1}\nfeedback: {alpha: 0.056, beta: 0.876}\n"


class Harness:
    """A CURVE ROUTER holding `server_name`'s key and a ConfigAgent (key cam1, trusting 'fleet') connected to it."""

    def __init__(self, folder, server_name="fleet", health_timeout_s=20.0, frames=True):
        self.folder = folder
        self.frames = frames  # a pipeline sending frames (a restarted one proves healthy)
        for name in ("fleet", "cam1", "impostor"):
            if not os.path.exists(os.path.join(folder, name + ".key")):
                keys.generate_keypair(name, folder)
        self.context = ClosingContext()
        self.router = self.context.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        security.secure_server(self.router, security.load_security(
            "curve", os.path.join(folder, server_name + ".key_secret"), "test fleet"))
        port = self.router.bind_to_random_port("tcp://127.0.0.1")
        self.path = os.path.join(folder, "sensor.yaml")
        with open(self.path, "w") as handle:
            handle.write(RUNNING)
        self.applied = []
        self.fail_with = None
        sensor = security.load_security("curve", os.path.join(folder, "cam1.key_secret"), "cam1")
        self.agent = ConfigAgent("tcp://127.0.0.1:%d" % port, self.path, parse_sensor_config(RUNNING), RUNNING,
                                 self.apply, sensor, keys.load_public_key(os.path.join(folder, "fleet.key")),
                                 status_interval_s=0.2, health_timeout_s=health_timeout_s, context=self.context)
        self.routing = None

    def apply(self, config, changed):
        self.applied.append((config["version"], changed))
        if self.fail_with is not None and config["version"] != 3:  # the running version 3 always starts
            raise RuntimeError(self.fail_with)

    def receive(self, kind, timeout=5.0):
        """Poll the agent until the router gets a message of `kind`; its decoded body, or None."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.frames:
                self.agent.frame_sent()
            self.agent.poll()
            if self.router.poll(20):
                routing, got, payload = self.router.recv_multipart()
                self.routing = routing
                if got == kind:
                    message = {HELLO: pb.SensorHello, ACK: pb.ConfigAck}[kind]()
                    message.ParseFromString(payload)
                    return message
        return None

    def offer(self, text, version, sha256=None, sensor_id="cam1"):
        if self.routing is None:
            assert self.receive(HELLO) is not None
        offer = pb.ConfigOffer(sensor_id=sensor_id, version=version, yaml=text,
                               sha256=sha256 if sha256 is not None else sha256_text(text))
        self.router.send_multipart([self.routing, OFFER, offer.SerializeToString()])
        return self.receive(ACK)

    def on_disk(self):
        with open(self.path) as handle:
            return handle.read()

    def close(self):
        self.agent.close()
        self.context.close()


@pytest.fixture
def harness(tmp_path):
    h = Harness(str(tmp_path))
    yield h
    h.close()


def test_hello_carries_the_running_version_and_hash(harness):
    hello = harness.receive(HELLO)
    assert (hello.sensor_id, hello.config_version, hello.config_sha256) == ("cam1", 3, sha256_text(RUNNING))


def test_a_valid_offer_is_written_applied_and_acked(harness):
    text = RUNNING.replace("version: 3", "version: 4").replace("0.056", "0.1")
    ack = harness.offer(text, 4)
    assert (ack.result, ack.version, ack.sha256, ack.error, ack.running_version) == (
        pb.ConfigAck.APPLIED, 4, sha256_text(text), "", 4)
    assert harness.on_disk() == text and open(harness.agent.good_path).read() == text
    assert harness.applied == [(4, ["feedback.alpha", "version"])]
    assert harness.receive(HELLO).config_version == 4


@pytest.mark.parametrize("text, version, message", [
    ("version: 4\ncamera: {fps: [}\n", 4, "not valid YAML"),
    ("version: 4\ncamera: {fps: thirty}\n", 4, 'camera.fps: expected an integer from 1 to 1000, got "thirty"'),
    ("version: 4\ncamera: {colour: red}\n", 4, "camera.colour: unknown key"),
    ("version: 4\nfeedback: {alpha: 0.5, beta: 0.6}\n", 4, "feedback.alpha + feedback.beta"),
    ("version: 2\n", 2, "version 2 is not newer than the running version 3"),
    ("version: 3\n", 3, "version 3 is not newer than the running version 3"),
    ("version: 5\n", 4, "the YAML says version 5"),
    ("version: 4\nsensor: {id: cam2}\n", 4, "sensor.id 'cam2' is not this sensor's 'cam1'"),
    ("version: 4\n# " + "x" * MAX_CONFIG_BYTES + "\n", 4, "larger than the %d allowed" % MAX_CONFIG_BYTES),
], ids=["yaml", "schema", "unknown-key", "cross-check", "older", "replay", "version-mismatch", "other-id",
        "too-large"])
def test_bad_offers_are_rejected_with_the_message_and_the_running_config_stays(harness, text, version, message):
    ack = harness.offer(text, version)
    assert ack.result == pb.ConfigAck.REJECTED and message in ack.error, ack.error
    assert ack.running_version == 3 and harness.on_disk() == RUNNING and harness.applied == []
    assert harness.agent.running["version"] == 3


def test_the_running_config_offered_again_is_acked_again(harness):
    text = "version: 4\n"
    assert harness.offer(text, 4).result == pb.ConfigAck.APPLIED
    ack = harness.offer(text, 4)  # the fleet lost the first ack (restart) and offers once more
    assert (ack.result, ack.error, ack.running_version) == (pb.ConfigAck.APPLIED, "", 4)
    assert harness.applied == [(4, ["version"])]


def test_offer_damaged_in_transit_or_for_another_sensor_is_rejected(harness):
    ack = harness.offer("version: 4\n", 4, sha256="0" * 64)
    assert ack.result == pb.ConfigAck.REJECTED and "does not match" in ack.error
    ack = harness.offer("version: 4\n", 4, sensor_id="cam9")
    assert ack.result == pb.ConfigAck.REJECTED and "cam9" in ack.error
    assert harness.on_disk() == RUNNING


def test_garbage_from_the_fleet_is_counted_not_fatal(harness):
    assert harness.receive(HELLO) is not None
    harness.router.send_multipart([harness.routing, OFFER, b"\xff\xff\xff"])
    harness.router.send_multipart([harness.routing, b"what"])
    ack = harness.offer("version: 4\n", 4)  # still serving
    assert ack.result == pb.ConfigAck.APPLIED and harness.agent.malformed == 2


def test_a_config_that_fails_to_start_is_rolled_back(harness):
    harness.fail_with = "models.pose.cpu /missing.tflite: no such file"
    ack = harness.offer("version: 4\nmodels: {pose: {cpu: /missing.tflite}}\n", 4)
    assert ack.result == pb.ConfigAck.ROLLED_BACK
    assert "version 4 failed to start: models.pose.cpu /missing.tflite" in ack.error
    assert "rolled back to version 3" in ack.error and ack.running_version == 3
    assert harness.on_disk() == RUNNING and harness.agent.running["version"] == 3
    assert [v for v, _ in harness.applied] == [4, 3]


def test_a_restart_that_sends_no_frame_within_the_bound_is_rolled_back(tmp_path):
    h = Harness(str(tmp_path), health_timeout_s=0.5, frames=False)
    try:
        ack = h.offer("version: 4\ncrop: {max_persons: 2}\n", 4)
        assert ack.result == pb.ConfigAck.ROLLED_BACK and "sent no frame within 0.5 s" in ack.error
        assert h.on_disk() == RUNNING and [v for v, _ in h.applied] == [4, 3]
        h.frames = True  # a restart that sends frames is acked APPLIED
        ack = h.offer("version: 5\ncrop: {max_persons: 2}\n", 5)
        assert ack.result == pb.ConfigAck.APPLIED and ack.version == 5 and h.on_disk().startswith("version: 5")
    finally:
        h.close()


def test_the_agent_talks_only_to_the_fleets_key(tmp_path):
    h = Harness(str(tmp_path), server_name="impostor")
    try:
        assert h.receive(HELLO, timeout=1.5) is None  # the CURVE handshake fails: no hello, no offers
    finally:
        h.close()


VALID = yaml.safe_dump({"version": 4, "sensor": {"id": "cam1"}, "detector": {"period_s": 0.5},
                        "feedback": {"alpha": 0.1, "beta": 0.8}, "camera": {"fps": 15}})


@st.composite
def mutated(draw):
    """A valid offer with a few characters replaced, inserted or deleted (YAML-significant ones favoured)."""
    text = list(VALID)
    alphabet = st.sampled_from(list(":{}[]-#&*!|>'\"%@`,\n 0123456789.eE+-abcxyz\t\\"))
    for _ in range(draw(st.integers(1, 6))):
        where = draw(st.integers(0, len(text)))
        action = draw(st.sampled_from(["replace", "insert", "delete"]))
        if action == "insert" or where == len(text):
            text.insert(where, draw(alphabet))
        elif action == "replace":
            text[where] = draw(alphabet)
        else:
            del text[where]
    return "".join(text)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=mutated())
def test_fuzzed_offers_are_accepted_or_rejected_with_a_message(harness, text):
    version = harness.agent.running["version"] + 1
    ack = harness.offer(text.replace("version: 4", "version: %d" % version), version)
    assert ack is not None, "no ack for %r" % text
    assert ack.result in (pb.ConfigAck.APPLIED, pb.ConfigAck.REJECTED)
    if ack.result == pb.ConfigAck.REJECTED:
        assert ack.error.strip()
        assert parse_sensor_config(harness.on_disk())["version"] == harness.agent.running["version"]
    else:
        assert harness.agent.running["version"] == version
