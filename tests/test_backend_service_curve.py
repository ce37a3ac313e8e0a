"""Keys bound to roles and ids against the real service: `edgepose backend run` as a subprocess with CURVE on and
its per-role allow-list on disk (sensors/cam1, sensors/cam2, consumers/viewer), clients on real sockets. Two
sensors send a 2-view scene, cam1's key also sends cam2's frames (refused, counted per key) and the viewer's
key tries to send cam1's (refused at the handshake); cam1 reads its own feedback, cam2 asks for cam1's too
(refused) and reads its own; the viewer reads the skeletons and every sensor's feedback, cam1's key no
skeletons; then `edgepose keys revoke sensors cam2` cuts cam2's open connections while the backend runs.
What the backend took is read from its receipts (on the skeletons socket, as the fleet reads them) and from
its own counters in its log."""
import re
import time

import numpy as np
import pytest
import zmq
from edgepose.backend.synthetic import frame_set, walking_persons
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import keys, security, topics, wire
from helpers_backend_process import BackendProcess
from helpers_fleet import Site, cli

FPS = 15.0
WAIT_S = 30.0


class Clients:
    """The test's sockets, each under one party's key, and what each has received."""

    def __init__(self, site, backend):
        self.site, self.backend = site, backend
        self.context = zmq.Context()
        self.got = {}
        self.subs = {}
        self.push = {name: self.socket(zmq.PUSH, name, "frames") for name in ("cam1", "cam2", "viewer")}
        self.subscribe("cam1_feedback", "cam1", "feedback", [topics.feedback_topic("cam1")])
        self.subscribe("cam2_feedback", "cam2", "feedback",
                       [topics.feedback_topic("cam1"), topics.feedback_topic("cam2")])
        self.subscribe("viewer_feedback", "viewer", "feedback", [b""])
        self.subscribe("viewer_skeletons", "viewer", "skeletons", [topics.SKELETONS_TOPIC, topics.RECEIPTS_TOPIC])
        self.subscribe("cam1_skeletons", "cam1", "skeletons", [b""])
        self.sent = {"cam1": 0, "cam2": 0, "spoofed": 0, "viewer": 0}
        self.receipts = {}
        self.truth = walking_persons(2, 3000, fps=FPS, speed_mps=0.5)
        self.rng = np.random.RandomState(0)
        self.k = 0

    def socket(self, kind, name, endpoint):
        sock = self.context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        security.secure_client(sock, self.site.security(name), keys.load_public_key(self.site.public("backend")))
        sock.connect(self.backend.endpoint(endpoint))
        return sock

    def subscribe(self, label, name, endpoint, topic_list):
        sock = self.socket(zmq.SUB, name, endpoint)
        for topic in topic_list:
            sock.setsockopt(zmq.SUBSCRIBE, topic)
        self.subs[label] = sock
        self.got[label] = []

    def round(self, senders=("cam1", "cam2"), spoof=True, inject=True):
        """One frame set: each sensor in `senders` sends its frame by its own key; with `spoof` cam1's key sends
        cam2's too, with `inject` the viewer's key cam1's. Then receive for one frame interval."""
        now = time.time_ns()
        truth = self.truth[self.k % len(self.truth)]
        frames = frame_set(self.backend.rig, truth, now, self.k, noise_px=0.5, rng=self.rng) if senders else {}
        self.k += 1
        for name in senders:
            self.send(name, frames[name], name)
        if spoof and frames:
            self.send("cam1", frames["cam2"], "spoofed")
        if inject and frames:
            self.send("viewer", frames["cam1"], "viewer")
        deadline = time.monotonic() + 1.0 / FPS
        while time.monotonic() < deadline:
            self.receive(max(1, int((deadline - time.monotonic()) * 1000)))

    def send(self, name, frame, counter):
        try:
            self.push[name].send(wire.encode_frame2d(frame), zmq.NOBLOCK)
            self.sent[counter] += 1
        except zmq.Again:  # a key refused at the handshake has no connection to queue on
            pass

    def receive(self, timeout_ms):
        poller = zmq.Poller()
        for sock in self.subs.values():
            poller.register(sock, zmq.POLLIN)
        for sock, _ in poller.poll(timeout_ms):
            label = next(label for label, s in self.subs.items() if s is sock)
            topic, payload = sock.recv_multipart()
            if topic == topics.RECEIPTS_TOPIC:
                message = pb.parse(pb.BackendReceipts, payload)
                self.receipts = {r.sensor_id: r.frames for r in message.sensors}
            else:
                self.got[label].append((topic, payload))

    def until(self, predicate, what, **round_options):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if predicate():
                return
            assert self.backend.process.poll() is None, "".join(self.backend.log[-30:])
            self.round(**round_options)
        raise AssertionError("never: %s; sent %s receipts %s got %s\n%s" % (
            what, self.sent, self.receipts, {k: len(v) for k, v in self.got.items()}, "".join(self.backend.log[-30:])))

    def close(self):
        self.context.destroy(linger=0)


@pytest.fixture
def deployment(tmp_path):
    site = Site(str(tmp_path))
    site.copy_public(site.public("cam2"), site.backend_allowed("sensors"))
    backend = BackendProcess(site, cameras=2, reload_s=0.2)
    clients = Clients(site, backend)
    yield site, backend, clients
    clients.close()
    print(backend.stop()[-5000:])


def topics_of(received):
    return {topic for topic, _ in received}


@pytest.mark.timeout(600)  # the backend's first start on a machine compiles its kernels (minutes under load)
def test_the_real_backend_binds_each_key_to_its_role_and_id_and_cuts_a_revoked_one(deployment):
    site, backend, clients = deployment
    quiet = {"senders": ()}  # rounds that only receive: the receipts (each second) catch up with what was sent

    def taken(*names):  # the backend took exactly what each sensor's own key sent
        return all(clients.receipts.get(name) == clients.sent[name] for name in names)

    clients.until(lambda: clients.sent["spoofed"] >= 30 and len(clients.got["viewer_skeletons"]) >= 10
                  and len(clients.got["cam1_feedback"]) >= 10
                  and topics_of(clients.got["cam2_feedback"]) == {topics.feedback_topic("cam2")},
                  "both sensors' frames fused, feedback and skeletons flowing")
    clients.until(lambda: taken("cam1", "cam2"), "every frame of the sensors' own keys taken, no other", **quiet)
    # Injection under another sensor's id: refused, every one counted for the key that tried it.
    backend.wait_log(r"frames under another sensor's id \{'cam1': \{'cam2': %d\}\}, " % clients.sent["spoofed"])
    # A consumer's key cannot send frames (the frames socket admits sensors only) nor a sensor's read the skeletons
    # (consumers only): both refused at the handshake; cam2's subscription to cam1's feedback refused.
    backend.wait_log(r"refused: handshakes 2, .* subscriptions 1;")
    refused_keys = set(re.findall(r"refused a client whose key is not in the allow-list.* client_key=([^;\s]+)",
                                  "".join(backend.log)))
    assert refused_keys and refused_keys <= {keys.load_public_key(site.public(name)).decode("ascii")
                                             for name in ("viewer", "cam1")}
    # Feedback: a sensor reads its own topic only; the consumer reads every sensor's and the skeletons.
    assert topics_of(clients.got["cam1_feedback"]) == {topics.feedback_topic("cam1")}
    assert topics_of(clients.got["cam2_feedback"]) == {topics.feedback_topic("cam2")}
    assert topics_of(clients.got["viewer_feedback"]) == {topics.feedback_topic("cam1"), topics.feedback_topic("cam2")}
    assert clients.got["cam1_skeletons"] == []
    persons = [len(wire.decode_skeletons3d(p).ids) for t, p in clients.got["viewer_skeletons"]]
    assert max(persons) == 2, persons

    # Revoked at run time: its connections are closed, its frames no longer taken, its feedback ends.
    since = len(backend.log)
    code, _, err = cli("keys", "revoke", "sensors", "cam2", "--dir", site.backend_allowed())
    assert code == 0, err
    backend.wait_log(r"sensors key cam2 was removed from the allow-list: closed its connection", since=since,
                     tend=lambda: clients.round(spoof=False, inject=False))
    pid = backend.process.pid
    clients.until(lambda: taken("cam1"), "cam1's frames taken after the revocation", **quiet)
    cut_at, sent_at = clients.receipts.get("cam2"), clients.sent["cam2"]
    feedback_at = len(clients.got["cam2_feedback"])
    for _ in range(20):  # cam2 goes on sending: its socket soon has no connection to queue on (sends refused)
        clients.round(spoof=False, inject=False)
    clients.until(lambda: taken("cam1"), "cam1's frames taken", **quiet)
    assert clients.receipts.get("cam2") == cut_at and clients.sent["cam2"] < sent_at + 20
    assert len(clients.got["cam2_feedback"]) == feedback_at
    assert len(clients.got["cam1_feedback"]) > 0 and backend.process.pid == pid and backend.process.poll() is None
    log = backend.stop()
    closed = [int(n) for n in re.findall(r"revoked connections closed (\d+)", log)]
    assert closed[-1] >= 1, log[-3000:]
