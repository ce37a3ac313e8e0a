"""Receiver: real PULL socket on loopback; valid frames decoded, malformed ones counted, logged once, dropped."""
import logging
import time

import numpy as np
import pytest
import zmq
from edgepose.backend.receiver import Receiver
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.topics import MAX_MESSAGE_BYTES
from edgepose.proto.wire import encode_frame2d


@pytest.fixture
def pair():
    context = zmq.Context()
    receiver = Receiver("tcp://127.0.0.1:*", context=context, log_interval_s=60.0)
    push = context.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(receiver.endpoint)
    yield receiver, push
    push.close()
    receiver.close()
    context.term()


def receive_all(receiver, expected, timeout_s=5.0):
    frames, deadline = [], time.monotonic() + timeout_s
    while receiver.received < expected and time.monotonic() < deadline:
        frames += receiver.receive(50)
    return frames


def test_valid_frames_come_out_decoded(pair):
    receiver, push = pair
    rig = ring_rig(3)
    sent = frame_set(rig, walking_persons(2, 1)[0], 10 ** 18, 7, rng=np.random.RandomState(0))
    for f in sent.values():
        push.send(encode_frame2d(f))
    frames = receive_all(receiver, 3)
    assert [f.sensor_id for f in frames] == list(sent)
    for f in frames:
        assert f.seq == 7 and f.capture_ns == 10 ** 18
        np.testing.assert_allclose(f.persons.joints, sent[f.sensor_id].persons.joints, atol=0.05)
    assert receiver.malformed == 0


def test_malformed_messages_are_counted_logged_once_and_dropped(pair, caplog):
    receiver, push = pair
    rng = np.random.RandomState(1)
    good = encode_frame2d(next(iter(frame_set(ring_rig(2), walking_persons(1, 1)[0], 10 ** 18, 0,
                                                rng=rng).values())))
    bad = [rng.bytes(n) for n in (1, 17, 300, 5000)] + [b"", good[: len(good) // 2], good + b"\xff\x07"]
    with caplog.at_level(logging.WARNING, logger="edgepose.backend.receiver"):
        for payload in bad:
            push.send(payload)
        push.send_multipart([good, good])
        push.send(good)
        frames = receive_all(receiver, len(bad) + 2)
    assert len(frames) == 1 and frames[0].sensor_id == "cam1"
    assert receiver.malformed == len(bad) + 1
    warnings = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(warnings) == 1


def test_oversized_message_never_reaches_the_decoder(pair):
    receiver, push = pair
    push.send(b"\0" * (MAX_MESSAGE_BYTES + 1))
    assert receiver.receive(300) == []
    # zmq drops the connection of a peer that exceeds MAXMSGSIZE; a fresh sender still gets through.
    fresh = zmq.Context.instance().socket(zmq.PUSH)
    fresh.setsockopt(zmq.LINGER, 0)
    fresh.connect(receiver.endpoint)
    f = next(iter(frame_set(ring_rig(2), walking_persons(1, 1)[0], 10 ** 18, 0,
                            rng=np.random.RandomState(2)).values()))
    fresh.send(encode_frame2d(f))
    assert len(receive_all(receiver, 1)) == 1
    fresh.close()


def test_bind_failure_names_the_endpoint():
    with pytest.raises(ValueError, match="endpoints.frames"):
        Receiver("tcp://nonsense-host-name-that-does-not-resolve.invalid:1")
