"""The sensor's sockets on real ZeroMQ loopback sockets: a PUSH that never blocks and counts what it
drops, and a feedback SUB that keeps only the newest valid message of its own topic."""
import threading
import time

import numpy as np
import pytest
import zmq
from edgepose.device.feedback_receiver import FeedbackReceiver
from edgepose.device.sender import EndpointError, FrameSender
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import topics, wire


def returns(call, hang_guard_s=30.0):
    """call()'s result, asserting it returned at all: a blocking send or an unbounded LINGER never would (the
    guard only bounds a hang; nothing here measures speed)."""
    result = []
    worker = threading.Thread(target=lambda: result.append(call()), daemon=True)
    worker.start()
    worker.join(hang_guard_s)
    assert not worker.is_alive(), "blocked: %r never returned" % call
    return result[0]


@pytest.fixture
def context():
    ctx = ClosingContext()
    yield ctx
    ctx.close()


def test_sender_never_blocks_without_receiver_and_counts_drops(context):
    # Port 1: nothing listens there, and unlike a free ephemeral port, ZeroMQ's reconnect loop cannot end in a
    # TCP self-connection (source port == destination port) that would accept the frames.
    sender = FrameSender("tcp://127.0.0.1:1", sndhwm=4, linger_ms=100, context=context)
    results = returns(lambda: [sender.send(b"x" * 100) for _ in range(1000)])
    assert sender.sent + sender.dropped == 1000
    assert sender.sent == sum(results) == 0  # IMMEDIATE: nothing queues for an absent backend
    returns(sender.close)  # bounded LINGER (100 ms)


def test_sender_delivers_then_drops_beyond_hwm_when_receiver_stalls(context):
    pull = context.socket(zmq.PULL)
    pull.setsockopt(zmq.RCVHWM, 2)
    pull.setsockopt(zmq.RCVBUF, 4096)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    sender = FrameSender(f"tcp://127.0.0.1:{port}", sndhwm=2, linger_ms=0, context=context)
    deadline = time.monotonic() + 2.0
    while not sender.send(b"hello") and time.monotonic() < deadline:
        time.sleep(0.01)  # until the connection is up
    assert pull.poll(2000) and pull.recv() == b"hello"
    payload = b"p" * 20000  # a stalled reader: kernel buffers and both HWMs fill up
    dropped_before = sender.dropped
    outcomes = returns(lambda: [sender.send(payload) for _ in range(2000)])
    assert not all(outcomes) and sender.dropped - dropped_before == outcomes.count(False) > 0
    received = 0
    while pull.poll(300):
        pull.recv()
        received += 1
    assert received == outcomes.count(True)  # all it took was delivered, none silently lost
    pull.close(0)
    sender.close()


def test_sender_rejects_unbounded_settings(context):
    with pytest.raises(EndpointError, match="sndhwm"):
        FrameSender("tcp://127.0.0.1:1", sndhwm=0, context=context)
    with pytest.raises(EndpointError, match="linger_ms"):
        FrameSender("tcp://127.0.0.1:1", linger_ms=-1, context=context)
    with pytest.raises(EndpointError, match="cannot connect to 'nonsense'"):
        FrameSender("nonsense", context=context)


def feedback(sensor_id, target_ns, persons=1):
    rng = np.random.RandomState(target_ns % 1000)
    joints = rng.uniform(0, 400, (persons, 17, 2))
    return wire.Feedback2D(sensor_id, target_ns, target_ns + 1000, 50000000, wire.Persons2D(
        np.tile([10.0, 20.0, 300.0, 400.0], (persons, 1)), np.full(persons, 0.9), np.arange(persons),
        joints, np.full((persons, 17), 0.8), np.tile([4.0, 0.5, 9.0], (persons, 17, 1))))


def pub_and_receiver(context, sensor_id="cam1"):
    pub = context.socket(zmq.PUB)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    receiver = FeedbackReceiver(f"tcp://127.0.0.1:{port}", sensor_id, context=context)
    probe = topics.feedback_topic(sensor_id)
    deadline = time.monotonic() + 3.0
    while receiver.poll() is None and time.monotonic() < deadline:  # the slow joiner: wait until subscribed
        pub.send_multipart([probe, wire.encode_feedback2d(feedback(sensor_id, 1))])
        time.sleep(0.02)
    assert receiver.latest is not None, "subscription never came up"
    return pub, receiver


def drain(receiver, timeout=1.0):
    deadline = time.monotonic() + timeout
    latest = receiver.poll()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        latest = receiver.poll()
    return latest


def test_feedback_receiver_keeps_only_newest(context):
    pub, receiver = pub_and_receiver(context)
    topic = topics.feedback_topic("cam1")
    for target in range(1000, 1010):
        pub.send_multipart([topic, wire.encode_feedback2d(feedback("cam1", target * 10 ** 9))])
    before, superseded = receiver.received, receiver.superseded
    time.sleep(0.3)  # let them queue (or be dropped at the RCVHWM), so that one poll drains them all
    latest = drain(receiver)
    assert latest.target_ns == 1009 * 10 ** 9
    expected = feedback("cam1", 1009 * 10 ** 9).persons.joints
    np.testing.assert_allclose(latest.persons.joints, expected, atol=0.1)
    # Every message is either decoded, superseded unread or dropped at the RCVHWM: none is counted twice.
    # (How many are decoded depends on how many one poll finds queued, which is timing: not asserted.)
    assert receiver.received - before + receiver.superseded - superseded <= 10
    assert receiver.malformed == 0
    pub.close(0)
    receiver.close()


def test_feedback_receiver_drops_malformed_and_foreign(context):
    pub, receiver = pub_and_receiver(context)
    topic = topics.feedback_topic("cam1")
    pub.send_multipart([topic, wire.encode_feedback2d(feedback("cam1", 5 * 10 ** 9))])
    assert drain(receiver, 0.3).target_ns == 5 * 10 ** 9
    bad = [
        [topic, b"\xff\x00garbage"],                                          # not protobuf
        [topic],                                                              # one part
        [topic, b"x", b"y"],                                                  # three parts
        [topic, wire.encode_feedback2d(feedback("cam2", 6 * 10 ** 9))],       # another sensor's payload
        [topic, wire.encode_feedback2d(feedback("cam1", 7 * 10 ** 9))[:-7]],  # truncated
    ]
    for parts in bad:
        pub.send_multipart(parts)
    other = wire.encode_feedback2d(feedback("cam10", 8 * 10 ** 9))
    pub.send_multipart([topics.feedback_topic("cam10"), other])
    latest = drain(receiver, 0.5)
    assert latest.target_ns == 5 * 10 ** 9  # bad messages never replace good feedback
    assert receiver.malformed == len(bad)  # "cam10" is not even delivered: the topic is terminated
    pub.send_multipart([topic, wire.encode_feedback2d(feedback("cam1", 9 * 10 ** 9))])
    assert drain(receiver, 0.3).target_ns == 9 * 10 ** 9  # and it keeps working
    pub.close(0)
    receiver.close()


def test_feedback_receiver_refuses_oversized(context):
    pub = context.socket(zmq.PUB)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    receiver = FeedbackReceiver(f"tcp://127.0.0.1:{port}", "cam1", max_message_bytes=2000, context=context)
    topic = topics.feedback_topic("cam1")
    good = wire.encode_feedback2d(feedback("cam1", 10 ** 9))
    big = wire.encode_feedback2d(feedback("cam1", 2 * 10 ** 9, persons=20))
    assert len(good) < 2000 < len(big)
    deadline = time.monotonic() + 3.0
    while receiver.poll() is None and time.monotonic() < deadline:
        pub.send_multipart([topic, good])
        time.sleep(0.02)
    pub.send_multipart([topic, big])  # ZeroMQ drops the connection rather than allocate it
    assert drain(receiver, 0.5).target_ns == 10 ** 9
    pub.close(0)
    receiver.close()


def test_feedback_receiver_keeps_a_few_and_picks_the_one_for_the_capture(context):
    pub, receiver = pub_and_receiver(context)
    topic = topics.feedback_topic("cam1")
    for target in range(1000, 1010):
        pub.send_multipart([topic, wire.encode_feedback2d(feedback("cam1", target * 10 ** 9))])
    assert drain(receiver).target_ns == 1009 * 10 ** 9
    assert [f.target_ns // 10 ** 9 for f in receiver.recent] == [1006, 1007, 1008, 1009]
    # The newest is aimed at a later frame: the frame captured at 1008 s gets the prediction for 1008 s.
    assert receiver.for_capture(1008 * 10 ** 9 + 3).target_ns == 1008 * 10 ** 9
    assert receiver.for_capture(1008 * 10 ** 9 - 1, max_ahead_ns=5).target_ns == 1008 * 10 ** 9
    assert receiver.for_capture(2000 * 10 ** 9).target_ns == 1009 * 10 ** 9
    assert receiver.for_capture(10 ** 9).target_ns == 1009 * 10 ** 9   # none old enough: the newest (stale)
    pub.close(0)
    receiver.close()


def test_feedback_receiver_rejects_keep_zero(context):
    with pytest.raises(EndpointError, match="keep"):
        FeedbackReceiver("tcp://127.0.0.1:1", "cam1", keep=0, context=context)
