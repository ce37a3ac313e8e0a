"""Keys bound to roles and ids, on real CURVE sockets on loopback built as BackendService builds them (Receiver
with the authenticator, guarded XPUBs): a sensor's key sends frames as its own id only, reads its own feedback
only and no skeletons; a consumer's key reads but cannot send frames; a key removed from the allow-list is cut
off while the backend runs; the allow-list of before roles is refused with the migration command."""
import os
import shutil
import time

import pytest
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.auth.subscriptions import GuardedPublisher, consumers_only, feedback_policy
from edgepose.backend.receiver import Receiver, bind_socket
from edgepose.device.sender import FrameSender
from edgepose.proto import keys, security, topics, wire
from helpers_fleet import Site, cli

WAIT_S = 10.0


def frame(sensor_id, seq):
    return wire.encode_frame2d(wire.Frame2D(sensor_id, seq, time.time_ns(), time.time_ns(), 640, 480, 1, 0, {},
                                            None, wire.Persons2D.empty()))


class Backend:
    """The backend's three sockets under one authenticator over the site's role-laid-out allow-list."""

    def __init__(self, site):
        self.context = zmq.Context()
        sec = site.security("backend")
        self.auth = start_authenticator(self.context, sec, site.backend_allowed(), "backend", log_interval_s=1.0,
                                        reload_s=0.2)
        self.receiver = Receiver("tcp://127.0.0.1:*", context=self.context, socket_security=sec, auth=self.auth)
        self.feedback = GuardedPublisher(bind_socket(self.context, zmq.XPUB, "tcp://127.0.0.1:*", "feedback",
                                                     {zmq.XPUB_MANUAL: 1}, sec), self.auth, feedback_policy, "feedback")
        self.skeletons = GuardedPublisher(bind_socket(self.context, zmq.XPUB, "tcp://127.0.0.1:*", "skeletons",
                                                      {zmq.XPUB_MANUAL: 1}, sec), self.auth, consumers_only,
                                          "skeletons")
        self.frames = []

    @staticmethod
    def endpoint(pub):
        return pub.socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def step(self, sensors=("cam1", "cam2")):
        """One round of the service loop: subscriptions, frames in, feedback per sensor and skeletons out."""
        self.feedback.drain()
        self.skeletons.drain()
        self.frames += self.receiver.receive(10)
        for sid in sensors:
            feedback = wire.Feedback2D(sid, 1, 1, 0, wire.Persons2D.empty())
            self.feedback.send_multipart([topics.feedback_topic(sid), wire.encode_feedback2d(feedback)])
        self.skeletons.send_multipart([topics.SKELETONS_TOPIC, b"sets"])

    def close(self):
        self.auth.stop()
        self.receiver.close()
        self.feedback.close()
        self.skeletons.close()
        self.context.term()


@pytest.fixture
def site(tmp_path):
    site = Site(str(tmp_path))
    site.copy_public(site.public("cam2"), site.backend_allowed("sensors"))
    return site


@pytest.fixture
def backend(site):
    backend = Backend(site)
    yield backend
    backend.close()


def client(site, context, kind, name, endpoint, subscribe=()):
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    security.secure_client(sock, site.security(name), keys.load_public_key(site.public("backend")))
    for topic in subscribe:
        sock.setsockopt(zmq.SUBSCRIBE, topic)
    sock.connect(endpoint)
    return sock


def drain(sock):
    got = []
    while sock.poll(0):
        got.append(sock.recv_multipart()[0])
    return got


def test_a_sensor_key_sends_frames_under_its_own_id_only(site, backend):
    context = zmq.Context()
    try:
        cam1 = client(site, context, zmq.PUSH, "cam1", backend.receiver.endpoint)
        viewer = client(site, context, zmq.PUSH, "viewer", backend.receiver.endpoint)
        deadline = time.monotonic() + WAIT_S
        seq = 0
        while time.monotonic() < deadline and not (backend.receiver.spoofed.get("cam1", {}).get("cam2", 0) >= 5
                                                   and len(backend.frames) >= 5 and backend.auth.denied >= 1):
            seq += 1
            for sock, claimed in ((cam1, "cam1"), (cam1, "cam2"), (viewer, "cam2")):
                try:
                    sock.send(frame(claimed, seq), zmq.NOBLOCK)
                except zmq.Again:
                    pass
            backend.step()
        assert {f.sensor_id for f in backend.frames} == {"cam1"} and len(backend.frames) >= 5
        assert backend.receiver.spoofed["cam1"]["cam2"] >= 5 and list(backend.receiver.spoofed) == ["cam1"]
        assert backend.auth.denied >= 1  # the viewer's key is no sensor's: refused at the frames socket
    finally:
        context.destroy(linger=0)


def test_a_sensor_reads_its_own_feedback_only_and_a_consumer_reads_all(site, backend):
    context = zmq.Context()
    try:
        feedback = backend.endpoint(backend.feedback)
        # cam2 asks for cam1's topic and for everything; the viewer for everything.
        cam1 = client(site, context, zmq.SUB, "cam1", feedback, [topics.feedback_topic("cam1")])
        cam2 = client(site, context, zmq.SUB, "cam2", feedback, [topics.feedback_topic("cam1"), b"", b"fb/"])
        viewer = client(site, context, zmq.SUB, "viewer", feedback, [b""])
        cam1_skeletons = client(site, context, zmq.SUB, "cam1", backend.endpoint(backend.skeletons), [b""])
        viewer_skeletons = client(site, context, zmq.SUB, "viewer", backend.endpoint(backend.skeletons), [b""])
        got = {name: [] for name in ("cam1", "cam2", "viewer", "cam1_skeletons", "viewer_skeletons")}
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not (len(got["cam1"]) >= 5 and len(set(got["viewer"])) == 2
                                                   and len(got["viewer_skeletons"]) >= 5):
            backend.step()
            for name, sock in (("cam1", cam1), ("cam2", cam2), ("viewer", viewer), ("cam1_skeletons", cam1_skeletons),
                               ("viewer_skeletons", viewer_skeletons)):
                got[name] += drain(sock)
            time.sleep(0.01)
        assert set(got["cam1"]) == {topics.feedback_topic("cam1")} and len(got["cam1"]) >= 5
        assert set(got["viewer"]) == {topics.feedback_topic("cam1"), topics.feedback_topic("cam2")}
        assert got["cam2"] == []  # its own topic never asked for; the others refused
        assert backend.feedback.refused == 3  # cam2's three
        assert got["viewer_skeletons"] and got["cam1_skeletons"] == []
    finally:
        context.destroy(linger=0)


def test_a_removed_key_is_cut_off_without_restart_and_a_restored_one_comes_back(site, backend):
    context = zmq.Context()
    sender = FrameSender(backend.receiver.endpoint, context=context, socket_security=site.security("cam1"),
                         server_key=keys.load_public_key(site.public("backend")))
    seq = [0]

    def pump(until):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not until():
            seq[0] += 1
            sender.send(frame("cam1", seq[0]))
            backend.step()
            time.sleep(0.01)
        return until()

    try:
        assert pump(lambda: len(backend.frames) >= 5)
        allowed = os.path.join(site.backend_allowed("sensors"), "cam1.key")
        kept = allowed + ".revoked"
        os.rename(allowed, kept)  # `edgepose keys revoke sensors cam1` does the same
        assert pump(lambda: backend.auth.revoked >= 1)  # its open connection was closed
        assert pump(lambda: sender.link.refusals >= 1)  # and its reconnect refused
        accepted = len(backend.frames)
        for _ in range(50):
            pump(lambda: True)
        assert len(backend.frames) == accepted  # not one frame taken after the cut
        os.rename(kept, allowed)
        assert pump(lambda: len(backend.frames) > accepted)  # the sensor's socket heals once it is let in again
    finally:
        sender.close()
        context.destroy(linger=0)


def test_the_single_allow_list_of_before_is_refused_with_the_migration(site, tmp_path):
    old = tmp_path / "old-allowed"
    old.mkdir()
    for name in ("cam1", "viewer"):
        shutil.copy(site.public(name), str(old))
    with pytest.raises(keys.KeyFileError, match="edgepose keys migrate %s" % old):
        start_authenticator(zmq.Context.instance(), site.security("backend"), str(old), "backend")
    code, out, err = cli("keys", "migrate", old, "--consumer", "viewer")
    assert code == 0, err
    assert sorted(os.listdir(str(old / "sensors"))) == ["cam1.key"]
    assert sorted(os.listdir(str(old / "consumers"))) == ["viewer.key"]
    context = zmq.Context()
    auth = start_authenticator(context, site.security("backend"), str(old), "backend")
    try:
        public = keys.load_public_key(site.public("viewer")).decode("ascii")
        assert auth.allowed("consumers") == {public: "viewer"} and len(auth.allowed("sensors")) == 1
    finally:
        auth.stop()
        context.term()


def test_keys_allow_and_revoke_write_the_role_binding(site, tmp_path):
    allowed = tmp_path / "allowed"
    code, _, err = cli("keys", "allow", "sensors", "cam7", site.public("cam1"), "--dir", allowed)
    assert code == 0, err
    assert keys.load_public_key(str(allowed / "sensors" / "cam7.key")) == keys.load_public_key(site.public("cam1"))
    assert os.path.isdir(str(allowed / "consumers"))
    code, _, err = cli("keys", "allow", "sensors", "cam8", site.public("cam1"), "--dir", allowed)
    assert code == 2 and "already filed as sensors/cam7" in err
    code, _, err = cli("keys", "allow", "viewers", "v", site.public("viewer"), "--dir", allowed)
    assert code == 2 and "sensors, consumers or admins" in err
    assert cli("keys", "revoke", "sensors", "cam7", "--dir", allowed)[0] == 0
    assert os.listdir(str(allowed / "sensors")) == []
    code, _, err = cli("keys", "revoke", "sensors", "cam7", "--dir", allowed)
    assert code == 2 and "no key" in err


def test_an_operator_key_removed_from_the_fleet_is_refused_without_restart(site):
    import threading

    from edgepose.fleet.requests import FleetError, request
    from edgepose.fleet.server import FleetServer

    fleet_sec = security.load_security(security.CURVE, os.path.join(site.state, "keys", "fleet.key_secret"), "fleet")
    server = FleetServer(site.state, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", fleet_sec, site.fleet_allowed(),
                         reload_s=0.2)  # ports chosen at bind: a port probed free before may be taken by then
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    operator = security.load_security(security.CURVE, os.path.join(site.state, "keys", "admin.key_secret"), "operator")
    fleet_key = keys.load_public_key(site.public("fleet"))
    try:
        assert request(server.admin_endpoint, {"cmd": "status"}, operator, fleet_key)["ok"]
        os.remove(os.path.join(site.fleet_allowed("admins"), "admin.key"))
        deadline = time.monotonic() + WAIT_S
        while server.auth.allowed("admins") and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(FleetError, match="no answer from the fleet"):
            request(server.admin_endpoint, {"cmd": "status"}, operator, fleet_key, timeout_s=1.0)
        assert server.auth.denied >= 1
    finally:
        server.stop.set()
        thread.join()
        server.close()


@pytest.mark.parametrize("taken", ["sensors", "operators"])
def test_a_fleet_whose_endpoint_is_taken_says_so_and_closes(site, taken):
    """A failed bind raises the error, and does not hang in the context's term() on the socket that failed
    (the fleet's ZAP handler is already running then). Run in a thread so that a hang fails the test."""
    import threading

    from edgepose.fleet.server import FleetServer

    holder = zmq.Context()
    busy = holder.socket(zmq.PULL)
    busy.setsockopt(zmq.LINGER, 0)
    busy.bind("tcp://127.0.0.1:*")
    endpoints = {"sensors": "tcp://127.0.0.1:*", "operators": "tcp://127.0.0.1:*"}
    endpoints[taken] = busy.getsockopt_string(zmq.LAST_ENDPOINT)
    fleet_sec = security.load_security(security.CURVE, os.path.join(site.state, "keys", "fleet.key_secret"), "fleet")
    raised = []

    def start():
        try:
            FleetServer(site.state, endpoints["sensors"], endpoints["operators"], fleet_sec, site.fleet_allowed())
        except ValueError as exc:
            raised.append(str(exc))

    thread = threading.Thread(target=start, daemon=True)
    thread.start()
    thread.join(WAIT_S * 3)
    busy.close(0)
    holder.term()
    assert not thread.is_alive(), "FleetServer hung closing after a failed bind"
    assert raised and "%r: cannot bind" % endpoints[taken] in raised[0] and "pick a free address" in raised[0]


def test_the_fleets_key_folders_of_before_are_refused_and_migrated_to_the_role_layout(site):
    from helpers_fleet import Fleet, free_port

    old_admins = os.path.join(site.state, "admins")
    os.mkdir(old_admins)  # the layout of before: STATE/allowed/ID.key (sensors), STATE/admins/NAME.key
    os.rename(os.path.join(site.fleet_allowed("admins"), "admin.key"), os.path.join(old_admins, "admin.key"))
    os.rename(os.path.join(site.fleet_allowed("sensors"), "cam1.key"), os.path.join(site.fleet_allowed(), "cam1.key"))
    for role in ("admins", "sensors"):
        os.rmdir(site.fleet_allowed(role))
    code, _, err = cli("fleet", "serve", "--state", site.state, "--backend", "none", "--endpoint",
                       "tcp://127.0.0.1:%d" % free_port(), "--admin-endpoint", "tcp://127.0.0.1:%d" % free_port())
    assert code == 2 and "edgepose keys migrate %s --admins %s" % (site.fleet_allowed(), old_admins) in err, err
    code, out, err = cli("keys", "migrate", site.fleet_allowed(), "--admins", old_admins)
    assert code == 0, err
    assert "sensors: cam1" in out and "admins: admin" in out
    assert sorted(os.listdir(site.fleet_allowed())) == ["admins", "sensors"] and not os.path.exists(old_admins)
    fleet = Fleet(site)
    try:
        assert fleet.status() == {}  # the operator's key, now in allowed/admins/, is let in
        assert any("fleet: 1 allowed sensors key(s) in %s" % site.fleet_allowed("sensors") in line for line in fleet.log)
    finally:
        fleet.stop()


def test_asking_the_peer_of_a_descriptor_that_is_no_longer_a_socket_leaks_nothing(tmp_path):
    """Revocation looks up a connection by the descriptor its messages came from; by then that number may
    belong to a file: the answer is None, and the duplicate asked is closed again."""
    from edgepose.auth.authenticator import _peer

    with open(tmp_path / "not-a-socket", "wb") as handle:
        before = len(os.listdir("/proc/self/fd"))
        assert all(_peer(handle.fileno()) is None for _ in range(20))
        assert len(os.listdir("/proc/self/fd")) == before
