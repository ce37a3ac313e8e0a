"""CURVE and the allow-lists on real sockets: a client without an allowed key cannot push config, cannot
inject Frame2D, cannot subscribe to feedback, cannot pose as a sensor; refusals are logged once per
interval; plain mode must be explicit and warns."""
import logging
import os
import re
import time

import numpy as np
import pytest
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.backend.receiver import Receiver
from edgepose.proto import keys, security, topics, wire
from edgepose.proto.config import ConfigError, parse_backend_config, parse_sensor_config
from helpers_fleet import Fleet, Site, cli, free_port, start_logged

REFUSED = "refused a client whose key is not in the allow-list"


def frame(sensor_id, seq):
    return wire.encode_frame2d(wire.Frame2D(sensor_id, seq, time.time_ns(), time.time_ns(), 640, 480, 1, 0, {},
                                            None, wire.Persons2D.empty()))


class TestBackendSockets:
    """The backend's sockets as BackendService builds them: Receiver (PULL) and a PUB, CURVE servers under
    one authenticator whose allow-list holds cam1 only."""

    @pytest.fixture
    def backend(self, tmp_path):
        site = Site(str(tmp_path))
        context = zmq.Context()
        sec = site.security("backend")
        auth = start_authenticator(context, sec, site.backend_allowed(), "backend", log_interval_s=0.6)
        receiver = Receiver("tcp://127.0.0.1:*", context=context, socket_security=sec, auth=auth)
        pub = context.socket(zmq.PUB)
        pub.setsockopt(zmq.LINGER, 0)
        security.secure_server(pub, sec, "feedback")
        pub_port = pub.bind_to_random_port("tcp://127.0.0.1")
        yield site, receiver, pub, pub_port, auth
        receiver.close()
        pub.close(0)
        auth.stop()
        context.term()

    @staticmethod
    def client(site, context, kind, name, endpoint):
        sock = context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        security.secure_client(sock, site.security(name), keys.load_public_key(site.public("backend")))
        if kind == zmq.SUB:
            sock.setsockopt(zmq.SUBSCRIBE, topics.feedback_topic("cam1"))
        sock.connect(endpoint)
        return sock

    def test_only_allowed_sensors_push_frames_and_get_feedback(self, backend, caplog):
        site, receiver, pub, pub_port, auth = backend
        context = zmq.Context()
        try:
            caplog.set_level(logging.WARNING, logger="edgepose.auth.authenticator")
            cam1 = (self.client(site, context, zmq.PUSH, "cam1", receiver.endpoint),
                    self.client(site, context, zmq.SUB, "cam1", "tcp://127.0.0.1:%d" % pub_port))
            got = {"cam1": [], "intruder": []}
            received = []
            started = time.monotonic()
            deadline = started + 3.0
            seq = 0
            while time.monotonic() < deadline:
                seq += 1
                if seq % 10 == 1:  # the intruder tries again and again with fresh sockets
                    intruder = (self.client(site, context, zmq.PUSH, "intruder", receiver.endpoint),
                                self.client(site, context, zmq.SUB, "intruder", "tcp://127.0.0.1:%d" % pub_port))
                for name, (push, _) in (("cam1", cam1), ("intruder", intruder)):
                    try:
                        push.send(frame(name, seq), zmq.NOBLOCK)
                    except zmq.Again:
                        pass
                received += receiver.receive(20)
                persons = wire.Persons2D.empty()
                pub.send_multipart([topics.feedback_topic("cam1"),
                                    wire.encode_feedback2d(wire.Feedback2D("cam1", 1, 1, 0, persons))])
                for name, (_, sub) in (("cam1", cam1), ("intruder", intruder)):
                    while sub.poll(0):
                        got[name].append(sub.recv_multipart())
            senders = {f.sensor_id for f in received}
            assert senders == {"cam1"} and receiver.malformed == 0  # the intruder's frames never arrived
            assert got["cam1"] and not got["intruder"]  # nor did feedback reach it
            refusals = [r.getMessage() for r in caplog.records if REFUSED in r.getMessage()]
            span_s = time.monotonic() - started   # the refusals came within it, however slow the machine
            # Many refused handshakes; the log gets one line per 0.6 s interval.
            assert auth.denied > len(refusals) >= 2
            assert len(refusals) <= span_s / 0.6 + 1
            assert any("more refused since the last report" in text for text in refusals[1:])
        finally:
            context.destroy(linger=0)


def test_fleet_refuses_operators_and_sensors_without_allowed_keys(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    started = time.monotonic()
    try:
        config = tmp_path / "push.yaml"
        config.write_text("detector: {period_s: 2.0}\n")
        code, _, err = fleet.command("push", "--sensor", "cam1", str(config), "--key", site.secret("intruder"),
                                     "--timeout", "1")
        assert code == 2 and "no answer from the fleet" in err
        code, _, err = fleet.command("push", "--sensor", "cam1", str(config), "--plain", "--timeout", "1")
        assert code == 2 and "no answer from the fleet" in err
        for _ in range(3):  # repeated attempts: still one log line per interval
            assert fleet.command("status", "--key", site.secret("intruder"), "--timeout", "0.5")[0] == 2
        # A sensor key that is not in the allow-list, and an allowed key claiming another sensor's id.
        context = zmq.Context()
        from edgepose.device.config_agent import ConfigAgent

        agents = []
        for name, claimed in (("intruder", "intruder"), ("cam1", "cam2")):
            text = "version: 1\nsensor: {id: %s}\n" % claimed
            agents.append(ConfigAgent(fleet.endpoint, str(tmp_path / (claimed + ".yaml")), parse_sensor_config(text),
                                      text, lambda c, k: None, site.security(name),
                                      keys.load_public_key(site.public("fleet")), status_interval_s=0.1,
                                      context=context))
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            for agent in agents:
                agent.poll()
            time.sleep(0.05)
        assert fleet.status() == {}  # nobody got in: no sensor in the table, the push never happened
        for agent in agents:
            agent.close()
        context.destroy(linger=0)
        log = fleet.wait_log("said it is sensor 'cam2': refused")
        span_s = time.monotonic() - started   # the attempts came within it, however slow the machine
        assert log.count(REFUSED) >= 1
        assert log.count(REFUSED) <= span_s / 5.0 + 1  # many attempts, at most one line per 5 s interval
    finally:
        fleet.stop()


def test_plain_mode_is_explicit_and_warns_at_start(tmp_path, caplog):
    with pytest.raises(keys.KeyFileError, match="cannot read secret key /var/lib/edgepose/keys/cam1.key_secret"):
        security.sensor_security(parse_sensor_config("sensor: {id: cam1}\n"))  # the default is curve
    caplog.set_level(logging.WARNING, logger="edgepose.proto.security")
    plain = security.sensor_security(parse_sensor_config("security: {mode: plain}\n"))
    assert not plain.curve and "NOT encrypted" in caplog.text
    backend = parse_backend_config("security: {mode: plain}\n")
    assert start_authenticator(zmq.Context.instance(), security.backend_security(backend), None, "b") is None
    with pytest.raises(ConfigError, match=r"security\.mode: expected one of curve, plain, got \"none\""):
        parse_sensor_config("security: {mode: none}\n")


def test_readable_secret_key_is_refused(tmp_path):
    _, secret = keys.generate_keypair("cam1", str(tmp_path))
    os.chmod(secret, 0o644)
    with pytest.raises(keys.KeyFileError, match="chmod 600"):
        security.load_security("curve", secret, "sensor cam1")
    code, _, err = cli("fleet", "serve", "--state", str(tmp_path), "--key", secret)
    assert code == 2 and "chmod 600" in err


def test_backend_run_refuses_and_logs_an_intruder(tmp_path):
    from edgepose.proto.calibration import save_calibration
    from helpers_geom import ring_rig

    site = Site(str(tmp_path))
    save_calibration(str(tmp_path / "rig.yaml"), ring_rig(2, np.random.RandomState(0)))
    ports = [free_port() for _ in range(3)]
    (tmp_path / "backend.yaml").write_text(
        "calibration: %s\nendpoints: {frames: 'tcp://127.0.0.1:%d', feedback: 'tcp://127.0.0.1:%d', "
        "skeletons: 'tcp://127.0.0.1:%d'}\nlogging: {interval_s: 1.0}\nsecurity: {secret_key: %s, "
        "allowed_keys_dir: %s}\n" % ((tmp_path / "rig.yaml",) + tuple(ports) + (
            os.path.join(site.keys, "backend.key_secret"), site.backend_allowed())))
    proc, started_log = start_logged(["backend", "run", "--config", tmp_path / "backend.yaml"], "frames on")
    context = zmq.Context()
    started = time.monotonic()
    try:
        deadline = started + 2.5
        seq = 0
        while time.monotonic() < deadline:  # fresh sockets: a refused client need not retry by itself
            push = TestBackendSockets.client(site, context, zmq.PUSH, "intruder", "tcp://127.0.0.1:%d" % ports[0])
            plain = context.socket(zmq.PUSH)  # no CURVE at all
            plain.setsockopt(zmq.LINGER, 0)
            plain.connect("tcp://127.0.0.1:%d" % ports[0])
            for _ in range(4):
                seq += 1
                for sock in (push, plain):
                    try:
                        sock.send(frame("cam1", seq), zmq.NOBLOCK)
                    except zmq.Again:
                        pass
                time.sleep(0.05)
    finally:
        context.destroy(linger=0)
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    span_s = time.monotonic() - started   # the refusals came within it, however slow the machine
    err = "".join(started_log) + err
    assert REFUSED in err and "backend: 1 allowed sensors key(s)" in err
    rates = re.findall(r"sensor cam1: ([0-9.]+) msg/s", err)
    assert rates and all(float(rate) == 0 for rate in rates), err  # nothing of the intruder's got through
    assert "malformed 0" in err and "stopped after 0 frame sets" in err
    # Dozens of refusals of each kind, one log line per second and kind.
    assert 2 <= err.count(REFUSED) <= span_s / 1.0 + 1 and "client_key=" in err
    assert 2 <= err.count("refused a client that failed the CURVE handshake") <= span_s / 1.0 + 1
