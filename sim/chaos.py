"""Fuzzing the real sockets: random and mutated messages into the backend's frame socket, a sensor's
feedback socket and the fleet's sensor and operator sockets, with the count each side kept.

Each `fuzz_*` function starts the real part (BackendService, FeedbackReceiver, FleetServer) on loopback,
sends `count` messages made by `Mutator` from valid ones (deterministic for a seed), then sends valid
messages and checks the part still answers; it returns the counters, so a caller (the tests, `edgepose
bench chaos`) can assert that nothing crashed and every message was counted.
"""
import json
import os
import random
import tempfile
import threading
import time
from typing import Callable, Dict, List

import numpy as np
import zmq
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import topics, wire

WAIT_S = 20.0  # how long a part may take to take a message or to answer before it counts as hung


class Mutator:
    """Messages made from `seeds` (valid encodings): random bytes, truncations, bit flips, insertions,
    splices and runs of 0xff (varints announcing huge lengths); a fixed `seed` gives the same sequence."""

    def __init__(self, seeds: List[bytes], seed: int):
        self.seeds = seeds
        self.rng = random.Random(seed)

    def __call__(self) -> bytes:
        rng = self.rng
        base = bytearray(rng.choice(self.seeds))
        kind = rng.randrange(6)
        if kind == 0:
            return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 600)))
        if kind == 1:
            return bytes(base[:rng.randrange(0, max(len(base), 1))])
        if kind == 2:
            for _ in range(rng.randrange(1, 9)):
                if base:
                    base[rng.randrange(len(base))] ^= 1 << rng.randrange(8)
            return bytes(base)
        if kind == 3:
            at = rng.randrange(len(base) + 1)
            return bytes(base[:at]) + bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 40))) + bytes(base[at:])
        if kind == 4:
            other = rng.choice(self.seeds)
            return bytes(base[:rng.randrange(len(base) + 1)]) + other[rng.randrange(len(other) + 1):]
        at = rng.randrange(len(base) + 1)
        return bytes(base[:at]) + b"\xff" * rng.randrange(1, 12) + bytes(base[at:])

    def parts(self) -> List[bytes]:
        """A multipart message: usually one part, sometimes none-like, two or three."""
        return [self() for _ in range(self.rng.choice((1, 1, 1, 2, 3)))]


def _wait(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("chaos: %s within %g s" % (what, WAIT_S))
        time.sleep(0.01)


def _socket(context: zmq.Context, kind: int, endpoint: str, **options: int) -> zmq.Socket:
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    for name, value in options.items():
        sock.setsockopt(getattr(zmq, name), value)
    sock.connect(endpoint)
    return sock


# --- the backend ------------------------------------------------------------------------------------------

def _backend_config(folder: str) -> Dict:
    from edgepose.backend.synthetic import ring_rig
    from edgepose.proto.calibration import save_calibration
    from edgepose.proto.config import parse_backend_config

    save_calibration(os.path.join(folder, "rig.yaml"), ring_rig(4))
    return parse_backend_config(
        "calibration: %s\nendpoints: {frames: 'tcp://127.0.0.1:*', feedback: 'tcp://127.0.0.1:*', "
        "skeletons: 'tcp://127.0.0.1:*'}\nsecurity: {mode: plain}\nlogging: {interval_s: 60}\n"
        % os.path.join(folder, "rig.yaml"), "chaos backend", folder)


def _valid_frame_sets(rig, seq0: int, count: int, rng: np.random.RandomState) -> List[Dict[str, wire.Frame2D]]:
    from edgepose.backend.synthetic import frame_set, walking_persons

    truth = walking_persons(1, count, fps=30.0, seed=seq0)
    now = time.time_ns()
    return [frame_set(rig, truth[k], now + int(k * 1e9 / 30), seq0 + k, rng=rng) for k in range(count)]


def fuzz_backend(count: int, seed: int = 0) -> Dict[str, int]:
    """`count` mutated Frame2D messages (some multipart) into a running BackendService; then valid frame sets,
    which must still come out as skeletons. Counters of the fuzz: sent, received, malformed, mistimed; then
    skeletons (published from the valid sets) and alive."""
    from edgepose.backend.service import BackendService

    with tempfile.TemporaryDirectory() as folder:
        service = BackendService(_backend_config(folder))
        thread = threading.Thread(target=service.run, kwargs={"poll_ms": 2}, daemon=True)
        thread.start()
        context = zmq.Context()
        push = _socket(context, zmq.PUSH, service.receiver.endpoint)
        sub = _socket(context, zmq.SUB, service.skeletons_pub.socket.getsockopt_string(zmq.LAST_ENDPOINT),
                      SUBSCRIBE=topics.SKELETONS_TOPIC)
        try:
            rng = np.random.RandomState(seed)
            seeds = [wire.encode_frame2d(f) for fs in _valid_frame_sets(service.cameras, 0, 4, rng) for f in fs.values()]
            mutate = Mutator(seeds, seed)
            for _ in range(count):
                push.send_multipart(mutate.parts())
            _wait(lambda: service.receiver.received >= count or not thread.is_alive(), "the backend took the fuzz")
            taken = {"received": service.receiver.received, "malformed": service.receiver.malformed,
                     "mistimed": sum(sum(c.values()) for c in service.receiver.out_of_window.values())}
            skeletons = 0
            deadline = time.monotonic() + WAIT_S
            seq = 1000
            while skeletons == 0 and thread.is_alive() and time.monotonic() < deadline:
                for frames in _valid_frame_sets(service.cameras, seq, 10, rng):
                    for f in frames.values():
                        push.send(wire.encode_frame2d(f._replace(capture_ns=time.time_ns())))
                    time.sleep(1 / 30)
                    while sub.poll(0):
                        sub.recv_multipart()
                        skeletons += 1
                seq += 10
            alive = thread.is_alive()
        finally:
            service.stop_event.set()
            thread.join()
            push.close(0)
            sub.close(0)
            context.term()
            service.close()
        return dict(taken, sent=count, skeletons=skeletons, alive=int(alive))


# --- a sensor's feedback socket ---------------------------------------------------------------------------

def fuzz_feedback(count: int, seed: int = 0, sensor_id: str = "cam1") -> Dict[str, int]:
    """`count` mutated Feedback2D messages on the sensor's topic (some with extra parts or a longer topic)
    into a real FeedbackReceiver; then one valid one, which must be taken. Counters: sent, received,
    superseded, malformed."""
    from edgepose.device.feedback_receiver import FeedbackReceiver

    context = zmq.Context()
    pub = context.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.setsockopt(zmq.SNDHWM, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    receiver = FeedbackReceiver("tcp://127.0.0.1:%d" % port, sensor_id, rcvhwm=count + 100, context=context, keep=4)
    topic = topics.feedback_topic(sensor_id)
    try:
        valid = wire.encode_feedback2d(wire.Feedback2D(sensor_id, 1, 2, 3, wire.Persons2D.empty()))
        _wait(lambda: _probe(pub, receiver, topic, valid), "the feedback subscription")
        taken = receiver.received + receiver.superseded + receiver.malformed
        mutate = Mutator([valid, wire.encode_feedback2d(wire.Feedback2D("cam10", 5, 6, 7, wire.Persons2D.empty()))],
                         seed)
        for n in range(count):
            head = topic if mutate.rng.random() < 0.9 else topic + mutate()
            pub.send_multipart([head] + mutate.parts())
            if n % 50 == 49:
                receiver.poll()
        _wait(lambda: receiver.poll() is not None and receiver.received + receiver.superseded + receiver.malformed
              >= taken + count, "the sensor took the fuzz")
        counted = receiver.received + receiver.superseded + receiver.malformed - taken
        before = receiver.received
        _wait(lambda: _probe(pub, receiver, topic, valid) and receiver.received > before, "valid feedback after it")
        return {"sent": count, "counted": counted, "received": receiver.received, "superseded": receiver.superseded,
                "malformed": receiver.malformed}
    finally:
        receiver.close()
        pub.close(0)
        context.term()


def _probe(pub: zmq.Socket, receiver, topic: bytes, valid: bytes) -> bool:
    pub.send_multipart([topic, valid])
    time.sleep(0.01)
    receiver.poll()
    return receiver.received > 0


# --- the fleet --------------------------------------------------------------------------------------------

def fuzz_fleet(count: int, seed: int = 0) -> Dict[str, int]:
    """`count` mutated sensor messages (hello, status, ack, unknown kinds, wrong part counts) into the ROUTER of
    a real plain-mode FleetServer and `count` mutated operator requests into its REP (each must get an
    answer); then a valid status request. Counters: sent, handled, dropped, admin_sent, admin_answered."""
    from edgepose.fleet.server import FleetServer

    with tempfile.TemporaryDirectory() as folder:
        server = FleetServer(os.path.join(folder, "state"), "tcp://127.0.0.1:*")
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        context = zmq.Context()
        dealer = _socket(context, zmq.DEALER, server.endpoint, SNDHWM=0)
        admin = _socket(context, zmq.REQ, server.admin_endpoint)
        try:
            seeds = [pb.SensorHello(sensor_id="cam1", config_version=3).SerializeToString(),
                     pb.SensorStatus(sensor_id="cam1", fps=30.0, config_version=3).SerializeToString(),
                     pb.ConfigAck(sensor_id="cam1", version=4, result=pb.ConfigAck.APPLIED).SerializeToString()]
            mutate = Mutator(seeds, seed)
            kinds = [topics.FLEET_HELLO, topics.FLEET_STATUS, topics.FLEET_ACK]
            for _ in range(count):
                kind = mutate.rng.choice(kinds) if mutate.rng.random() < 0.9 else mutate()
                dealer.send_multipart([kind] + mutate.parts())
            requests = [b'{"cmd": "status"}', b'{"cmd": "push", "yaml_text": "detector: {period_s: 1}\\n", '
                        b'"sensor": "cam1"}', b'{"cmd": "rollback", "sensor": "cam1"}', b"[" * 20000]
            admin_mutate = Mutator(requests, seed + 1)
            answered = 0
            for _ in range(count):
                admin.send(admin_mutate())
                if not admin.poll(int(WAIT_S * 1000)):
                    raise AssertionError("chaos: the fleet did not answer an operator request within %g s" % WAIT_S)
                json.loads(admin.recv())
                answered += 1
            _wait(lambda: server.handled + server.dropped >= count or not thread.is_alive(), "the fleet took the fuzz")
            admin.send(b'{"cmd": "status"}')
            assert admin.poll(int(WAIT_S * 1000)) and json.loads(admin.recv())["ok"], "the fleet stopped answering"
            alive = thread.is_alive()
        finally:
            server.stop.set()
            thread.join()
            dealer.close(0)
            admin.close(0)
            context.term()
            server.close()
        files = len(os.listdir(os.path.join(folder, "state", "sensors"))) if os.path.isdir(
            os.path.join(folder, "state", "sensors")) else 0
        return {"sent": count, "handled": server.handled, "dropped": server.dropped, "admin_sent": count,
                "admin_answered": answered, "alive": int(alive), "state_files": files}


TARGETS = {"backend": fuzz_backend, "feedback": fuzz_feedback, "fleet": fuzz_fleet}


def chaos(minutes: float, per_round: int = 1000, seed: int = 0,
          targets: Dict[str, Callable[..., Dict[str, int]]] = TARGETS) -> Dict[str, Dict[str, int]]:
    """Rounds of every target with fresh seeds until `minutes` are up; the counters summed per target."""
    totals = {name: {} for name in targets}  # type: Dict[str, Dict[str, int]]
    deadline = time.monotonic() + minutes * 60
    round_seed = seed
    while True:
        for name, fuzz in targets.items():
            for key, value in fuzz(per_round, round_seed).items():
                totals[name][key] = totals[name].get(key, 0) + value
        totals.setdefault("rounds", {"count": 0})["count"] += 1
        round_seed += 1
        if time.monotonic() >= deadline:
            return totals
