"""Prove before promote, with the real config agent, real files and a real fleet-side ROUTER: a change of
what the process opens once is acked, goes on trial and becomes last-known-good only when the next start
runs it healthy for fleet.health_timeout_s; a start that sends nothing, a config that fails to start, or
MAX_TRIAL_BOOTS starts without proof put `.good` back, and the fleet hears ROLLED_BACK."""
import os
import time

import pytest
import zmq
from edgepose.device.config_agent import (
    ACK,
    HELLO,
    MAX_TRIAL_BOOTS,
    OFFER,
    ConfigAgent,
    begin_boot,
    read_trial,
    sha256_text,
    write_trial,
)
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import security
from edgepose.proto.config import parse_sensor_config

GOOD = "version: 1\nsensor: {id: cam1}\nsecurity: {mode: plain}\n"
NEW = "version: 2\nsensor: {id: cam1}\nsecurity: {mode: plain}\ncamera: {fps: 15}\n"
WAIT_S = 10.0


class Fleet:
    """A plain ROUTER standing in for the fleet: reads hellos and acks, sends offers."""

    def __init__(self):
        self.context = zmq.Context()
        self.router = self.context.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.endpoint = "tcp://127.0.0.1:%d" % self.router.bind_to_random_port("tcp://127.0.0.1")
        self.routing = None

    def next(self, agent, kind, frames=False):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if frames:
                agent.frame_sent()
            agent.poll()
            if self.router.poll(20):
                self.routing, got, payload = self.router.recv_multipart()
                if got == kind:
                    return {HELLO: pb.SensorHello, ACK: pb.ConfigAck}[kind].FromString(payload)
        return None

    def close(self):
        self.router.close(0)
        self.context.term()


@pytest.fixture
def fleet():
    fleet = Fleet()
    yield fleet
    fleet.close()


def start(fleet, path, health_timeout_s=0.5):
    """A sensor start as `edgepose device run` makes it: count the boot, load the file, start the agent."""
    restored = begin_boot(path)
    with open(path) as handle:
        text = handle.read()
    agent = ConfigAgent(fleet.endpoint, path, parse_sensor_config(text), text, lambda config, changed: None,
                        security.SocketSecurity(security.PLAIN), None, status_interval_s=0.1,
                        health_timeout_s=health_timeout_s)
    return agent, restored


def read(path):
    with open(path) as handle:
        return handle.read()


def push_restart_class_change(fleet, tmp_path):
    path = str(tmp_path / "sensor.yaml")
    with open(path, "w") as handle:
        handle.write(GOOD)
    agent, _ = start(fleet, path)
    try:
        assert fleet.next(agent, HELLO) is not None
        fleet.router.send_multipart([fleet.routing, OFFER, pb.ConfigOffer(
            sensor_id="cam1", version=2, yaml=NEW, sha256=sha256_text(NEW)).SerializeToString()])
        ack = fleet.next(agent, ACK, frames=True)
        assert ack.version == 2 and ack.result == pb.ConfigAck.APPLIED and agent.exit_requested
    finally:
        agent.close()
    assert read(path) == NEW and read(path + ".good") == GOOD  # written, but not yet good
    assert read_trial(path)["version"] == 2
    return path


def test_a_restart_class_change_becomes_good_only_after_a_healthy_start(fleet, tmp_path):
    path = push_restart_class_change(fleet, tmp_path)
    agent, restored = start(fleet, path)
    try:
        assert not restored and read(path + ".good") == GOOD  # on trial at this start
        ack = fleet.next(agent, ACK, frames=True)
        assert ack.version == 2 and ack.result == pb.ConfigAck.APPLIED and not agent.exit_requested
    finally:
        agent.close()
    assert read(path + ".good") == NEW and read_trial(path) is None


def test_a_start_that_sends_nothing_rolls_back_and_the_next_start_reports_it(fleet, tmp_path):
    path = push_restart_class_change(fleet, tmp_path)
    agent, _ = start(fleet, path)
    try:
        deadline = time.monotonic() + WAIT_S
        while not agent.exit_requested and time.monotonic() < deadline:
            agent.poll()  # no frame is ever sent
            time.sleep(0.02)
        assert agent.exit_requested
    finally:
        agent.close()
    assert read(path) == GOOD and read_trial(path)["result"] == "ROLLED_BACK"
    agent, _ = start(fleet, path)
    try:
        ack = fleet.next(agent, ACK, frames=True)
        assert ack.version == 2 and ack.result == pb.ConfigAck.ROLLED_BACK and "no frame" in ack.error
        assert ack.running_version == 1
    finally:
        agent.close()
    assert read_trial(path) is None and read(path + ".good") == GOOD


def test_starts_that_never_reach_the_agent_use_up_the_trial(fleet, tmp_path):
    path = push_restart_class_change(fleet, tmp_path)
    for boot in range(MAX_TRIAL_BOOTS):  # each start dies before the agent could prove anything
        assert not begin_boot(path) and read_trial(path)["boots"] == boot + 1
    assert begin_boot(path)  # one start too many: .good is back
    assert read(path) == GOOD and read_trial(path)["result"] == "ROLLED_BACK"
    agent, restored = start(fleet, path)
    try:
        assert not restored
        ack = fleet.next(agent, ACK, frames=True)
        assert ack.result == pb.ConfigAck.ROLLED_BACK and "starts" in ack.error
    finally:
        agent.close()


def test_a_config_that_failed_to_start_is_reported_rolled_back(fleet, tmp_path):
    path = push_restart_class_change(fleet, tmp_path)
    with open(path, "w") as handle:  # what `device run` does when the new config fails at start-up
        handle.write(GOOD)
    agent, _ = start(fleet, path)
    try:
        ack = fleet.next(agent, ACK, frames=True)
        assert ack.version == 2 and ack.result == pb.ConfigAck.ROLLED_BACK and "failed to start" in ack.error
    finally:
        agent.close()


def test_a_damaged_trial_record_means_no_trial(tmp_path):
    path = str(tmp_path / "sensor.yaml")
    with open(path + ".trial", "w") as handle:
        handle.write("{not json")
    assert read_trial(path) is None and not begin_boot(path)
    write_trial(path, {"version": 2, "sha256": "x", "boots": 0})
    assert read_trial(path)["boots"] == 0 and os.path.exists(path + ".trial")
